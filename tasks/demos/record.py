"""Expert demonstrations -> episode HDF5 files (:mod:`mgwarp.data.episode`), written into the demo store
(:mod:`mgwarp.data.store`: the layout, index.json, the integrity checks).

Episode k of a task gets the seed ``derive_seed(base, task, k, attempt)`` and a variation drawn from it; an expert failure
(planning failure or success false) is retried with the next attempt's seed (same variation) and reported, never saved.
With scene groups of G (``data.instructions_per_scene``, train split only), episodes k of one group k // G share the seed of
the group (one scene) under G different variations, so the instruction, not the scene, tells the demos apart. Files
are written atomically, so a killed run leaves only whole episodes; a rerun skips the episodes that are complete and rebuilds
(saying so) any that is not: one that does not open, lacks a dataset of the format, holds invalid values, or does not match
its size and sha256 in index.json.

Recording: the front camera (and optional extra input cameras) every frame; the supervision views at every keyframe and
every ``sample_every``-th frame. Images are rendered after the run from the recorded body poses.
"""

from __future__ import annotations

import time
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mgwarp.data.episode import CameraStream, Episode, write_episode
from mgwarp.data.store import SPLITS, episode_path, missing_episodes, refuse_corrupt, split_settings, verify_split, write_index
from mgwarp.io import check_writable
from mgwarp.rig import EXTRA_CAMERAS, FRONT, MOVING_CAMERAS, camera_order

from mgwarp.tasks import get_task
from mgwarp.tasks.sim.base import SCENE_DRAW, TaskEnv
from .keyframes import discover_keyframes
from mgwarp.tasks.sim.cameras import Renderer, capture, rig
from mgwarp.tasks.sim.scene import FRAME_DT, SCENE_BOUNDS

MAX_ATTEMPTS = 5


SPLIT_SALT = {"train": 0, "test": 1}  # train and test episodes of one base seed never coincide


def derive_seed(base: int, task: str, index: int, attempt: int = 0, split: str = "train") -> int:
    words = [int(base), zlib.crc32(task.encode()), int(index), int(attempt)] + ([SPLIT_SALT[split]] if split != "train" else [])
    return int(np.random.SeedSequence(words).generate_state(1)[0] & 0x7FFFFFFF)


@dataclass
class Timing:
    physics: float = 0.0
    rendering: float = 0.0
    writing: float = 0.0
    episodes: int = 0
    failures: list = field(default_factory=list)

    def add(self, other: Timing) -> None:
        self.physics += other.physics
        self.rendering += other.rendering
        self.writing += other.writing
        self.episodes += other.episodes
        self.failures += other.failures


def record_episode(
    task_name: str,
    variation: int,
    seed: int,
    split: str,
    image_size: int = 128,
    views: int = 20,
    cameras=(FRONT,),
    sample_every: int = 10,
    timing: Timing | None = None,
    bounds=SCENE_BOUNDS,
):
    """Run the expert once (its targets within ``bounds``, the experiment's data.bounds); returns (Episode, None) or
    (None, failure reason)."""
    timing = timing if timing is not None else Timing()
    _check_cameras(cameras)
    t0 = time.perf_counter()
    env, why = run_expert_episode(task_name, variation, seed, bounds=bounds)
    timing.physics += time.perf_counter() - t0
    if env is None:
        return None, why
    return episode_from_env(env, split, image_size, views, cameras, sample_every, timing), None


def _check_cameras(cameras) -> None:
    for c in cameras:
        if c != FRONT and c not in EXTRA_CAMERAS:
            raise ValueError(f"cameras: expected names from front, {', '.join(EXTRA_CAMERAS)}, got {c!r}")


