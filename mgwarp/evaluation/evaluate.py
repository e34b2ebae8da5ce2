"""Closed-loop evaluation: reset each stored test episode, then observe -> predict the keyframe action -> execute it in Newton.

An episode ends on success, on a planning failure (a failure, with its reason), on a physics error (a failure, logged), on
a non-finite policy output (a failure with reason ``non-finite policy output``; warned once per process) or after
``max_steps`` keyframe steps (``--max-steps`` caps the episode only: the proprioception's time channel is always scaled by
the run's own ``eval.max_steps``, the horizon the policy was trained with). Everything is deterministic: episodes reset from their stored (variation, seed), the
policy runs in eval mode, CPU physics is bit-for-bit repeatable, and worker processes only split the episode list.

With ``batch_worlds`` K > 0 the episodes run in waves of K threads whose physics steps together as the worlds of
:class:`~mgwarp.tasks.batch.BatchSim` (mujoco_warp) on the policy's device; each thread runs the same per-episode loop,
renders and policy calls taken one at a time under a lock. An episode's outcome depends only on its own inputs (the batch
steps each world independently), so results do not depend on K or on thread scheduling; they are mujoco_warp's physics,
not CPU MuJoCo's, so they need not match the unbatched path's.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mgwarp.checkpoint import checkpoint_path, load_checkpoint
from mgwarp.config import Experiment, load_experiment, validation_enabled
from mgwarp.data.dataset import camera_order, proprioception
from mgwarp.data.episode import EpisodeFile, as_stored_depth
from mgwarp.data.store import find_episodes, split_base_seed
from mgwarp.device import resolve_device, warp_device
from mgwarp.io import atomic_path, atomic_write_text, check_writable
from mgwarp.kernels.camera import front_camera
from mgwarp.models.actions import predicted_action
from mgwarp.models.agent import ManiGaussianAgent
from mgwarp.models.language import make_language_encoder
from mgwarp.models.observation import live_frames, policy_inputs
from mgwarp.procs import worker_pool

from . import tables

# mgwarp.tasks (Newton, MuJoCo) is imported in the functions that step physics: loading a policy or reading tables needs none.

CATEGORY_OF = {t: c for c, ts in tables.CATEGORIES.items() for t in ts}
NON_FINITE = "non-finite policy output"


class NonFinitePolicyOutput(ArithmeticError):
    """The policy's logits held NaN or inf: the episode fails with reason NON_FINITE instead of acting on garbage."""


_warned_non_finite = False


def _warn_non_finite(where: str) -> None:
    global _warned_non_finite
    if not _warned_non_finite:
        _warned_non_finite = True
        import warnings

        warnings.warn(f"{NON_FINITE} ({where}): the episode is marked failed with reason {NON_FINITE!r}; "
                      "further occurrences are only recorded in episodes.jsonl", RuntimeWarning, stacklevel=2)


@dataclass
class EpisodeSpec:
    task: str
    index: int
    variation: int
    seed: int


# ------------------------------------------------------------------------------------------------ test episodes


def stored_test_episodes(exp: Experiment, tasks: list[str], episodes: int, generate: bool = True,
                         config: str = "RUN/config.yaml") -> list[EpisodeSpec]:
    """(task, index, variation, seed) of the first ``episodes`` stored test episodes per task.

    When the test split is missing or short, it is produced first through the demo generation code (as
    ``mg generate-demos --split test`` would), so ``mg eval`` runs on a fresh checkout.
    """
    from mgwarp.tasks.demos import ensure_demos  # Newton: imported when episodes are needed

    stored = split_base_seed(Path(exp.data.root), "test")
    if stored is not None and stored != exp.eval.seed:
        raise ValueError(f"--seed: the test split under {Path(exp.data.root) / 'test'} was built with base seed {stored}, "
                         f"not eval.seed={exp.eval.seed}; build that split elsewhere (mg generate-demos --split test --seed "
                         f"{exp.eval.seed} --out DIR) and train with data.root=DIR")
    if generate:  # a corrupt stored test episode is refused here, naming it and the command that rebuilds it
        ensure_demos(exp, "test", tasks, episodes, refuse=f"mg generate-demos --config {config} --out {exp.data.root} "
                     f"--split test --seed {exp.eval.seed}")
    files = find_episodes(exp.data.root, "test", tasks, episodes)
    specs = []
    for t in tasks:
        for i, p in enumerate(files[t]):
            with EpisodeFile(p) as f:
                specs.append(EpisodeSpec(t, i, f.variation, f.seed))
    return specs


