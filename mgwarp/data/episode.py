"""The on-disk episode format: one HDF5 file per demonstration. The single contract between tasks and training.

Layout (``FORMAT_VERSION`` 1; T frames at ``dt`` seconds; K keyframes; F recorded supervision frames; V supervision views):

    attrs: format_version, task, variation, instruction, seed, split, success, dt, image_size
    /state/gripper_pose        [T, 7]  float32  end-effector position xyz + quaternion (x, y, z, w), RLBench's layout
    /state/gripper_open        [T]     float32  1 open, 0 closed (the commanded state)
    /state/finger_positions    [T, 2]  float32  metres, each finger's joint position
    /state/joint_positions     [T, J]  float32  robot joints (mount + fingers)
    /state/joint_velocities    [T, J]  float32  (for the keyframe heuristic)
    /state/ignore_collisions   [T]     float32  the motion layer's flag while moving towards the next keyframe
    /state/body_q              [T, B, 7] float32  optional: every Newton body's pose (xyz + quat x, y, z, w) per frame, for
                                        replay (``mg view``); files without it are replayed by re-running the expert
    /keyframes/index           [K]     int64    frame indices, increasing; the last is T - 1
    /keyframes/action          [K, 9]  float32  RLBench action at each keyframe: xyz, quat (x, y, z, w), open, ignore_collisions
    /cameras/<name>/rgb        [T, H, W, 3] uint8     per-frame input cameras (``front``; optional shoulders, wrist)
    /cameras/<name>/depth      [T, H, W]    uint16    forward depth in millimetres (0 = no return)
    /cameras/<name>/K          [3, 3]       float32
    /cameras/<name>/viewmat    [4, 4] or [T, 4, 4] float32  world-to-camera, OpenCV (mgwarp.kernels.camera)
    /views/frame_index         [F]          int64     frames at which supervision views were recorded
    /views/rgb                 [F, V, H, W, 3] uint8
    /views/depth               [F, V, H, W]    uint16 millimetres
    /views/K                   [V, 3, 3]    float32
    /views/viewmat             [V, 4, 4]    float32

Files are written under a temporary name and renamed when complete, so a file that exists is whole.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import atomic_path

FORMAT_VERSION = 1
DEPTH_SCALE = 1000.0  # depth stored as uint16 millimetres
MAX_DEPTH_M = 65.535


@dataclass
class CameraStream:
    rgb: np.ndarray  # [T, H, W, 3] uint8
    depth: np.ndarray  # [T, H, W] float32 metres
    K: np.ndarray  # [3, 3]
    viewmat: np.ndarray  # [4, 4] or [T, 4, 4]


@dataclass
class Episode:
    task: str
    variation: int
    instruction: str
    seed: int
    split: str
    success: bool
    dt: float
    gripper_pose: np.ndarray  # [T, 7]
    gripper_open: np.ndarray  # [T]
    finger_positions: np.ndarray  # [T, 2]
    joint_positions: np.ndarray  # [T, J]
    joint_velocities: np.ndarray  # [T, J]
    ignore_collisions: np.ndarray  # [T]
    keyframes: np.ndarray  # [K] int
    actions: np.ndarray  # [K, 9]
    cameras: dict[str, CameraStream] = field(default_factory=dict)
    view_frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # [F]
    view_rgb: np.ndarray | None = None  # [F, V, H, W, 3] uint8
    view_depth: np.ndarray | None = None  # [F, V, H, W] float32 metres
    view_K: np.ndarray | None = None  # [V, 3, 3]
    view_viewmat: np.ndarray | None = None  # [V, 4, 4]
    body_q: np.ndarray | None = None  # [T, B, 7] optional

    @property
    def num_frames(self) -> int:
        return int(self.gripper_pose.shape[0])


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres; invalid (<= 0, NaN, inf) and out-of-range depths become 0."""
    d = np.asarray(depth)
    if d.dtype not in (np.float32, np.float64):
        d = d.astype(np.float64)
    valid = (d > 0) & (d <= np.float64(MAX_DEPTH_M))  # compared in float64; NaN and +-inf fail it
    mm = np.multiply(d, DEPTH_SCALE, dtype=np.float64)  # float32 input widens exactly: same as converting first
    np.rint(mm, out=mm)
    mm[~valid] = 0.0
    # (half of a demo's write time went to nan_to_num, where and the float64 copies of the old form)
    return mm.astype(np.uint16)


