"""The action-space ceiling: expert keyframe actions executed closed-loop, raw and as a perfect policy would output them.

A perfect imitator outputs exactly the demos' keyframe labels; what reaches the physics is their decoded form (the centre
of the label's voxel, the rotation bins' angles, the two flags). :func:`quantize` runs an action through the policy's own
path, ``ActionSpace.encode`` -> one-hot logits -> ``ActionSpace.decode``, in the experiment's action space,
and :func:`replay` executes a list of actions through ``TaskEnv.step`` with the evaluation's rules
(:func:`~mgwarp.evaluation.rollout.execute_step`, at most ``max_steps`` keyframes). Replaying the raw actions measures
what the keyframe heuristic keeps of the expert; replaying the decoded ones measures the ceiling no training can pass.

Episodes come from stored demos (their (variation, seed) and ``/keyframes/action``) or from fresh expert runs
(:func:`expert_actions`, recorded without rendering).
"""

from __future__ import annotations

from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch

from mgwarp.schema import Experiment
from mgwarp.data.episode import EpisodeFile
from mgwarp.data.store import find_episodes
from mgwarp.models.actions import ActionSpace

from .rollout import execute_step

MODES = ("raw", "decoded")
DIVERGENCE_M = 0.01  # an object 1 cm away from where the raw replay left it: the decoded replay has diverged


def quantize(action: np.ndarray, space: ActionSpace) -> np.ndarray:
    """An RLBench action [9] -> what a policy whose logits peak exactly at its labels executes (eval's decode path)."""
    lab = space.encode(action)
    n = space.rotation_bins
    trans = torch.zeros(space.voxel_size**3)
    trans[int(lab["trans"])] = 1.0
    rot_grip = torch.zeros(3 * n + 2)
    for i in range(3):
        rot_grip[i * n + int(lab["rot"][i])] = 1.0
    rot_grip[3 * n + int(lab["grip"])] = 1.0
    collide = torch.zeros(2)
    collide[int(lab["collide"])] = 1.0
    offset = None
    if space.translation_offset:
        offset = torch.zeros(3, space.voxel_size**3, dtype=torch.float64)
        offset[:, int(lab["trans"])] = torch.as_tensor(lab["trans_offset"], dtype=torch.float64)
    return space.decode(trans, rot_grip, collide, offset)


def _object_positions(env) -> np.ndarray:
    robot = set(env.robot.body_ids)
    keep = [b for b in range(len(env.sim.body_q())) if b not in robot]
    return env.sim.body_q()[keep, :3].astype(np.float64)


def replay(task: str, variation: int, seed: int, actions: np.ndarray, max_steps: int, bounds=None) -> dict:
    """Reset (task, variation, seed) without recording and execute ``actions`` (at most ``max_steps``) as eval would.

    ``bounds``: the planner's box (the experiment's data.bounds; None: the scene's). Returns success, reason, steps, and per
    executed step the reached tip pose and the objects' positions (for divergence)."""
    from mgwarp.tasks import TaskEnv, get_task

    env = TaskEnv(get_task(task), record=False, **({"bounds": tuple(bounds)} if bounds is not None else {}))
    env.reset(variation, seed)
    success, reason, steps, tips, objects = False, "max steps reached", 0, [], []
    if len(actions) < max_steps:
        reason = "actions exhausted without success"
    for a in np.asarray(actions, np.float64)[:max_steps]:
        outcome = execute_step(env, a)
        steps += 1
        tips.append(env.tip_pose().astype(np.float64))
        objects.append(_object_positions(env))
        if outcome is not None:
            success, reason = outcome
            break
    return {"success": bool(success), "reason": reason, "steps": steps, "tips": tips, "objects": objects}


def divergence(raw: dict, decoded: dict) -> int | None:
    """The first keyframe (0-based) after which the decoded replay's objects stand >= 1 cm from the raw replay's, or where
    one replay ended and the other did not; None when they agree to the end."""
    for k in range(max(raw["steps"], decoded["steps"])):
        if k >= raw["steps"] or k >= decoded["steps"]:
            return k
        a, b = raw["objects"][k], decoded["objects"][k]
        if a.shape != b.shape or np.max(np.linalg.norm(a - b, axis=1), initial=0.0) >= DIVERGENCE_M:
            return k
    return None


def replay_episode(job: dict) -> dict:
    """One episode in the requested modes (a plain-data job, so it can run in a worker process); returns its JSON record."""
    space = ActionSpace(**job["space"])
    actions = np.asarray(job["actions"], np.float64)
    rec = {k: job[k] for k in ("task", "index", "variation", "seed", "source")}
    rec["keyframes"] = len(actions)
    runs = {}
    for mode in job["modes"]:
        acts = actions if mode == "raw" else np.stack([quantize(a, space) for a in actions])
        runs[mode] = replay(job["task"], job["variation"], job["seed"], acts, job["max_steps"], space.bounds)
        rec[mode] = {k: runs[mode][k] for k in ("success", "reason", "steps")}
    if "decoded" in runs:
        err = [float(np.linalg.norm(quantize(a, space)[:3] - a[:3])) for a in actions]
        rec["decoded"]["max_translation_error_m"] = round(max(err), 5)
        if "raw" in runs:
            rec["decoded"]["diverges_at"] = divergence(runs["raw"], runs["decoded"])
    return rec


