"""Rollouts: one episode in closed loop (reset from its stored variation and seed, then observe -> act -> execute each
keyframe action in Newton), the step rules every replay shares (:func:`execute_step`), episodes split over worker
processes, and batched waves of mujoco_warp worlds.

With ``batch_worlds`` K > 0 the episodes run in waves of K threads whose physics steps together as the worlds of
:class:`~mgwarp.tasks.sim.batch.BatchSim` (mujoco_warp) on the policy's device; each thread runs the same per-episode loop,
renders and policy calls taken one at a time under a lock. An episode's outcome depends only on its own inputs (the batch
steps each world independently), so results do not depend on K or on thread scheduling; they are mujoco_warp's physics,
not CPU MuJoCo's, so they need not match the unbatched path's.
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path

import numpy as np
import torch

from mgwarp.data.episode import as_stored_depth
from mgwarp.device import warp_device
from mgwarp.io import atomic_path
from mgwarp.observation import live_frames, proprioception
from mgwarp.procs import worker_pool
from mgwarp.rig import FRONT, front_camera

from .episodes import EpisodeSpec
from .policy import NON_FINITE, NonFinitePolicyOutput, Policy, warn_non_finite
from .tables import CATEGORY_OF

# mgwarp.tasks (Newton, MuJoCo) is imported in the functions that step physics.


def run_episode(
    policy: Policy,
    spec: EpisodeSpec,
    max_steps: int,
    video_dir: Path | None = None,
    timing: dict | None = None,
    sim_factory=None,
    lock=None,
) -> dict:
    """Evaluate one episode; returns its JSON record. ``timing`` (optional) accumulates seconds per stage: reset, observe
    (render of every input camera; the wrist camera from the current tip pose), policy, physics (motion layer + simulation;
    batched, it includes the wait for the other worlds' episodes), wait (for ``lock``).

    ``sim_factory``: TaskEnv's (None: the CPU Sim; a BatchSim factory: a world of a batch). ``lock`` (batched episodes
    share one) is held around every render and policy call: Warp and the policy are used by one episode thread at a time."""
    timing = timing if timing is not None else {}
    lock = lock if lock is not None else contextlib.nullcontext()

    def tick(stage: str, since: float) -> float:
        now = time.perf_counter()
        timing[stage] = timing.get(stage, 0.0) + now - since
        return now

    from mgwarp.tasks import TaskEnv, get_task
    from mgwarp.tasks.sim.cameras import Renderer, capture

    exp = policy.exp
    size = exp.data.image_size
    t0 = time.perf_counter()
    env = TaskEnv(get_task(spec.task), record=False, sim_factory=sim_factory, bounds=tuple(exp.data.bounds))
    env.reset(spec.variation, spec.seed)
    with lock:
        renderer = Renderer(env.sim.model, size)
        # A batched world's own model never steps (its physics runs in the batch's model): render a state holding the
        # world's latest body poses instead. The CPU Sim's state is the simulated one.
        shown = env.sim.model.state() if sim_factory is not None else None

    def scene_state():
        if shown is None:
            return env.sim.state
        shown.body_q.assign(env.sim.body_q())
        return shown

    t = tick("reset", t0)
    record = {**spec.__dict__, "category": CATEGORY_OF.get(spec.task, ""), "instruction": env.instruction}
    success, reason, steps, actions, frames = False, "max steps reached", 0, [], []
    for step in range(max_steps):
        with lock:
            t = tick("wait", t)
            state = scene_state()
            shot = capture(renderer, state, policy.cameras, size, env.tip_pose)
            obs = {c: (rgb, as_stored_depth(d), K, V) for c, (rgb, d, K, V) in shot.items()}
            t = tick("observe", t)
            # the time channel is scaled by the training horizon (the run's eval.max_steps), whatever cap this eval uses
            proprio = proprioception(float(env.open), env.robot.finger_positions(env.sim), step, exp.eval.max_steps)
            try:
                action = policy.act(live_frames(obs), proprio, env.instruction)
            except NonFinitePolicyOutput as e:
                warn_non_finite(f"{spec.task} episode {spec.index}, step {step}: {e}")
                success, reason = False, NON_FINITE
                break
            finally:
                t = tick("policy", t)
        actions.append([round(float(x), 6) for x in action])
        if video_dir is not None:
            frames.append(_mark_target(shot[FRONT][0], action[:3], *front_camera(size)))
        steps = step + 1
        try:
            outcome = execute_step(env, action)
        finally:
            t = tick("physics", t)
        if outcome is not None:
            success, reason = outcome
            break
    record.update(success=bool(success), reason=reason, steps=steps, actions=actions, seconds=round(time.perf_counter() - t0, 3))
    if video_dir is not None and frames:
        with lock:
            rgb, _ = renderer.render(scene_state(), *front_camera(size))
        frames.append(rgb[0])
        record["video"] = str(_write_gif(video_dir / f"{spec.task}_{spec.index:04d}.gif", frames))
    return record


def execute_step(env, action) -> tuple[bool, str] | None:
    """One keyframe action through ``TaskEnv.step``: (success, reason) when the episode ends here, else None.

    A planning failure, a physics error (an exception of the solver, or a non-finite body state) or success ends it; the
    same rules for the policy (:func:`run_episode`) and for replays of expert labels (:mod:`mgwarp.evaluation.replay`)."""
    try:
        r = env.step(action)
    except Exception as e:  # a physics blow-up or solver error ends this episode only
        return False, f"physics error: {type(e).__name__}: {e}"
    if not r.ok:
        return False, f"planning failure: {r.reason}"
    if not np.all(np.isfinite(env.sim.body_q())):
        return False, "physics error: non-finite body state"
    if env.success():
        return True, "success"
    return None


def _mark_target(rgb: np.ndarray, xyz: np.ndarray, V: np.ndarray, K: np.ndarray) -> np.ndarray:
    """The front image with a red cross at the predicted target position."""
    img = rgb.copy()
    p = V[:3, :3] @ np.asarray(xyz, np.float64) + V[:3, 3]
    if p[2] <= 0:
        return img
    u, v = int(K[0, 0] * p[0] / p[2] + K[0, 2]), int(K[1, 1] * p[1] / p[2] + K[1, 2])
    H, W = img.shape[:2]
    r = max(2, W // 32)
    for k in range(-r, r + 1):
        for x, y in ((u + k, v), (u, v + k)):
            if 0 <= x < W and 0 <= y < H:
                img[y, x] = (255, 0, 0)
    return img


def _write_gif(path: Path, frames: list[np.ndarray]) -> Path:
    from PIL import Image

    with atomic_path(path) as tmp:
        ims = [Image.fromarray(f).resize((256, 256), Image.NEAREST) for f in frames]
        ims[0].save(tmp, format="GIF", save_all=True, append_images=ims[1:], duration=600, loop=0)
    return path


# ------------------------------------------------------------------------------------------------ many episodes


def _worker(args) -> list[dict]:
    run_dir, ckpt, specs, max_steps, video_dir, device = args
    torch.set_num_threads(1)
    policy = Policy(Path(run_dir), ckpt, device)
    return [run_episode(policy, EpisodeSpec(**s), max_steps, Path(video_dir) if video_dir else None) for s in specs]


def run_workers(
    run_dir: Path,
    ckpt: str,
    specs: list[EpisodeSpec],
    max_steps: int,
    workers: int,
    device: str,
    video_dir: Path | None = None,
    progress=None,
) -> list[dict]:
    """:func:`run_episode` for every spec, split over ``workers`` processes (spec ``w`` goes to worker ``w % workers``);
    records in the order they come back. Each worker loads its own copy of the policy on ``device`` (on a GPU: N copies
    on the one card; physics, which dominates an episode's time, runs on the workers' CPU cores)."""
    chunks = [[s.__dict__ for s in specs[w::workers]] for w in range(workers)]
    jobs = [(str(run_dir), ckpt, c, max_steps, str(video_dir) if video_dir else None, device) for c in chunks if c]
    records: list[dict] = []
    with worker_pool(len(jobs)) as pool:
        for part in pool.imap_unordered(_worker, jobs):
            records.extend(part)
            if progress:
                progress(len(records), len(specs))
    return records


def run_batched(
    policy: Policy,
    specs: list[EpisodeSpec],
    max_steps: int,
    worlds: int,
    video_dir: Path | None = None,
    progress=None,
    timing: dict | None = None,
    graph: bool = True,
) -> list[dict]:
    """:func:`run_episode` for every spec, in waves of up to ``worlds`` threads whose physics is batched (one BatchSim on
    the policy's device). Returns the records in ``specs`` order. ``timing`` (optional) sums the episodes' stages.

    A failure of the batch itself (a mujoco_warp buffer overflow in one world aborts every world of its wave) reruns that
    wave's episodes one world at a time, so each outcome still depends on its own episode only: the episode that overflows
    alone is a failure with that reason, the others get the records they get in any batch. Any other exception an episode
    raises (outside the physics step, as in the unbatched path) is re-raised once its wave has ended.
    """
    from mgwarp.tasks.sim.batch import BatchSim, check_worlds

    check_worlds(worlds, allow_zero=False)
    batch = BatchSim(warp_device(policy.device), graph=graph)
    lock = threading.Lock()  # renders and policy calls, one episode thread at a time (see run_episode)
    timings: dict[int, dict] = {}

    def run_wave(idx: list[int]):
        """(records, the episodes' own exceptions, the batch's exception or None) of one batch of episodes ``idx``."""
        records, errors = {}, {}

        def episode(i: int):
            def fn(make_sim):
                timings[i] = {}
                try:  # an episode's own exception is kept here, so an exception out of batch.run is the batch's
                    records[i] = run_episode(policy, specs[i], max_steps, video_dir, timings[i], make_sim, lock)
                except BaseException as e:  # noqa: BLE001 - re-raised by the caller once the wave has ended
                    errors[i] = e

            return fn

        try:
            batch.run([episode(i) for i in idx])
        except Exception as e:  # noqa: BLE001 - returned: the caller isolates the episode that caused it
            return records, errors, e
        return records, errors, None

    out: dict[int, dict] = {}
    # Spec order is task-major: a wave holds few scene structures (one model each, all stepped every frame).
    for start in range(0, len(specs), worlds):
        wave = list(range(start, min(start + worlds, len(specs))))
        records, errors, failed = run_wave(wave)
        if failed is not None:
            records, errors = {}, {}
            for i in wave:  # one world at a time: only the episode that breaks the batch alone fails
                one, errs, failed_alone = run_wave([i])
                errors.update(errs)
                if failed_alone is not None:
                    if i not in one:  # it broke before its first step (building the model, reset): as unbatched, raise
                        raise failed_alone
                    errors.pop(i, None)  # failed in a step: its record holds run_episode's "physics error: ..." reason
                records.update(one)
        for i in wave:
            if i in errors:
                raise errors[i]
        out.update(records)
        if progress:
            progress(len(out), len(specs))
    if timing is not None:
        for tm in timings.values():
            for k, v in tm.items():
                timing[k] = timing.get(k, 0.0) + v
    return [out[i] for i in range(len(specs))]


@contextlib.contextmanager
def torch_threads(n: int = 1):
    """torch's CPU thread count set to ``n`` for the block, then restored: the episode loop runs with as many threads as
    each worker process (:func:`_worker`), since a CPU forward's float reductions may depend on the thread count."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


__all__ = ["execute_step", "run_batched", "run_episode", "run_workers", "torch_threads"]