def mm_to_depth(mm: np.ndarray) -> np.ndarray:
    return np.asarray(mm, dtype=np.float32) / np.float32(DEPTH_SCALE)


def validate(ep: Episode) -> None:
    """Raise ValueError naming the field when shapes or values are inconsistent."""
    T = ep.num_frames
    for name, arr, tail in [
        ("gripper_pose", ep.gripper_pose, (7,)),
        ("gripper_open", ep.gripper_open, ()),
        ("finger_positions", ep.finger_positions, (2,)),
        ("ignore_collisions", ep.ignore_collisions, ()),
    ]:
        if arr.shape != (T,) + tail:
            raise ValueError(f"episode.{name}: expected shape {(T,) + tail}, got {arr.shape}")
    if ep.joint_positions.shape[0] != T or ep.joint_velocities.shape != ep.joint_positions.shape:
        raise ValueError(f"episode.joint_positions/joint_velocities: expected matching [T={T}, J], got {ep.joint_positions.shape} and {ep.joint_velocities.shape}")
    kf = np.asarray(ep.keyframes)
    if kf.ndim != 1 or len(kf) == 0 or np.any(np.diff(kf) <= 0) or kf[0] < 0 or kf[-1] >= T:
        raise ValueError(f"episode.keyframes: expected increasing frame indices in [0, {T}), got {kf.tolist()}")
    if ep.actions.shape != (len(kf), 9):
        raise ValueError(f"episode.actions: expected shape ({len(kf)}, 9), got {ep.actions.shape}")
    if ep.body_q is not None and (ep.body_q.ndim != 3 or ep.body_q.shape[0] != T or ep.body_q.shape[2] != 7):
        raise ValueError(f"episode.body_q: expected shape [T={T}, B, 7], got {ep.body_q.shape}")
    for name, cam in ep.cameras.items():
        if cam.rgb.dtype != np.uint8 or cam.rgb.ndim != 4 or cam.rgb.shape[0] != T or cam.rgb.shape[-1] != 3:
            raise ValueError(f"episode.cameras.{name}.rgb: expected uint8 [T={T}, H, W, 3], got {cam.rgb.dtype} {cam.rgb.shape}")
        if cam.depth.shape != cam.rgb.shape[:3]:
            raise ValueError(f"episode.cameras.{name}.depth: expected shape {cam.rgb.shape[:3]}, got {cam.depth.shape}")
        if cam.viewmat.shape not in ((4, 4), (T, 4, 4)):
            raise ValueError(f"episode.cameras.{name}.viewmat: expected [4, 4] or [{T}, 4, 4], got {cam.viewmat.shape}")
    if ep.view_rgb is not None:
        F = len(ep.view_frames)
        if ep.view_rgb.shape[0] != F or ep.view_depth is None or ep.view_depth.shape != ep.view_rgb.shape[:4]:
            raise ValueError(f"episode.view_rgb/view_depth: expected [F={F}, V, H, W(, 3)], got {ep.view_rgb.shape} and {None if ep.view_depth is None else ep.view_depth.shape}")
        V = ep.view_rgb.shape[1]
        if ep.view_K is None or ep.view_K.shape != (V, 3, 3) or ep.view_viewmat is None or ep.view_viewmat.shape != (V, 4, 4):
            raise ValueError(f"episode.view_K/view_viewmat: expected [{V}, 3, 3] and [{V}, 4, 4]")


