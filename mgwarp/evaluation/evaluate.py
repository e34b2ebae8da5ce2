"""Closed-loop evaluation: reset each stored test episode, then observe -> predict the keyframe action -> execute it in Newton.

An episode ends on success, on a planning failure (a failure, with its reason), on a physics error (a failure, logged), on
a non-finite policy output (a failure with reason ``non-finite policy output``; warned once per process) or after
``max_steps`` keyframe steps (``--max-steps`` caps the episode only: the proprioception's time channel is always scaled by
the run's own ``eval.max_steps``, the horizon the policy was trained with). Everything is deterministic: episodes reset from their stored (variation, seed), the
policy runs in eval mode with one torch thread in every process (the episode loop here and each worker), CPU physics is
bit-for-bit repeatable, and worker processes only split the episode list. So ``episodes.jsonl`` is byte for byte the same
for a repeat and for any ``eval.workers``; the one measured quantity, each episode's wall time, goes to ``timing.jsonl``.

With ``batch_worlds`` K > 0 the episodes run in waves of K threads whose physics steps together as the worlds of
:class:`~mgwarp.tasks.batch.BatchSim` (mujoco_warp) on the policy's device; each thread runs the same per-episode loop,
renders and policy calls taken one at a time under a lock. An episode's outcome depends only on its own inputs (the batch
steps each world independently), so results do not depend on K or on thread scheduling; they are mujoco_warp's physics,
not CPU MuJoCo's, so they need not match the unbatched path's.
"""

from __future__ import annotations

import contextlib
import copy
import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mgwarp.checkpoint import checkpoint_path, load_checkpoint
from mgwarp.config import Experiment, load_experiment, validation_enabled
from mgwarp.runs import config_path, eval_root
from mgwarp.data.dataset import proprioception
from mgwarp.data.episode import EpisodeFile, as_stored_depth
from mgwarp.data.store import find_episodes, split_base_seed
from mgwarp.device import resolve_device, warp_device
from mgwarp.io import atomic_path, atomic_write_text, check_writable
from mgwarp.rig import FRONT, camera_order, front_camera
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
                         f"not eval.seed={exp.eval.seed}; mg eval builds and evaluates the split of that seed beside it, under "
                         f"{seed_split_root(Path(exp.data.root), exp.eval.seed)} (seed_experiment)")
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
MAX_SEED = 2**31 - 1  # eval.seed's range (mgwarp.config)


def seed_split_root(root: Path, seed: int) -> Path:
    """Where the test episodes of base seed ``seed`` live for a run whose data root is ``root``: a data root of its own,
    ``<root>/test-seed<seed>/`` (holding the split ``test/`` as mg generate-demos --out writes it), beside the run's
    train/ and test/ splits."""
    return Path(root) / f"test-seed{seed}"


def seed_experiment(exp: Experiment, seed: int) -> Experiment:
    """A copy of ``exp`` whose test split is the one of base seed ``seed`` (eval.seed = seed): the run's own
    ``data.root/test`` when that split was built with ``seed`` (or records no seed and ``seed`` is the run's eval.seed),
    else :func:`seed_split_root`'s. That split is made, integrity-checked, extended and refused exactly as the run's own
    (:func:`stored_test_episodes`: the store's index.json records its base seed)."""
    root = Path(exp.data.root)
    stored = split_base_seed(root, "test")
    out = copy.deepcopy(exp)
    out.eval.seed = int(seed)
    if not (stored == seed or (stored is None and seed == exp.eval.seed)):
        out.data.root = str(seed_split_root(root, seed))
    return out


