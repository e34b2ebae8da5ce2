"""Training samples from the HDF5 demos written by ``mg generate-demos`` (format: :mod:`mgwarp.data.episode`).

**Sample construction** (the official demo augmentation): start frames i = 0, ``sample_every``, 2 * ``sample_every``, ... before the
last keyframe. From each start the remaining keyframes are walked; each step of the walk is one sample: the observation at the
previous step (the start frame, then the previous keyframe), the action at the keyframe (its RLBench action, the label), and the
*next* observation at that keyframe (for the last keyframe, the frame just before it). The walk step j gives the proprioception's time
channel, ``(1 - j / (max_steps - 1)) * 2 - 1`` clipped to [-1, 1], with ``max_steps = eval.max_steps`` in training and evaluation
alike (the official code uses 15 in training and 25 at test time).

Supervision views exist at the episode's recorded frames (``/views/frame_index``). A sample whose observation (or next observation)
frame has none is still a policy sample; its ``has_cur`` (``has_next``) flag is False and the render losses skip it.

**Sampling** is deterministic per step: :class:`StepSampler` draws, for step s, from ``numpy.random.default_rng([seed, s])`` a task
uniformly, a sample of that task uniformly and two independent supervision views (current, next) among the views its episode
recorded (the files' count; ``data.supervision_views`` only decides how many demo generation records). A resumed run therefore sees exactly
the batches the uninterrupted run would have, whatever the number of workers.

**Multi-process (DDP) sharding** -- the role of torch's ``DistributedSampler``: with ``world_size`` W processes and a per-process
``batch_size`` b, every process draws the same *global* batch of b * W items for step s (the same RNG stream as above, so the first
b * W draws of a one-process run with batch b * W) and keeps its slice ``[rank * b, (rank + 1) * b)``. The effective batch is
b * W; a resumed DDP run still sees exactly its uninterrupted batches, and sample g of a step's global batch is the same item
whatever W is.

**Input cameras** (``data.input_cameras``, :func:`camera_order`): the front camera always comes first; each further camera
(PerAct's left_shoulder, right_shoulder, wrist) adds ``<name>_rgb``, ``<name>_depth``, ``<name>_K`` and ``<name>_viewmat`` to
the items (the observation frame's; the wrist camera moves, so its viewmat is that frame's). Training and evaluation fuse every
input camera into the voxel grid; the Gaussian regressor uses the front camera's pixels only.

Workers: the dataset holds file paths and small index arrays only; each worker process opens its own read-only h5py handles on first
use (nothing is pickled but paths and integers).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mgwarp.observation import proprioception
from mgwarp.rig import FRONT, camera_order

from .episode import EpisodeError, EpisodeFile


@dataclass
class SampleRef:
    episode: int  # index into Dataset.files
    obs: int  # frame of the observation
    keyframe: int  # position in the episode's keyframe list (the action's keyframe)
    next_obs: int  # frame of the next observation
    step: int  # step of the walk (time channel)


def build_samples(keyframes: np.ndarray, num_frames: int, every: int) -> list[tuple[int, int, int, int]]:
    """(obs frame, keyframe position, next-obs frame, walk step) for every sample of one episode."""
    if every < 1:
        raise ValueError(f"data.sample_every: expected >= 1, got {every}")
    kf = [int(k) for k in keyframes]
    out = []
    for start in range(0, kf[-1], every):
        prev, step = start, 0
        for pos, k in enumerate(kf):
            if k <= start:
                continue
            nxt = k if pos < len(kf) - 1 else max(k - 1, 0)
            out.append((prev, pos, nxt, step))
            prev, step = k, step + 1
    return out


class DemoDataset(torch.utils.data.Dataset):
    """Map-style dataset; items are addressed by ``(sample, view_cur, view_next)`` tuples from :class:`StepSampler`."""

    def __init__(self, episodes: dict[str, list[Path]], sample_every: int, max_steps: int, image_size: int, cameras=(FRONT,)):
        self.cameras = camera_order(cameras)

        self.tasks = list(episodes)
        self.files: list[str] = []
        self.samples: list[SampleRef] = []
        self.task_samples: list[np.ndarray] = []
        self.instructions: list[str] = []
        self.view_frames: list[dict[int, int]] = []
        self.num_views: list[int] = []
        self.max_steps, self.image_size = max_steps, image_size
        for t in self.tasks:
            ids = []
            for path in episodes[t]:
                with EpisodeFile(path) as f:
                    have = f.cameras
                    for cam in self.cameras:
                        if cam not in have:
                            raise ValueError(
                                f"{path}: data.input_cameras asks for the {cam!r} camera, but this episode has only {have}; regenerate "
                                f"the demos with those cameras (delete them and run `mg generate-demos --config EXP.yaml`, which "
                                f"records data.input_cameras={self.cameras}, or use another data.root)"
                            )
                        size = f.camera_size(cam)
                        if tuple(size) != (image_size, image_size):
                            raise ValueError(
                                f"{path}: {cam} camera is {size[0]}x{size[1]}, expected data.image_size={image_size}"
                            )
                    kf, T, vf, V = f.keyframes(), f.num_frames, f.view_frames(), f.num_views
                    if V and f.view_size() != (image_size, image_size):
                        raise ValueError(f"{path}: supervision views are {f.view_size()}, expected data.image_size={image_size}")
                    instr = f.instruction
                e = len(self.files)
                self.files.append(str(path))
                self.instructions.append(instr)
                self.view_frames.append({int(fr): i for i, fr in enumerate(vf)})
                self.num_views.append(int(V))
                for obs, pos, nxt, step in build_samples(kf, T, sample_every):
                    ids.append(len(self.samples))
                    self.samples.append(SampleRef(e, obs, pos, nxt, step))
            if not ids:
                raise ValueError(f"task {t}: its episodes give no training samples (each needs a keyframe after frame 0)")
            self.task_samples.append(np.asarray(ids, np.int64))
        self._handles: dict = {}

    def __len__(self) -> int:
        return len(self.samples)

    def __getstate__(self):  # spawn-started workers get paths and indices, never open file handles
        state = dict(self.__dict__)
        state["_handles"] = {}
        return state

    def _file(self, e: int) -> EpisodeFile:
        key = (os.getpid(), e)  # handles are per process: a forked worker opens its own
        h = self._handles.get(key)
        if h is None:
            h = self._handles[key] = EpisodeFile(self.files[e])
        return h

    def views_of(self, idx: int) -> int:
        """How many supervision views the episode of sample ``idx`` recorded (what :class:`StepSampler` draws from)."""
        return self.num_views[self.samples[idx].episode]

    def _view(self, f: EpisodeFile, e: int, frame: int, v: int):
        H = self.image_size
        i = self.view_frames[e].get(frame)
        if i is None or self.num_views[e] == 0:
            return np.zeros((H, H, 3), np.uint8), np.eye(4, dtype=np.float32), np.eye(3, dtype=np.float32), False, -1
        if not 0 <= v < self.num_views[e]:
            raise IndexError(f"supervision view {v}: {self.files[e]} has {self.num_views[e]} views (0..{self.num_views[e] - 1})")
        rgb, viewmat, K = f.view(i, v)
        return rgb, viewmat, K, True, v

    def action(self, idx: int) -> np.ndarray:
        """The action label [9] of sample ``idx`` alone (no images read)."""
        s = self.samples[idx]
        return self._file(s.episode).action(s.keyframe)

    def __getitem__(self, item) -> dict:
        try:
            return self._item(item)
        except OSError as e:  # a damaged chunk in a file the start-up check passed (pixels are decompressed only here)
            path = self.files[self.samples[item[0]].episode]
            raise EpisodeError(
                f"{path}: unreadable data ({' '.join(str(e).split())}); the file is corrupt: rebuild it "
                "(mg check-demos --deep finds every such file)"
            ) from None

    def _item(self, item) -> dict:
        idx, vcur, vnext = item
        s = self.samples[idx]
        f = self._file(s.episode)
        cams = {}
        for name in self.cameras:
            for k, v in f.camera_frame(name, s.obs).items():
                cams[f"{name}_{k}"] = v
        action = f.action(s.keyframe)
        cur = self._view(f, s.episode, s.obs, vcur)
        nxt = self._view(f, s.episode, s.next_obs, vnext)
        return {
            **cams,
            "proprio": proprioception(f.gripper_open(s.obs), f.finger_positions(s.obs), s.step, self.max_steps),
            "action": action,
            "instruction": self.instructions[s.episode],
            "cur_rgb": cur[0],
            "cur_viewmat": cur[1],
            "cur_K": cur[2],
            "has_cur": cur[3],
            "cur_key": np.array([s.episode, s.obs, cur[4]], np.int64),
            "next_rgb": nxt[0],
            "next_viewmat": nxt[1],
            "next_K": nxt[2],
            "has_next": nxt[3],
        }


class StepSampler(torch.utils.data.Sampler):
    """Yields, for steps ``start .. stop-1``, one batch of ``(sample, view_cur, view_next)`` tuples each (see module docstring).

    ``rank``/``world_size``: this process's slice of the step's global batch of ``batch_size * world_size`` items (DDP); the
    defaults (0 of 1) give the whole batch. ``task_weights`` (``data.task_weights``, one per task of the dataset): each
    item's task is drawn with these probabilities (normalised) instead of uniformly; empty: uniform, the same draws as ever.
    """

    def __init__(
        self,
        dataset: DemoDataset,
        batch_size: int,
        seed: int,
        start: int,
        stop: int,
        rank: int = 0,
        world_size: int = 1,
        task_weights=(),
    ):
        if batch_size < 1:
            raise ValueError(f"train.batch_size: expected >= 1, got {batch_size}")
        if world_size < 1 or not 0 <= rank < world_size:
            raise ValueError(f"StepSampler: expected 0 <= rank < world_size, got rank {rank} of {world_size}")
        self.ds, self.batch_size, self.seed, self.start, self.stop = dataset, batch_size, seed, start, stop
        self.rank, self.world_size = rank, world_size
        self.task_p = task_probabilities(len(dataset.task_samples), task_weights)

    def __len__(self) -> int:
        return max(0, self.stop - self.start)

    def global_batch(self, step: int) -> list[tuple[int, int, int]]:
        """All ``batch_size * world_size`` items of step ``step``, in the order the ranks' slices take them."""
        rng = np.random.default_rng([self.seed, step])
        out = []
        for _ in range(self.batch_size * self.world_size):
            t = (
                int(rng.integers(len(self.ds.task_samples)))
                if self.task_p is None
                else int(rng.choice(len(self.task_p), p=self.task_p))
            )
            ids = self.ds.task_samples[t]
            idx = int(ids[rng.integers(len(ids))])
            views = max(1, self.ds.views_of(idx))  # the episode's own count (none recorded: view 0, flagged absent)
            out.append((idx, int(rng.integers(views)), int(rng.integers(views))))
        return out

    def batch(self, step: int) -> list[tuple[int, int, int]]:
        """This rank's slice of :meth:`global_batch` (the whole batch in one process)."""
        lo = self.rank * self.batch_size
        return self.global_batch(step)[lo : lo + self.batch_size]

    def __iter__(self):
        for s in range(self.start, self.stop):
            yield self.batch(s)