def run_expert_episode(task_name: str, variation: int, seed: int, sim_factory=None, bounds=SCENE_BOUNDS):
    """The physics of one demo: reset, run the expert, check success. (TaskEnv, None) or (None, failure reason).

    ``sim_factory`` is TaskEnv's (None: the CPU Sim; a BatchSim factory: a world of a batch); ``bounds`` the box the
    planner keeps targets in (the experiment's data.bounds: every label then lies in the voxel grid)."""
    env = TaskEnv(get_task(task_name), sim_factory=sim_factory, bounds=tuple(bounds))
    env.reset(variation, seed)
    if env.success():
        return None, "success already true at reset"
    res = env.run_expert()
    if not res.ok:
        return None, f"planning failure: {res.reason}"
    if not env.success():
        return None, "expert finished but the success check is false"
    return env, None


def _trajectory(frames) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame gripper open [T], joint velocities [T, J], tip pose [T, 7] and ignore_collisions [T] (float32)."""
    return (
        np.array([f.gripper_open for f in frames], np.float32),
        np.stack([f.joint_velocities for f in frames]).astype(np.float32),
        np.stack([f.tip_pose for f in frames]).astype(np.float32),
        np.array([f.ignore_collisions for f in frames], np.float32),
    )


def _keyframe_actions(open_, vel, pose, ign) -> tuple[np.ndarray, np.ndarray]:
    kf = discover_keyframes(open_, vel)
    actions = np.concatenate([pose[kf], open_[kf, None], ign[np.maximum(kf - 1, 0), None]], 1)
    return kf, actions.astype(np.float32)


def keyframe_actions(frames) -> tuple[np.ndarray, np.ndarray]:
    """Keyframe indices [K] and their RLBench actions [K, 9] (float32) of recorded frames: the tip pose and gripper state at
    the keyframe, ignore_collisions from the frame before it (what the motion layer used while moving there)."""
    return _keyframe_actions(*_trajectory(frames))


def episode_from_env(
    env: TaskEnv, split: str, image_size: int, views: int, cameras, sample_every: int, timing: Timing
) -> Episode:
    """Keyframes, actions and the rendered images of a finished expert run (rendered from the recorded body poses)."""
    task_name, variation, seed = env.task.name, env.variation, env.seed
    frames = env.frames
    T = len(frames)
    open_, vel, pose, ign = _trajectory(frames)
    kf, actions = _keyframe_actions(open_, vel, pose, ign)

    t1 = time.perf_counter()
    renderer = Renderer(env.sim.model, image_size)
    _, (sv, sK) = rig(image_size, views)
    st = env.sim.model.state()
    rgb: dict[str, np.ndarray] = {c: np.zeros((T, image_size, image_size, 3), np.uint8) for c in cameras}
    dep: dict[str, np.ndarray] = {c: np.zeros((T, image_size, image_size), np.float32) for c in cameras}
    vms: dict[str, list] = {c: [] for c in cameras}
    Ks = {}
    for t, f in enumerate(frames):
        st.body_q.assign(f.body_q)
        for cam, (r, d, K, V) in capture(renderer, st, cameras, image_size, f.tip_pose).items():
            rgb[cam][t], dep[cam][t], Ks[cam] = r, d, K
            vms[cam].append(V)
    streams = {
        c: CameraStream(
            rgb=rgb[c], depth=dep[c], K=Ks[c], viewmat=np.stack(vms[c]) if c in MOVING_CAMERAS else np.asarray(vms[c][0])
        )
        for c in cameras
    }
    view_frames = np.unique(np.concatenate([np.arange(0, T, sample_every), kf])).astype(np.int64)
    vr: np.ndarray | None = None
    vd: np.ndarray | None = None
    if views > 0:
        vr = np.zeros((len(view_frames), views, image_size, image_size, 3), np.uint8)
        vd = np.zeros((len(view_frames), views, image_size, image_size), np.float32)
        for i, t in enumerate(view_frames):
            st.body_q.assign(frames[t].body_q)
            vr[i], vd[i] = renderer.render(st, sv, sK)
    timing.rendering += time.perf_counter() - t1
    ep = Episode(
        task=task_name,
        variation=int(variation),
        instruction=env.instruction,
        seed=int(seed),
        split=split,
        success=True,
        dt=FRAME_DT,
        gripper_pose=pose,
        gripper_open=open_,
        finger_positions=np.stack([f.finger_positions for f in frames]).astype(np.float32),
        joint_positions=np.stack([f.joint_positions for f in frames]).astype(np.float32),
        joint_velocities=vel,
        ignore_collisions=ign,
        keyframes=kf,
        actions=actions.astype(np.float32),
        cameras=streams,
        body_q=np.stack([f.body_q for f in frames]).astype(np.float32),
        view_frames=view_frames if views > 0 else np.zeros(0, np.int64),
        view_rgb=vr,
        view_depth=vd,
        view_K=sK.astype(np.float32) if views > 0 else None,
        view_viewmat=sv.astype(np.float32) if views > 0 else None,
    )
    return ep


def check_scene_group(task_name: str, group: int, name: str = "data.instructions_per_scene") -> int:
    """``group`` when it is an integer from 1 to the task's variation count (a group holds distinct variations)."""
    v = get_task(task_name).variation_count
    if isinstance(group, bool) or not isinstance(group, (int, np.integer)) or not 1 <= group <= v:
        raise ValueError(f"{name}: expected an integer from 1 to {task_name}'s {v} variation(s), got {group!r}")
    return int(group)


