"""What a Ray backend would add to one machine's parallel stages: the seconds until 2 workers have each imported the evaluation
code and returned, with a local Ray instance (``ray.init(num_cpus=2)`` on 127.0.0.1, 2 tasks) against the spawn pool of
``mg eval --workers 2`` (``multiprocessing`` spawn, 2 processes). The work itself is the same per-episode code either way.

    python bench/ray_overhead.py [--repeats 3]

Prints one JSON line per backend (median and all repeats, seconds) with the load average; results in docs/scale.md.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import time


def _work(_=None) -> int:
    import mgwarp.evaluation.evaluate  # noqa: F401 - what an eval worker imports before its first episode
    import mgwarp.tasks  # noqa: F401

    return os.getpid()


def spawn_pool() -> float:
    t = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        pids = pool.map(_work, range(2))
    assert len(pids) == 2
    return time.perf_counter() - t


def ray_local() -> float:
    import ray

    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_work)
        pids = ray.get([task.remote() for _ in range(2)])
        assert len(pids) == 2
    finally:
        ray.shutdown()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    for name, fn in (("spawn pool (--workers 2)", spawn_pool), ("local Ray, 2 tasks", ray_local)):
        runs = [round(fn(), 2) for _ in range(args.repeats)]
        print(json.dumps({"backend": name, "median_s": statistics.median(runs), "runs_s": runs, "loadavg": os.getloadavg()}))


if __name__ == "__main__":
    main()