SPLITS = ("test", "train", "val")


def stored_episodes(exp: Experiment, tasks: list[str], episodes: int | None, split: str = "test",
                    config: str = "RUN/config.yaml") -> list[EpisodeSpec]:
    """The episodes ``mg eval --split`` runs: ``test`` the stored test episodes (:func:`stored_test_episodes`); ``train`` the
    training demos' own (variation, seed), episodes 0 .. data.train_episodes-1 of the train split (can the policy do what it
    was shown?); ``val`` the held-out validation demos', the next data.val_episodes. ``episodes`` caps the count per task
    (None: all of that split's). The train and val demos must exist (the run trained on them)."""
    if split not in SPLITS:
        raise ValueError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
    if split == "test":
        return stored_test_episodes(exp, tasks, episodes if episodes is not None else exp.eval.episodes, config=config)
    n, m = exp.data.train_episodes, exp.data.val_episodes
    lo, hi = (0, n) if split == "train" else (n, n + m)
    if hi == lo:
        raise ValueError("--split val: the run has no validation demos (data.val_episodes=0)")
    hi = min(hi, lo + episodes) if episodes is not None else hi
    from mgwarp.tasks.demos import check_scene_draw  # Newton: imported when episodes are needed

    check_scene_draw(exp.data.root, "train", f"evaluated with --split {split}")
    files = find_episodes(exp.data.root, "train", tasks, hi)
    specs = []
    for t in tasks:
        for i, p in enumerate(files[t][lo:hi], start=lo):
            with EpisodeFile(p) as f:
                specs.append(EpisodeSpec(t, i, f.variation, f.seed))
    return specs


# ------------------------------------------------------------------------------------------------ the policy


class Policy:
    """A trained agent on one device: RGB-D of its input cameras + proprio + instruction -> RLBench action [9].

    ``cameras``: the experiment's input cameras in order (front first, :func:`~mgwarp.data.dataset.camera_order`); :meth:`act`
    takes one frame of them and builds the inputs as training does (:func:`mgwarp.models.observation.policy_inputs`).
    """

    def __init__(self, run_dir: Path, ckpt: str, device: str = "cpu"):
        self.exp = load_experiment(run_dir / "config.yaml")
        self.device = resolve_device(device)
        self.path = checkpoint_path(run_dir, ckpt, validation_enabled(self.exp))
        self.language = make_language_encoder(self.exp.model.language_encoder, self.exp.model.language_tokens)
        self.model = ManiGaussianAgent(self.exp, self.language.dim).to(self.device)
        self.step = load_checkpoint(self.path, self.model, restore_rng=False)
        self.model.eval()
        self.cameras = camera_order(self.exp.data.input_cameras)
        self._lang: dict[str, torch.Tensor] = {}

    def lang(self, instruction: str) -> torch.Tensor:
        """The instruction's language embedding [1, L, E] on the policy's device (cached per instruction)."""
        if instruction not in self._lang:
            self._lang[instruction] = self.language.encode([instruction]).to(self.device)
        return self._lang[instruction]

    def inputs(self, frames: dict, proprio: np.ndarray, instruction: str) -> dict:
        """One frame of the input cameras (:mod:`mgwarp.models.observation`) + proprio [4] + instruction -> the agent's inputs."""
        exp = self.exp
        return policy_inputs(frames, np.asarray(proprio, np.float32)[None], self.lang(instruction), self.cameras, exp.data.bounds,
                             exp.model.voxel_size, self.device)

    @torch.no_grad()
    def act(self, frames: dict, proprio: np.ndarray, instruction: str) -> np.ndarray:
        """One frame of the input cameras (:func:`~mgwarp.models.observation.live_frames`,
        :func:`~mgwarp.models.observation.episode_frames`) + proprio [4] + instruction -> RLBench action [9]."""
        out = self.model(self.inputs(frames, proprio, instruction))
        bad = [k for k in ("trans", "rot", "grip", "collide") if not bool(torch.isfinite(out[k]).all())]
        if bad:
            raise NonFinitePolicyOutput(f"{', '.join(bad)} logits of checkpoint {self.path}")
        return predicted_action(out, self.exp.data.bounds, self.exp.model.rotation_resolution)