def check_scene_draw(root: Path, split: str, what: str = "replayed", where: str = "data.root") -> None:
    """Refuse a stored split whose episodes were made under another scene draw (:data:`~mgwarp.tasks.sim.base.SCENE_DRAW`):
    their (variation, seed) would rebuild other scenes than the recorded ones, so they cannot be ``what``."""
    settings = split_settings(root, split)
    stored = None if settings is None else settings["scene_draw"]
    if stored is not None and stored != SCENE_DRAW:
        raise ValueError(
            f"{where}: the demos under {Path(root) / split} were made with scene draw {stored} (this version "
            f"draws scenes with {SCENE_DRAW}), so their (variation, seed) no longer rebuild their scenes and they "
            f"cannot be {what}; make them again under another directory (mg generate-demos --out DIR)"
        )


def plan_episode(
    task_name: str, base_seed: int, index: int, attempt: int, split: str = "train", group: int = 1
) -> tuple[int, int]:
    """(variation, seed) of episode ``index``: the variation is fixed by attempt 0's seed, retries change the seed only.

    ``group`` G > 1: episode ``index`` is member j = index % G of scene group index // G. The group's seed (and so its
    scene, :func:`~mgwarp.tasks.sim.base.episode_rng`) is shared; member j gets variation (v0 + j) mod V, v0 drawn from the
    group's seed. A member's retry gets its own seed, so it leaves the group's scene."""
    task = get_task(task_name)
    g = check_scene_group(task_name, group)
    unit, member = divmod(index, g)
    v0 = task.sample_variation(np.random.default_rng(derive_seed(base_seed, task_name, unit, 0, split)))
    return (v0 + member) % task.variation_count, derive_seed(base_seed, task_name, unit, attempt, split)


def generate_one(job: dict) -> dict:
    """Build one episode (a plain-data job, so it can run in a worker process). Returns a plain-data report."""
    timing = Timing()
    failures = []
    for attempt in range(MAX_ATTEMPTS):
        variation, seed = plan_episode(job["task"], job["base_seed"], job["index"], attempt, job["split"], job["group"])
        ep, why = record_episode(
            job["task"],
            variation,
            seed,
            job["split"],
            job["image_size"],
            job["views"],
            tuple(job["cameras"]),
            job["sample_every"],
            timing,
            job["bounds"],
        )
        if ep is None:
            failures.append(_failure(job, variation, seed, why))
            continue
        return _write_report(job, ep, variation, seed, failures, timing)
    return _failed_report(job, failures, timing)