def expert_actions(task: str, variation: int, seed: int, bounds=None) -> tuple[np.ndarray | None, str]:
    """A fresh expert run (recorded, not rendered; targets within ``bounds``, None: the scene's): its keyframe actions
    [K, 9], or None and the expert's failure."""
    from mgwarp.tasks.demos.record import keyframe_actions, run_expert_episode

    env, why = run_expert_episode(task, variation, seed, **({"bounds": bounds} if bounds is not None else {}))
    if env is None:
        return None, why
    return keyframe_actions(env.frames)[1], ""


def _fresh_job(job: dict) -> dict:
    try:
        actions, why = expert_actions(job["task"], job["variation"], job["seed"], job["space"]["bounds"])
    except Exception as e:  # a scene that cannot be built, or physics that blows up, is that seed's expert failure
        actions, why = None, f"{type(e).__name__}: {e}"
    if actions is None:
        return {k: job[k] for k in ("task", "index", "variation", "seed", "source")} | {"expert_failure": why}
    return replay_episode({**job, "actions": actions.tolist()})


def stored_jobs(exp: Experiment, split: str, tasks: list[str], episodes: int) -> list[dict]:
    """Jobs for the first ``episodes`` stored demos per task (their (variation, seed) and keyframe actions)."""
    from mgwarp.tasks.demos.record import check_scene_draw

    check_scene_draw(exp.data.root, split)
    files = find_episodes(exp.data.root, split, tasks, episodes)
    jobs = []
    for t in tasks:
        for i, p in enumerate(files[t]):
            with EpisodeFile(p) as f:
                jobs.append(
                    {
                        "task": t,
                        "index": i,
                        "variation": f.variation,
                        "seed": f.seed,
                        "actions": f.actions().tolist(),
                        "source": str(p),
                    }
                )
    return jobs


def fresh_jobs(tasks: list[str], seeds: list[int]) -> list[dict]:
    """Jobs for fresh expert runs: seed s gets variation s mod the task's variation count (every variation is covered)."""
    from mgwarp.tasks import get_task

    return [
        {"task": t, "index": i, "variation": s % get_task(t).variation_count, "seed": int(s), "source": "fresh expert"}
        for t in tasks
        for i, s in enumerate(seeds)
    ]


def run_replays(
    jobs: list[dict], exp: Experiment, modes=MODES, max_steps: int | None = None, workers: int = 1, progress=None
) -> list[dict]:
    """Replay every job (stored jobs carry ``actions``; fresh ones run their expert first), in ``workers`` processes."""
    for m in modes:
        if m not in MODES:
            raise ValueError(f"--mode: expected raw, decoded or both, got {m!r}")
    common = {
        "space": ActionSpace.of(exp).__dict__,
        "modes": list(modes),
        "max_steps": int(max_steps if max_steps is not None else exp.eval.max_steps),
    }
    jobs = [{**j, **common} for j in jobs]
    records = []
    if workers <= 1:
        for j in jobs:
            records.append(_run_job(j))
            if progress:
                progress(len(records), len(jobs))
        return records
    import multiprocessing as mp

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        for r in pool.map(_run_job, jobs, chunksize=1):
            records.append(r)
            if progress:
                progress(len(records), len(jobs))
    return records


def _run_job(job: dict) -> dict:
    return replay_episode(job) if "actions" in job else _fresh_job(job)


def summarize(records: list[dict], modes=MODES) -> dict[str, dict]:
    """Per task: episodes, expert failures, success % per mode, the first decoded divergences and the failure reasons."""
    out = {}
    for t in dict.fromkeys(r["task"] for r in records):
        rs = [r for r in records if r["task"] == t]
        ok = [r for r in rs if "expert_failure" not in r]
        row = {
            "episodes": len(ok),
            "expert_failures": len(rs) - len(ok),
            "keyframes_mean": round(float(np.mean([r["keyframes"] for r in ok])), 2) if ok else None,
            "keyframes_max": max((r["keyframes"] for r in ok), default=None),
        }
        for m in modes:
            row[f"{m}_success"] = round(100.0 * sum(r[m]["success"] for r in ok) / len(ok), 1) if ok else None
            row[f"{m}_failures"] = dict(Counter(r[m]["reason"] for r in ok if not r[m]["success"]))
        if "decoded" in modes and "raw" in modes:
            row["decoded_diverges_at"] = dict(
                Counter(str(r["decoded"]["diverges_at"]) for r in ok if not r["decoded"]["success"] and r["raw"]["success"])
            )
        out[t] = row
    return out


__all__ = [
    "MODES",
    "divergence",
    "expert_actions",
    "fresh_jobs",
    "quantize",
    "replay",
    "replay_episode",
    "run_replays",
    "stored_jobs",
    "summarize",
]