# ------------------------------------------------------------------------------------------------ one episode


def run_episode(policy: Policy, spec: EpisodeSpec, max_steps: int, video_dir: Path | None = None, timing: dict | None = None,
                sim_factory=None, lock=None) -> dict:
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
    from mgwarp.tasks.render import Renderer, extra_camera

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

    V, K = front_camera(size)
    fixed = {c: extra_camera(c, size) for c in policy.cameras[1:] if c != "wrist"}  # the moving wrist camera: each step
    t = tick("reset", t0)
    record = {**spec.__dict__, "category": CATEGORY_OF.get(spec.task, ""), "instruction": env.instruction}
    success, reason, steps, actions, frames = False, "max steps reached", 0, [], []
    for step in range(max_steps):
        with lock:
            t = tick("wait", t)
            state = scene_state()
            rgb, depth = renderer.render(state, V, K)
            obs = {"front": (rgb[0], as_stored_depth(depth[0]), K, V)}
            for cam in policy.cameras[1:]:  # one render per camera (cameras of one render call must share K), as demos record
                Vc, Kc = fixed[cam] if cam in fixed else extra_camera(cam, size, env.tip_pose())
                rc, dc = renderer.render(state, Vc, Kc)
                obs[cam] = (rc[0], as_stored_depth(dc[0]), Kc, Vc)
            t = tick("observe", t)
            # the time channel is scaled by the training horizon (the run's eval.max_steps), whatever cap this eval uses
            proprio = proprioception(float(env.open), env.robot.finger_positions(env.sim), step, exp.eval.max_steps)
            try:
                action = policy.act(live_frames(obs), proprio, env.instruction)
            except NonFinitePolicyOutput as e:
                _warn_non_finite(f"{spec.task} episode {spec.index}, step {step}: {e}")
                success, reason = False, NON_FINITE
                break
            finally:
                t = tick("policy", t)
        actions.append([round(float(x), 6) for x in action])
        if video_dir is not None:
            frames.append(_mark_target(rgb[0], action[:3], V, K))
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
            rgb, _ = renderer.render(scene_state(), V, K)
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


def run_batched(policy: Policy, specs: list[EpisodeSpec], max_steps: int, worlds: int, video_dir: Path | None = None,
                progress=None, timing: dict | None = None, graph: bool = True) -> list[dict]:
    """:func:`run_episode` for every spec, in waves of up to ``worlds`` threads whose physics is batched (one BatchSim on
    the policy's device). Returns the records in ``specs`` order. ``timing`` (optional) sums the episodes' stages.

    A failure of the batch itself (a mujoco_warp buffer overflow in one world aborts every world of its wave) reruns that
    wave's episodes one world at a time, so each outcome still depends on its own episode only: the episode that overflows
    alone is a failure with that reason, the others get the records they get in any batch. Any other exception an episode
    raises (outside the physics step, as in the unbatched path) is re-raised once its wave has ended.
    """
    from mgwarp.tasks.batch import BatchSim, check_worlds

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