def _failure(job: dict, variation: int, seed: int, why: str) -> str:
    return f"{job['task']} episode {job['index']} seed {seed} (variation {variation}): {why}"


def _write_report(job: dict, ep: Episode, variation: int, seed: int, failures: list, timing: Timing) -> dict:
    t = time.perf_counter()
    write_episode(Path(job["path"]), ep)
    timing.writing += time.perf_counter() - t
    return {
        "ok": True,
        "path": str(job["path"]),
        "variation": variation,
        "seed": seed,
        "failures": failures,
        "frames": ep.num_frames,
        "keyframes": int(len(ep.keyframes)),
        "instruction": ep.instruction,
        "timing": [timing.physics, timing.rendering, timing.writing],
    }


def _failed_report(job: dict, failures: list, timing: Timing) -> dict:
    return {
        "ok": False,
        "path": str(job["path"]),
        "failures": failures,
        "timing": [timing.physics, timing.rendering, timing.writing],
    }


MAX_WRITES_QUEUED = 2  # rendered episodes waiting for the writer thread (each holds its images: tens of MB)


def generate_batched(
    jobs: list[dict], worlds: int, device: str = "cuda", progress=None, stats: dict | None = None, graph: bool = True
) -> list[dict]:
    """Build ``jobs`` (generate_one's) with their physics batched: waves of up to ``worlds`` episodes run as the worlds of
    :class:`~mgwarp.tasks.sim.batch.BatchSim` models on ``device``; the successful ones are then rendered one by one, each
    written by a writer thread while the next renders.
    A failed attempt is retried with the next attempt's seed in a later wave (same variation), as generate_one does.

    Physics time is the wave's wall time shared equally among its episodes. ``stats`` (optional) receives the batch's
    totals: waves, frames stepped, build and step seconds. ``graph``: BatchSim's (frames replay as captured graphs).
    """
    from collections import deque

    from mgwarp.tasks.sim.batch import BatchSim, check_device, check_worlds

    check_worlds(worlds, allow_zero=False)
    batch = BatchSim(check_device(device, "--batch-device"), graph=graph)
    for job in jobs:
        _check_cameras(job["cameras"])
    # Task-major job order keeps each wave to few structures (one model per structure, each stepped every frame).
    queue: deque[tuple] = deque((job, 0, [], Timing()) for job in jobs)
    reports = []
    waves = 0
    # One writer thread: HDF5 writing mostly runs outside the GIL, so episode i is written while episode i + 1 renders.
    # Every report (failed ones too) goes through its FIFO, so reports keep their order; a few episodes at most wait.
    with ThreadPoolExecutor(1, thread_name_prefix="demo-writer") as writer:
        pending: deque = deque()

        def finish(keep: int) -> None:
            while len(pending) > keep:
                reports.append(pending.popleft().result())
                if progress:
                    progress(len(reports), len(jobs))

        while queue:
            wave = [queue.popleft() for _ in range(min(worlds, len(queue)))]
            plans = [
                plan_episode(job["task"], job["base_seed"], job["index"], attempt, job["split"], job["group"])
                for job, attempt, _, _ in wave
            ]
            fns = [
                lambda make_sim, t=job["task"], v=v, s=s, b=job["bounds"]: run_expert_episode(t, v, s, make_sim, b)
                for (job, _, _, _), (v, s) in zip(wave, plans)
            ]
            t0 = time.perf_counter()
            results = batch.run(fns)
            share = (time.perf_counter() - t0) / len(wave)
            waves += 1
            for (job, attempt, failures, timing), (v, s), (env, why) in zip(wave, plans, results):
                timing.physics += share
                if env is None:
                    failures.append(_failure(job, v, s, why))
                    if attempt + 1 < MAX_ATTEMPTS:
                        queue.append((job, attempt + 1, failures, timing))
                    else:
                        pending.append(writer.submit(_failed_report, job, failures, timing))
                else:
                    ep = episode_from_env(
                        env, job["split"], job["image_size"], job["views"], tuple(job["cameras"]), job["sample_every"], timing
                    )
                    pending.append(writer.submit(_write_report, job, ep, v, s, failures, timing))
                finish(MAX_WRITES_QUEUED)
            del results  # the episodes' models and recordings
        finish(0)
    if stats is not None:
        stats.update(waves=waves, frames=batch.timing["frames"], build=batch.timing["build"], step=batch.timing["step"])
    return reports