def _check_int(name: str, value, lo: int, hi: int | None = None, what: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo or (hi is not None and value > hi):
        bound = f"an integer from {lo} to {hi}" if hi is not None else f"an integer >= {lo}"
        raise ValueError(f"{name}: expected {bound}{what}, got {value!r}")


def check_eval_args(episodes=None, max_steps=None, workers=None, seed=None, batch_worlds=None, split: str = "test",
                    seeds=None) -> None:
    """Every option of ``mg eval`` that can be checked without the run: one ValueError naming the option, what it got
    and what it expects, before any policy is loaded or episode built."""
    if split not in SPLITS:
        raise ValueError(f"--split: expected one of {', '.join(SPLITS)}, got {split!r}")
    for name, v, lo in (("--episodes", episodes, 1), ("--max-steps", max_steps, 1), ("--workers", workers, 1)):
        if v is not None:
            _check_int(name, v, lo)
    if batch_worlds is not None and (isinstance(batch_worlds, bool) or not isinstance(batch_worlds, (int, np.integer))
                                     or batch_worlds < 0):  # worded as mgwarp.tasks.batch.check_worlds, without Newton
        raise ValueError(f"--batch-worlds: expected 0 (no batched worlds) or a positive number of worlds, got {batch_worlds!r}")
    if seed is not None and seeds is not None:
        raise ValueError(f"--seed/--seeds: expected one of them, got --seed {seed} and --seeds {','.join(map(str, seeds))}")
    for name, v in (("--seed", seed), ("--seeds", seeds)):
        if v is not None and split != "test":
            raise ValueError(f"{name}: base seeds choose test episodes; expected --split test, got --split {split} (the "
                             f"{split} episodes are the training demos' own)")
    if seed is not None:
        _check_int("--seed", seed, 0, MAX_SEED)
    if seeds is not None:
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"--seeds: expected distinct base seeds, got {list(seeds)}")
        for v in seeds:
            _check_int("--seeds", v, 0, MAX_SEED, " for each seed")


def parse_seeds(text: str) -> list[int]:
    """``--seeds 4242,4243`` -> [4242, 4243] (checked by :func:`check_eval_args`)."""
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers from 0 to {MAX_SEED}, got {text!r}") from None
    if not seeds:
        raise ValueError(f"--seeds: expected comma-separated integers from 0 to {MAX_SEED}, got {text!r}")
    check_eval_args(seeds=seeds)
    return seeds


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

    def __init__(self, run_dir: Path, ckpt: str, device: str = "cpu", exp: Experiment | None = None):
        self.exp = exp if exp is not None else load_experiment(config_path(run_dir))  # exp: the caller's, loaded once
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
    from mgwarp.tasks.cameras import Renderer, capture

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
                _warn_non_finite(f"{spec.task} episode {spec.index}, step {step}: {e}")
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


def eval_dir(run_dir: Path, ckpt: str, split: str = "test", seed: int | None = None, run_seed: int | None = None) -> Path:
    """Where an evaluation's files go: ``eval/<ckpt>`` (test episodes of the run's eval.seed), ``eval/<ckpt>-seed<N>``
    (those of another base seed N), ``eval/<ckpt>-train`` or ``eval/<ckpt>-val``."""
    if split != "test":
        return eval_root(run_dir) / f"{ckpt}-{split}"
    return eval_root(run_dir) / (ckpt if seed is None or seed == run_seed else f"{ckpt}-seed{seed}")