def evaluate(
    run_dir: str | Path,
    ckpt: str = "last",
    tasks: list[str] | None = None,
    episodes: int | None = None,
    max_steps: int | None = None,
    workers: int | None = None,
    video: bool | None = None,
    device: str | None = None,
    seed: int | None = None,
    progress=None,
    batch_worlds: int | None = None,
    split: str = "test",
) -> tuple[dict, Path]:
    """Evaluate a run's checkpoint; writes ``<run>/eval/<ckpt>/`` (``<ckpt>-train``/``<ckpt>-val`` for ``split`` train/val;
    episodes.jsonl, summary.json, success.md/.csv) and returns (summary, that directory). ``progress(done, total)`` is called
    after each episode (batched: each wave). ``split``: which episodes (:func:`stored_episodes`); ``episodes`` (default
    eval.episodes for test, every training/validation demo for train/val) caps them per task.

    ``batch_worlds`` (default ``eval.batch_worlds``) 0: episodes on CPU MuJoCo, split over ``workers`` processes (each with
    its own copy of the policy on the policy's device, a GPU included); K > 0: waves of K episodes as batched mujoco_warp worlds on the policy's device
    (:func:`run_batched`; ``workers`` unused)."""
    run_dir = Path(run_dir)
    exp = load_experiment(run_dir / "config.yaml", [f"eval.seed={seed}"] if seed is not None else [])
    tasks = tasks or exp.tasks
    if split not in SPLITS:
        raise ValueError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
    episodes = episodes if episodes is not None else (exp.eval.episodes if split == "test" else 10**9)
    max_steps = max_steps if max_steps is not None else exp.eval.max_steps
    workers = workers if workers is not None else exp.eval.workers
    batch_worlds = batch_worlds if batch_worlds is not None else exp.eval.batch_worlds
    video = exp.eval.video if video is None else video
    if episodes < 1 or max_steps < 1 or workers < 1:
        raise ValueError(f"--episodes/--max-steps/--workers: expected >= 1, got {episodes}/{max_steps}/{workers}")
    from mgwarp.tasks.batch import check_device, check_worlds

    check_worlds(batch_worlds)
    out_dir = run_dir / "eval" / (ckpt if split == "test" else f"{ckpt}-{split}")
    check_writable(out_dir, "RUN")  # before any episode is run
    video_dir = out_dir / "videos" if video else None
    policy = Policy(run_dir, ckpt, device or exp.device)  # load once here: a bad checkpoint fails before any physics
    if batch_worlds:
        check_device(warp_device(policy.device), "--device")  # so does a device Warp cannot batch worlds on
    specs = stored_episodes(exp, tasks, episodes, split, config=str(run_dir / "config.yaml"))
    records: list[dict] = []
    if batch_worlds:
        records = run_batched(policy, specs, max_steps, batch_worlds, video_dir, progress)
    elif workers == 1:
        for s in specs:
            records.append(run_episode(policy, s, max_steps, video_dir))
            if progress:
                progress(len(records), len(specs))
    else:
        chunks = [[s.__dict__ for s in specs[w::workers]] for w in range(workers)]
        # each worker loads its own copy of the policy on the policy's device (on a GPU: N copies on the one card; physics,
        # which dominates an episode's time, runs on the workers' CPU cores)
        jobs = [(str(run_dir), ckpt, c, max_steps, str(video_dir) if video_dir else None, str(policy.device)) for c in chunks if c]
        with worker_pool(len(jobs)) as pool:
            for part in pool.imap_unordered(_worker, jobs):
                records.extend(part)
                if progress:
                    progress(len(records), len(specs))
    order = {(s.task, s.index): i for i, s in enumerate(specs)}
    records.sort(key=lambda r: order[(r["task"], r["index"])])
    summary = tables.summarize(records)
    summary.update(run=str(run_dir), checkpoint=str(policy.path), checkpoint_step=policy.step, max_steps=max_steps, split=split)
    atomic_write_text(out_dir / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in records))
    atomic_write_text(out_dir / "summary.json", tables.to_json(summary))
    rows, cols = tables.summary_rows(summary)
    atomic_write_text(out_dir / "success.md", tables.to_markdown(rows, cols))
    atomic_write_text(out_dir / "success.csv", tables.to_csv(rows, cols))
    return summary, out_dir


__all__ = [
    "CATEGORY_OF", "EpisodeSpec", "evaluate", "execute_step", "NON_FINITE", "NonFinitePolicyOutput", "Policy",
    "run_batched", "run_episode", "SPLITS", "stored_episodes", "stored_test_episodes",
]