def generate(
    tasks: list[str],
    episodes: int,
    split: str,
    root: Path,
    base_seed: int,
    workers: int,
    image_size: int,
    views: int,
    cameras: list[str],
    sample_every: int,
    progress=None,
    batch_worlds: int = 0,
    batch_device: str = "cuda",
    log=print,
    bounds=SCENE_BOUNDS,
    scene_group: int = 1,
) -> list[dict]:
    """Build the missing episodes 0..episodes-1 of each task under ``root/split`` (complete files are kept; an incomplete or
    corrupt one is rebuilt, with one ``log`` line naming it and why), then rewrite the split's index. The one implementation behind ``mg generate-demos`` and the stages that produce missing demos.

    ``batch_worlds`` 0: one CPU MuJoCo episode per worker process; K > 0: episodes' physics in batches of K worlds on
    ``batch_device`` (mujoco_warp; see :func:`generate_batched`), ``workers`` unused.
    ``scene_group``: the train split's episodes in scene groups of this many (:func:`plan_episode`); the test split's
    are never grouped. ``progress(done, total)`` is called as episodes finish. Returns one plain-data report per built episode.
    """
    if split not in SPLITS:
        raise ValueError(f"--split: expected {' or '.join(SPLITS)}, got {split!r}")
    if episodes < 1:
        raise ValueError(f"--episodes: expected at least 1, got {episodes}")
    if base_seed < 0:
        raise ValueError(f"--seed: expected a non-negative integer, got {base_seed}")
    if workers < 1:
        raise ValueError(f"--workers: expected at least 1, got {workers}")
    from mgwarp.tasks.sim.batch import check_device, check_worlds

    if check_worlds(batch_worlds):
        check_device(batch_device, "--batch-device")  # no CUDA: one clear error before any work
    jobs = []
    if split != "train" and scene_group != 1:
        raise ValueError(
            f"data.instructions_per_scene: scene groups are for the train split (test episodes each draw their "
            f"own scene), got {scene_group} for {split}"
        )
    for t in tasks:
        check_scene_group(t, scene_group)  # unknown names and too large groups fail before any work
    check_writable(Path(root) / split, "--out")
    bad = verify_split(root, split, tasks, episodes)
    for p, why in bad.items():
        log(f"rebuilding {p}: {why}")
    for t in tasks:
        for k in range(episodes):
            p = episode_path(root, split, t, k)
            if not p.is_file() or p in bad:
                jobs.append(
                    {
                        "task": t,
                        "index": k,
                        "base_seed": base_seed,
                        "split": split,
                        "path": str(p),
                        "image_size": image_size,
                        "views": views,
                        "cameras": list(cameras),
                        "sample_every": sample_every,
                        "bounds": list(bounds),
                        "group": scene_group,
                    }
                )
    settings = split_settings(root, split)
    if settings is not None and any(episode_path(root, split, t, 0).is_file() for t in tasks):
        if settings["base_seed"] is not None and settings["base_seed"] != base_seed:
            raise ValueError(
                f"--seed: {root / split} was built with base seed {settings['base_seed']}, got {base_seed}; use "
                "another --out for another seed"
            )
        check_scene_draw(root, split, "extended", "--out (or data.root)")
        if settings["instructions_per_scene"] != scene_group:
            raise ValueError(
                f"data.instructions_per_scene: {root / split} was built with {settings['instructions_per_scene']}, "
                f"got {scene_group}; use another --out (or data.root) for another grouping"
            )
    reports = []
    if batch_worlds and jobs:
        reports = generate_batched(jobs, batch_worlds, batch_device, progress)
    elif workers == 1 or len(jobs) <= 1:
        for job in jobs:
            reports.append(generate_one(job))
            if progress:
                progress(len(reports), len(jobs))
    else:
        from mgwarp.procs import worker_pool

        with worker_pool(min(workers, len(jobs))) as pool:
            for r in pool.imap_unordered(generate_one, jobs):
                reports.append(r)
                if progress:
                    progress(len(reports), len(jobs))
    write_index(
        root,
        split,
        base_seed,
        fresh=[r["path"] for r in reports if r["ok"]],
        log=log,
        scene_group=scene_group,
        scene_draw=SCENE_DRAW,
    )
    return reports