def write_results(out_dir: Path, records: list[dict], summary: dict) -> None:
    """episodes.jsonl (the records without their wall time: deterministic), timing.jsonl (task, index, seconds per
    episode), summary.json, success.md/.csv (:mod:`~mgwarp.evaluation.tables`); each file written temp-then-rename."""
    episodes = [{k: v for k, v in r.items() if k != "seconds"} for r in records]
    timing = [{"task": r["task"], "index": r["index"], "seconds": r["seconds"]} for r in records if "seconds" in r]
    atomic_write_text(out_dir / "episodes.jsonl", "".join(json.dumps(r) + "\n" for r in episodes))
    atomic_write_text(out_dir / "timing.jsonl", "".join(json.dumps(r) + "\n" for r in timing))
    atomic_write_text(out_dir / "summary.json", tables.to_json(summary))
    rows, cols = tables.summary_rows(summary)
    atomic_write_text(out_dir / "success.md", tables.summary_markdown(summary))
    atomic_write_text(out_dir / "success.csv", tables.to_csv(rows, cols))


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
    """Evaluate a run's checkpoint; writes :func:`eval_dir`'s directory (episodes.jsonl, timing.jsonl, summary.json,
    success.md/.csv: :func:`write_results`) and returns (summary, that directory). ``progress(done, total)`` is called
    after each episode (batched: each wave). ``split``: which episodes (:func:`stored_episodes`); ``episodes`` (default
    eval.episodes for test, every training/validation demo for train/val) caps them per task.

    ``seed`` (test split only; default the run's eval.seed): the base seed of the test episodes. Another seed's split is
    built (when missing or short) under ``<data.root>/test-seed<seed>/`` (:func:`seed_experiment`) and its results go to
    ``eval/<ckpt>-seed<seed>``, so the run's own ``eval/<ckpt>`` is never overwritten by them.

    ``batch_worlds`` (default ``eval.batch_worlds``) 0: episodes on CPU MuJoCo, split over ``workers`` processes (each with
    its own copy of the policy on the policy's device, a GPU included); K > 0: waves of K episodes as batched mujoco_warp worlds on the policy's device
    (:func:`run_batched`; ``workers`` unused)."""
    check_eval_args(episodes, max_steps, workers, seed, batch_worlds, split)  # before anything is read or loaded
    run_dir = Path(run_dir)
    exp = load_experiment(config_path(run_dir))
    tasks = tasks or exp.tasks
    seed = seed if seed is not None else exp.eval.seed
    episodes = episodes if episodes is not None else (exp.eval.episodes if split == "test" else 10**9)
    max_steps = max_steps if max_steps is not None else exp.eval.max_steps
    workers = workers if workers is not None else exp.eval.workers
    batch_worlds = batch_worlds if batch_worlds is not None else exp.eval.batch_worlds
    video = exp.eval.video if video is None else video
    from mgwarp.tasks import list_tasks
    from mgwarp.tasks.batch import check_device, check_worlds

    unknown = [t for t in tasks if t not in list_tasks()]
    if unknown:
        raise ValueError(f"--tasks: expected names from {', '.join(list_tasks())}, got {', '.join(map(repr, unknown))}")
    check_worlds(batch_worlds)
    out_dir = eval_dir(run_dir, ckpt, split, seed, exp.eval.seed)
    check_writable(out_dir, "RUN")  # before any episode is run
    video_dir = out_dir / "videos" if video else None
    policy = Policy(run_dir, ckpt, device or exp.device, exp)  # load once here: a bad checkpoint fails before any physics
    if batch_worlds:
        check_device(warp_device(policy.device), "--device")  # so does a device Warp cannot batch worlds on
    episode_exp = seed_experiment(exp, seed) if split == "test" else exp
    specs = stored_episodes(episode_exp, tasks, episodes, split, config=str(config_path(run_dir)))
    records: list[dict] = []
    if batch_worlds:
        with torch_threads(1):
            records = run_batched(policy, specs, max_steps, batch_worlds, video_dir, progress)
    elif workers == 1:
        with torch_threads(1):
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
    if split == "test":
        summary.update(seed=seed, test_split=str(Path(episode_exp.data.root) / "test"))
    write_results(out_dir, records, summary)
    return summary, out_dir


def seeds_dir(run_dir: Path, ckpt: str, seeds: list[int]) -> Path:
    """Where :func:`evaluate_seeds` writes the pooled results: ``eval/<ckpt>-seeds-<a>-<b>-...``."""
    return eval_root(run_dir) / f"{ckpt}-seeds-{'-'.join(map(str, seeds))}"