def task_probabilities(tasks: int, weights=()) -> np.ndarray | None:
    """Each task's probability of being drawn for a batch item: ``weights`` normalised, or None (uniform) when empty."""
    if not len(weights):
        return None
    w = np.asarray(weights, np.float64)
    if w.shape != (tasks,) or not np.all(np.isfinite(w) & (w > 0)):
        raise ValueError(f"data.task_weights: expected [] or {tasks} positive weights (one per task), got {list(weights)}")
    return w / w.sum()


def sampling_summary(ds: DemoDataset, batch_size: int, steps: int, world_size: int = 1, task_weights=()) -> list[str]:
    """What :class:`StepSampler` will show each task: its training samples and how often each is drawn (``mg train`` prints
    this at start). By default a task is drawn uniformly, so it gets 1/T of every batch whatever its sample count
    (``data.task_weights``: its weight's share); an *epoch* is ``len(ds)`` draws (as many as there are samples). A task
    with many samples sees each of them less often."""
    T, B = len(ds.tasks), batch_size * world_size
    p = task_probabilities(T, task_weights)
    share = np.full(T, 1.0 / T) if p is None else p
    demos = {t: len({ds.samples[i].episode for i in ids}) for t, ids in zip(ds.tasks, ds.task_samples)}
    N = len(ds)
    lines = [
        "training samples per task: "
        + ", ".join(f"{t} {len(ids)} ({demos[t]} demos)" for t, ids in zip(ds.tasks, ds.task_samples))
        + f"; {N} in all"
    ]
    per_epoch = ", ".join(f"{t} {N * s / len(ids):.2f}" for t, ids, s in zip(ds.tasks, ds.task_samples, share))
    per_run = ", ".join(f"{t} {steps * B * s / len(ids):.1f}" for t, ids, s in zip(ds.tasks, ds.task_samples, share))
    how = (
        f"each task 1/{T} of every batch"
        if p is None
        else "task shares of every batch " + ", ".join(f"{t} {s:.2f}" for t, s in zip(ds.tasks, share))
    )
    lines.append(
        f"sampling: {how}; an epoch ({N} samples drawn) is {N / B:.1f} steps of batch {B}; "
        f"times each sample is seen per epoch: {per_epoch}; over {steps} steps: {per_run}"
    )
    return lines


def collate(items: list[dict]) -> dict:
    out = {}
    for k in items[0]:
        vals = [it[k] for it in items]
        out[k] = vals if isinstance(vals[0], str) else torch.as_tensor(np.stack(vals))
    return out


def make_loader(dataset: DemoDataset, sampler: StepSampler, workers: int) -> torch.utils.data.DataLoader:
    if workers < 0:
        raise ValueError(f"train.workers: expected >= 0, got {workers}")
    return torch.utils.data.DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=workers,
        collate_fn=collate,
        persistent_workers=False,
        prefetch_factor=2 if workers > 0 else None,
        generator=torch.Generator(),  # its own seed source: creating the iterator must not advance the global RNG (resume)
    )


__all__ = [
    "build_samples",
    "collate",
    "DemoDataset",
    "make_loader",
    "SampleRef",
    "sampling_summary",
    "StepSampler",
    "task_probabilities",
]