def ensure_demos(
    exp, split: str, tasks: list[str] | None = None, episodes: int | None = None, log=print, refuse: str | None = None
) -> None:
    """Produce the experiment's missing demos of ``split`` with the same code as ``mg generate-demos --config EXP``
    (base seed ``data.seed`` for train, ``eval.seed`` for test; the train split's count includes the validation demos), rebuilding incomplete or corrupt ones (one line each).

    ``refuse`` (a rebuild command): a corrupt or incomplete stored file is an error naming it and that command instead
    (``mg train`` and ``mg eval`` check their files at start and never repair data behind the user's back).

    Stages that need demos call this, so one experiment file runs end to end on a fresh checkout. ``data.batch_worlds``
    0: CPU processes (``data.workers``); K > 0: batches of K mujoco_warp worlds on the experiment's ``device`` (auto: CUDA
    when Warp sees it, else Warp's CPU device), as ``mg generate-demos --batch-worlds K --batch-device DEVICE``.
    """
    from mgwarp.schema import train_split_episodes

    d = exp.data
    tasks = tasks or exp.tasks
    n = episodes if episodes is not None else (train_split_episodes(exp) if split == "train" else exp.eval.episodes)
    root = Path(d.root)
    bad = verify_split(root, split, tasks, n)
    if refuse is not None:
        refuse_corrupt(bad, refuse)
    todo = missing_episodes(root, split, tasks, n) + len(bad)
    if not todo:
        return
    check_writable(root / split, "data.root")
    device = "cpu"
    if d.batch_worlds:
        from mgwarp.tasks.sim.batch import check_device

        device = exp.device
        if device == "auto":
            import warp as wp

            device = "cuda" if wp.is_cuda_available() else "cpu"
        try:
            check_device(device, "device")
        except ValueError as e:
            raise ValueError(
                f"data.batch_worlds={d.batch_worlds} builds the missing demos as batched worlds on the "
                f"experiment's device (or set data.batch_worlds=0: CPU processes); {e}"
            ) from None
    how = f" --batch-worlds {d.batch_worlds} --batch-device {device}" if d.batch_worlds else ""
    log(
        f"{todo} {split} demo(s) missing or to rebuild under {root / split}: generating them (as `mg generate-demos --split {split}{how}` would)"
    )
    cams = camera_order(d.input_cameras)
    seed = d.seed if split == "train" else exp.eval.seed
    reports = generate(
        tasks,
        n,
        split,
        root,
        seed,
        d.workers,
        d.image_size,
        d.supervision_views,
        cams,
        d.sample_every,
        batch_worlds=d.batch_worlds,
        batch_device=device,
        log=log,
        bounds=d.bounds,
        scene_group=d.instructions_per_scene if split == "train" else 1,
    )
    failed = [r["path"] for r in reports if not r["ok"]]
    if failed:
        raise RuntimeError(f"demo generation failed after retries for: {', '.join(failed)}")