def write_episode(path: str | Path, ep: Episode, compression: str | None = "lzf") -> Path:
    """Write atomically (temporary name, then rename)."""
    import h5py

    validate(ep)
    path = Path(path)
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs.update(
                format_version=FORMAT_VERSION,
                task=ep.task,
                variation=int(ep.variation),
                instruction=ep.instruction,
                seed=int(ep.seed),
                split=ep.split,
                success=bool(ep.success),
                dt=float(ep.dt),
            )
            kw = {"compression": compression} if compression else {}
            s = f.create_group("state")
            for name in ("gripper_pose", "gripper_open", "finger_positions", "joint_positions", "joint_velocities", "ignore_collisions"):
                s.create_dataset(name, data=np.asarray(getattr(ep, name), np.float32))
            if ep.body_q is not None:
                s.create_dataset("body_q", data=np.asarray(ep.body_q, np.float32), **kw)
            k = f.create_group("keyframes")
            k.create_dataset("index", data=np.asarray(ep.keyframes, np.int64))
            k.create_dataset("action", data=np.asarray(ep.actions, np.float32))
            cams = f.create_group("cameras")
            for name, cam in ep.cameras.items():
                g = cams.create_group(name)
                g.create_dataset("rgb", data=cam.rgb, chunks=(1,) + cam.rgb.shape[1:], **kw)
                g.create_dataset("depth", data=depth_to_mm(cam.depth), chunks=(1,) + cam.depth.shape[1:], **kw)
                g.create_dataset("K", data=np.asarray(cam.K, np.float32))
                g.create_dataset("viewmat", data=np.asarray(cam.viewmat, np.float32))
            if ep.view_rgb is not None:
                v = f.create_group("views")
                v.create_dataset("frame_index", data=np.asarray(ep.view_frames, np.int64))
                v.create_dataset("rgb", data=ep.view_rgb, chunks=(1, 1) + ep.view_rgb.shape[2:], **kw)
                v.create_dataset("depth", data=depth_to_mm(ep.view_depth), chunks=(1, 1) + ep.view_depth.shape[2:], **kw)
                v.create_dataset("K", data=np.asarray(ep.view_K, np.float32))
                v.create_dataset("viewmat", data=np.asarray(ep.view_viewmat, np.float32))
    return path


def read_episode(path: str | Path, images: bool = True) -> Episode:
    """Read a whole episode (``images=False`` skips camera and view pixels for quick summaries)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode file not found: {path}")
    with h5py.File(path, "r") as f:
        a = f.attrs
        if int(a.get("format_version", -1)) != FORMAT_VERSION:
            raise ValueError(f"{path}: expected episode format_version {FORMAT_VERSION}, got {a.get('format_version')}")
        s = f["state"]
        cams = {}
        for name, g in f["cameras"].items():
            cams[name] = CameraStream(
                rgb=g["rgb"][()] if images else np.zeros((0,), np.uint8),
                depth=mm_to_depth(g["depth"][()]) if images else np.zeros((0,), np.float32),
                K=g["K"][()],
                viewmat=g["viewmat"][()],
            )
        ep = Episode(
            task=str(a["task"]),
            variation=int(a["variation"]),
            instruction=str(a["instruction"]),
            seed=int(a["seed"]),
            split=str(a["split"]),
            success=bool(a["success"]),
            dt=float(a["dt"]),
            gripper_pose=s["gripper_pose"][()],
            gripper_open=s["gripper_open"][()],
            finger_positions=s["finger_positions"][()],
            joint_positions=s["joint_positions"][()],
            joint_velocities=s["joint_velocities"][()],
            ignore_collisions=s["ignore_collisions"][()],
            keyframes=f["keyframes/index"][()],
            actions=f["keyframes/action"][()],
            cameras=cams,
            body_q=s["body_q"][()] if "body_q" in s else None,
        )
        if "views" in f:
            v = f["views"]
            ep.view_frames = v["frame_index"][()]
            ep.view_K = v["K"][()]
            ep.view_viewmat = v["viewmat"][()]
            if images:
                ep.view_rgb = v["rgb"][()]
                ep.view_depth = mm_to_depth(v["depth"][()])
    return ep


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