def evaluate_seeds(run_dir: str | Path, seeds: list[int], ckpt: str = "last", tasks: list[str] | None = None,
                   episodes: int | None = None, max_steps: int | None = None, workers: int | None = None,
                   video: bool | None = None, device: str | None = None, progress=None,
                   batch_worlds: int | None = None) -> tuple[dict, Path, list[tuple[int, dict, Path]]]:
    """:func:`evaluate` on the test split of each base seed (each in its own :func:`eval_dir`), then the counts pooled
    over all of them (per task: the successes and episodes of every seed summed; categories and the Average from those,
    as :func:`~mgwarp.evaluation.tables.count_stats`), written to :func:`seeds_dir` (summary.json with ``per_seed``,
    success.md with one column per seed, success.csv). ``progress(seed, done, total)``.

    Returns (pooled summary, its directory, [(seed, summary, directory)])."""
    check_eval_args(episodes, max_steps, workers, None, batch_worlds, "test", seeds)
    run_dir = Path(run_dir)
    pooled_dir = seeds_dir(run_dir, ckpt, seeds)
    check_writable(pooled_dir, "RUN")
    results, records = [], []
    for sd in seeds:
        summary, out = evaluate(run_dir, ckpt, tasks, episodes, max_steps, workers, video, device, sd,
                                progress=(lambda d, n, sd=sd: progress(sd, d, n)) if progress else None,
                                batch_worlds=batch_worlds)
        results.append((sd, summary, out))
        records += tables.read_records(out / "episodes.jsonl")
    pooled = tables.summarize(records)
    first = results[0][1]
    pooled.update(run=str(run_dir), checkpoint=first["checkpoint"], checkpoint_step=first["checkpoint_step"],
                  max_steps=first["max_steps"], split="test", seeds=list(seeds),
                  per_seed=[{"seed": sd, "dir": str(out), "test_split": s["test_split"], "stats": s["stats"]}
                            for sd, s, out in results])
    atomic_write_text(pooled_dir / "summary.json", tables.to_json(pooled))
    atomic_write_text(pooled_dir / "success.md", seeds_markdown(pooled))
    atomic_write_text(pooled_dir / "success.csv", seeds_csv(pooled))
    return pooled, pooled_dir, results


def _seed_cells(pooled: dict) -> list[tuple[str, list[str]]]:
    """(row name, [successes/episodes of each seed]) for the tasks, categories and Average of a pooled summary."""
    out = []
    for name, key in [(t, ("tasks", t)) for t in pooled["stats"]["tasks"]] + \
            [(f"[{c}]", ("categories", c)) for c in pooled["stats"]["categories"]] + [("Average", ("average", None))]:
        cells = []
        for ps in pooled["per_seed"]:
            st = ps["stats"][key[0]] if key[1] is None else ps["stats"][key[0]].get(key[1])
            cells.append(f"{st['successes']}/{st['episodes']}" if st else "")
        out.append((name, cells))
    return out


def seeds_markdown(pooled: dict) -> str:
    """The pooled table of :func:`evaluate_seeds`: each seed's successes/episodes, then the pooled count, rate, interval."""
    seeds = [ps["seed"] for ps in pooled["per_seed"]]
    head = ["name", *(f"seed {sd}" for sd in seeds), "pooled", "success %", f"{tables.CONFIDENCE} interval"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(" --- " for _ in head) + "|"]
    for (name, cells), (_, count, pct, ci) in zip(_seed_cells(pooled), tables.text_rows(pooled)):
        lines.append("| " + " | ".join([name, *cells, count, pct, ci]) + " |")
    return "\n".join(lines) + "\n\nPooled over the test splits of base seeds " + ", ".join(map(str, seeds)) + ". " \
        + tables.INTERVAL_NOTE + "\n"


def seeds_csv(pooled: dict) -> str:
    rows, cols = tables.summary_rows(pooled)
    seeds = [ps["seed"] for ps in pooled["per_seed"]]
    for row, (_, cells) in zip(rows, _seed_cells(pooled)):
        for sd, c in zip(seeds, cells):
            k, n = c.split("/") if c else ("", "")
            row[f"seed {sd} successes"], row[f"seed {sd} episodes"] = k, n
    extra = [f"seed {sd} {w}" for sd in seeds for w in ("successes", "episodes")]
    return tables.to_csv(rows, cols + extra)


__all__ = [
    "CATEGORY_OF", "check_eval_args", "EpisodeSpec", "eval_dir", "evaluate", "evaluate_seeds", "execute_step", "MAX_SEED",
    "NON_FINITE", "NonFinitePolicyOutput", "parse_seeds", "Policy", "run_batched", "run_episode", "seed_experiment",
    "seed_split_root", "seeds_dir", "SPLITS", "stored_episodes", "stored_test_episodes", "torch_threads", "write_results",
]
