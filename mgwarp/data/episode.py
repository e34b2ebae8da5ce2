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

Files are written under a temporary name and renamed when complete, so a file that exists was whole when written. What
can still happen to it later (truncation, a flipped bit, a file from elsewhere) is caught by :func:`check_episode_file`
(structure, values, and the checksum of the split's index.json) and by :func:`read_episode`, which validates what it reads;
both report one line naming the file and the field.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mgwarp.io import atomic_path
from mgwarp.rig import FRONT

FORMAT_VERSION = 1
DEPTH_SCALE = 1000.0  # depth stored as uint16 millimetres
MAX_DEPTH_M = 65.535
QUAT_TOL = 1e-3  # |norm - 1| allowed for stored quaternions (float32 writes are within 1e-6)
POSITION_LIMIT = 10.0  # metres: every stored position lies within +-10 m of the world origin (the workspace is ~1 m)

ATTRS = ("format_version", "task", "variation", "instruction", "seed", "split", "success", "dt")
STATE = ("gripper_pose", "gripper_open", "finger_positions", "joint_positions", "joint_velocities", "ignore_collisions")
CAMERA_DATASETS = ("rgb", "depth", "K", "viewmat")
VIEW_DATASETS = ("frame_index", "rgb", "depth", "K", "viewmat")


class EpisodeError(ValueError):
    """A demo file that cannot be used: the message is one line naming the file and what is wrong with it."""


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
    return mm.astype(np.uint16)


def mm_to_depth(mm: np.ndarray) -> np.ndarray:
    return np.asarray(mm, dtype=np.float32) / np.float32(DEPTH_SCALE)


def as_stored_depth(depth: np.ndarray) -> np.ndarray:
    """Metres -> the metres a stored episode gives back (millimetre rounding, invalid depths 0): what training reads, so
    closed-loop evaluation feeds the policy the same quantization (a policy fitted to demos can hinge on 0.5 mm)."""
    return mm_to_depth(depth_to_mm(depth))


def validate(ep: Episode, images: bool = True) -> None:
    """Raise ValueError naming the field when shapes or values are inconsistent: shapes against the frame count, every float
    finite, quaternions of unit norm (within ``QUAT_TOL``), positions within ``POSITION_LIMIT`` of the origin.

    ``images=False``: the camera and view pixel arrays are not checked (a summary read skips them). Image fields may also be
    h5py datasets (only their ``shape``, ``ndim`` and ``dtype`` are used), so a file is checked without reading its pixels."""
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
        raise ValueError(
            f"episode.joint_positions/joint_velocities: expected matching [T={T}, J], got {ep.joint_positions.shape} and {ep.joint_velocities.shape}"
        )
    kf = np.asarray(ep.keyframes)
    if kf.ndim != 1 or len(kf) == 0 or np.any(np.diff(kf) <= 0) or kf[0] < 0 or kf[-1] >= T:
        raise ValueError(f"episode.keyframes: expected increasing frame indices in [0, {T}), got {kf.tolist()}")
    if ep.actions.shape != (len(kf), 9):
        raise ValueError(f"episode.actions: expected shape ({len(kf)}, 9), got {ep.actions.shape}")
    if ep.body_q is not None and (ep.body_q.ndim != 3 or ep.body_q.shape[0] != T or ep.body_q.shape[2] != 7):
        raise ValueError(f"episode.body_q: expected shape [T={T}, B, 7], got {ep.body_q.shape}")
    finite = [
        ("gripper_pose", ep.gripper_pose),
        ("gripper_open", ep.gripper_open),
        ("finger_positions", ep.finger_positions),
        ("joint_positions", ep.joint_positions),
        ("joint_velocities", ep.joint_velocities),
        ("ignore_collisions", ep.ignore_collisions),
        ("actions", ep.actions),
    ]
    finite += [(f"cameras.{n}.{k}", getattr(c, k)) for n, c in ep.cameras.items() for k in ("K", "viewmat")]
    finite += [(k, getattr(ep, k)) for k in ("view_K", "view_viewmat") if getattr(ep, k) is not None]
    if ep.body_q is not None:
        finite.append(("body_q", ep.body_q))
    for name, arr in finite:
        _check_finite(name, arr)
    for name, arr in (("gripper_pose", ep.gripper_pose), ("actions", ep.actions)):
        a = np.asarray(arr, np.float64)
        norm = np.linalg.norm(a[:, 3:7], axis=1)
        off = np.abs(norm - 1.0) > QUAT_TOL
        if off.any():
            i = int(np.argmax(off))
            raise ValueError(
                f"episode.{name}[{i}, 3:7]: expected a unit quaternion (norm 1 +- {QUAT_TOL:g}), got norm {norm[i]:.6g}"
            )
        far = np.abs(a[:, :3]) > POSITION_LIMIT
        if far.any():
            i, j = (int(x) for x in np.argwhere(far)[0])
            raise ValueError(f"episode.{name}[{i}, {j}]: expected a position within +-{POSITION_LIMIT:g} m, got {a[i, j]:.6g}")
    if not images:
        return
    for name, cam in ep.cameras.items():
        if cam.rgb.dtype != np.uint8 or cam.rgb.ndim != 4 or cam.rgb.shape[0] != T or cam.rgb.shape[-1] != 3:
            raise ValueError(f"episode.cameras.{name}.rgb: expected uint8 [T={T}, H, W, 3], got {cam.rgb.dtype} {cam.rgb.shape}")
        if cam.depth.shape != cam.rgb.shape[:3]:
            raise ValueError(f"episode.cameras.{name}.depth: expected shape {cam.rgb.shape[:3]}, got {cam.depth.shape}")
        if cam.viewmat.shape not in ((4, 4), (T, 4, 4)):
            raise ValueError(f"episode.cameras.{name}.viewmat: expected [4, 4] or [{T}, 4, 4], got {cam.viewmat.shape}")
        if cam.K.shape != (3, 3):
            raise ValueError(f"episode.cameras.{name}.K: expected shape (3, 3), got {cam.K.shape}")
    if ep.view_rgb is not None:
        F = len(ep.view_frames)
        if ep.view_rgb.shape[0] != F or ep.view_depth is None or ep.view_depth.shape != ep.view_rgb.shape[:4]:
            raise ValueError(
                f"episode.view_rgb/view_depth: expected [F={F}, V, H, W(, 3)], got {ep.view_rgb.shape} and {None if ep.view_depth is None else ep.view_depth.shape}"
            )
        V = ep.view_rgb.shape[1]
        if ep.view_K is None or ep.view_K.shape != (V, 3, 3) or ep.view_viewmat is None or ep.view_viewmat.shape != (V, 4, 4):
            raise ValueError(f"episode.view_K/view_viewmat: expected [{V}, 3, 3] and [{V}, 4, 4]")
        vf = np.asarray(ep.view_frames)
        if F and (vf.min() < 0 or vf.max() >= T):
            raise ValueError(f"episode.view_frames: expected frame indices in [0, {T}), got {vf.min()}..{vf.max()}")


def _check_finite(name: str, arr) -> None:
    a = np.asarray(arr)
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        idx = tuple(int(x) for x in np.argwhere(~np.isfinite(a))[0])
        raise ValueError(f"episode.{name}{list(idx)}: expected a finite number, got {a[idx]}")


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
            for name in (
                "gripper_pose",
                "gripper_open",
                "finger_positions",
                "joint_positions",
                "joint_velocities",
                "ignore_collisions",
            ):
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
                assert ep.view_depth is not None  # validate() requires both
                v = f.create_group("views")
                v.create_dataset("frame_index", data=np.asarray(ep.view_frames, np.int64))
                v.create_dataset("rgb", data=ep.view_rgb, chunks=(1, 1) + ep.view_rgb.shape[2:], **kw)
                v.create_dataset("depth", data=depth_to_mm(ep.view_depth), chunks=(1, 1) + ep.view_depth.shape[2:], **kw)
                v.create_dataset("K", data=np.asarray(ep.view_K, np.float32))
                v.create_dataset("viewmat", data=np.asarray(ep.view_viewmat, np.float32))
    return path


def _dataset(f, name: str, path: Path, data: bool = True):
    """``f[name]`` (its values when ``data``), a missing or unreadable dataset raising EpisodeError naming file and dataset."""
    try:
        d = f[name]
    except KeyError:
        raise EpisodeError(f"{path}: missing dataset /{name} (an incomplete or foreign file; rebuild it)") from None
    if not data:
        return d
    try:
        return d[()]
    except (OSError, ValueError, RuntimeError) as e:  # a damaged chunk: HDF5's checksum or the decompressor fails
        raise EpisodeError(f"{path}: /{name}: unreadable data ({_first_line(e)}; the file is corrupt, rebuild it)") from None


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return text[0] if text else type(e).__name__


def open_episode_file(path: str | Path):
    """An h5py File of an episode opened read-only; a missing, empty, truncated or non-HDF5 file -> one-line error."""
    import h5py

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"episode file not found: {path}")
    size = path.stat().st_size
    if size == 0:
        raise EpisodeError(f"{path}: empty file (0 bytes), expected an HDF5 episode; rebuild it")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        why = "truncated" if "truncated" in str(e) else "not a readable HDF5 file"
        raise EpisodeError(f"{path}: {why} ({size} bytes; {_first_line(e)}); rebuild it") from None
    try:
        version = f.attrs.get("format_version", None)
        if version is None or int(version) != FORMAT_VERSION:
            raise EpisodeError(f"{path}: expected episode format_version {FORMAT_VERSION}, got {version!r}")
        missing = [a for a in ATTRS if a not in f.attrs]
        if missing:
            raise EpisodeError(f"{path}: missing attribute(s) {', '.join(missing)} (an incomplete or foreign file; rebuild it)")
    except BaseException:
        f.close()
        raise
    return f


class EpisodeFile:
    """A lazy read-only view of one episode file: small arrays and single frames on demand, pixels never read in bulk (the
    training dataset's per-item reads). The one reader of the format's keys besides :func:`read_episode`.

    Opened with :func:`open_episode_file` (format version and attributes checked); ``close()`` or use as a context manager.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.f = open_episode_file(self.path)

    def close(self) -> None:
        self.f.close()

    def __enter__(self) -> EpisodeFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # attributes and small arrays
    @property
    def variation(self) -> int:
        return int(self.f.attrs["variation"])

    @property
    def seed(self) -> int:
        return int(self.f.attrs["seed"])

    @property
    def instruction(self) -> str:
        return str(self.f.attrs["instruction"])

    @property
    def num_frames(self) -> int:
        return int(self.f["state/gripper_pose"].shape[0])

    def keyframes(self) -> np.ndarray:
        return self.f["keyframes/index"][()]

    def actions(self) -> np.ndarray:
        """[K, 9] float32, every keyframe's action."""
        return self.f["keyframes/action"][()].astype(np.float32)

    def action(self, k: int) -> np.ndarray:
        """[9] float32, keyframe k's action."""
        return self.f["keyframes/action"][k].astype(np.float32)

    def gripper_open(self, t: int) -> float:
        return self.f["state/gripper_open"][t]

    def finger_positions(self, t: int) -> np.ndarray:
        return self.f["state/finger_positions"][t]

    # input cameras
    @property
    def cameras(self) -> list[str]:
        return list(self.f["cameras"]) if "cameras" in self.f else []

    def camera_size(self, cam: str) -> tuple[int, int]:
        return tuple(self.f[f"cameras/{cam}/rgb"].shape[1:3])

    def camera_frame(self, cam: str, t: int) -> dict[str, np.ndarray]:
        """Frame t of an input camera: rgb [H,W,3] uint8, depth [H,W] float32 metres, K [3,3] and viewmat [4,4] float32."""
        g = self.f[f"cameras/{cam}"]
        vm = g["viewmat"]
        viewmat = vm[t] if vm.ndim == 3 else vm[()]  # the wrist camera moves: [T, 4, 4]
        return {
            "rgb": g["rgb"][t],
            "depth": mm_to_depth(g["depth"][t]),
            "K": g["K"][()].astype(np.float32),
            "viewmat": viewmat.astype(np.float32),
        }

    # supervision views
    def view_frames(self) -> np.ndarray:
        """[F] frames with recorded supervision views (none: empty)."""
        return self.f["views/frame_index"][()] if "views" in self.f else np.zeros(0, np.int64)

    @property
    def num_views(self) -> int:
        return int(self.f["views/rgb"].shape[1]) if "views" in self.f else 0

    def view_size(self) -> tuple[int, int] | None:
        return tuple(self.f["views/rgb"].shape[2:4]) if "views" in self.f else None

    def view(self, row: int, v: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Supervision view v at recorded frame ``row`` (an index into :meth:`view_frames`): rgb uint8, viewmat, K float32."""
        return self.f["views/rgb"][row, v], self.f["views/viewmat"][v].astype(np.float32), self.f["views/K"][v].astype(np.float32)


def read_episode(path: str | Path, images: bool = True) -> Episode:
    """Read a whole episode and validate it (:func:`validate`); a bad file raises EpisodeError, one line naming file and field.

    ``images=False`` skips the camera and view pixels (quick summaries; their datasets' shapes are still checked)."""
    path = Path(path)
    with open_episode_file(path) as f:
        a = f.attrs

        def ds(name, data=True):
            return _dataset(f, name, path, data)

        cams = {}
        if "cameras" not in f or FRONT not in f["cameras"]:
            raise EpisodeError(f"{path}: missing dataset /cameras/front (an incomplete or foreign file; rebuild it)")
        for name in f["cameras"]:
            g = f"cameras/{name}"
            cams[name] = CameraStream(
                rgb=ds(f"{g}/rgb", images),
                depth=mm_to_depth(ds(f"{g}/depth")) if images else ds(f"{g}/depth", False),
                K=ds(f"{g}/K"),
                viewmat=ds(f"{g}/viewmat"),
            )
        ep = Episode(
            task=str(a["task"]),
            variation=int(a["variation"]),
            instruction=str(a["instruction"]),
            seed=int(a["seed"]),
            split=str(a["split"]),
            success=bool(a["success"]),
            dt=float(a["dt"]),
            **{k: ds(f"state/{k}") for k in STATE},
            keyframes=ds("keyframes/index"),
            actions=ds("keyframes/action"),
            cameras=cams,
            body_q=ds("state/body_q") if "state" in f and "body_q" in f["state"] else None,
        )
        if "views" in f:
            ep.view_frames = ds("views/frame_index")
            ep.view_K = ds("views/K")
            ep.view_viewmat = ds("views/viewmat")
            ep.view_rgb = ds("views/rgb", images)
            ep.view_depth = mm_to_depth(ds("views/depth")) if images else ds("views/depth", False)
        try:
            validate(ep)  # h5py datasets stand in for unread pixels: only their shapes are checked
        except ValueError as e:
            raise EpisodeError(f"{path}: {e}") from None
        if not images:  # never hand out h5py datasets of a closed file
            for cam in ep.cameras.values():
                cam.rgb, cam.depth = np.zeros((0,), np.uint8), np.zeros((0,), np.float32)
            if ep.view_rgb is not None:
                ep.view_rgb = ep.view_depth = None
    return ep


def check_episode_file(path: str | Path, sha256: str | None = None, size: int | None = None, deep: bool = False) -> str | None:
    """Why ``path`` is not a complete, uncorrupted episode, or None when it is.

    Complete: it opens, has every attribute and dataset of the format with consistent shapes and valid values (small arrays
    are read; pixels are not, unless ``deep``), and matches ``size`` / ``sha256`` (from the split's index.json) when given.
    ``deep`` also decompresses every pixel dataset (finds a damaged chunk in a file the index does not list)."""
    path = Path(path)
    try:
        if size is not None and path.stat().st_size != size:
            return f"size {path.stat().st_size} bytes, index.json says {size}"
        if sha256 is not None and file_sha256(path) != sha256:
            return "contents do not match the sha256 in index.json (corrupt)"
        read_episode(path, images=deep)
    except (EpisodeError, FileNotFoundError) as e:
        msg = str(e)
        return msg[len(str(path)) + 2 :] if msg.startswith(f"{path}: ") else msg
    except OSError as e:
        return f"unreadable ({_first_line(e)})"
    return None


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


__all__ = [
    "as_stored_depth",
    "ATTRS",
    "CAMERA_DATASETS",
    "CameraStream",
    "check_episode_file",
    "DEPTH_SCALE",
    "depth_to_mm",
    "Episode",
    "EpisodeError",
    "EpisodeFile",
    "file_sha256",
    "FORMAT_VERSION",
    "MAX_DEPTH_M",
    "mm_to_depth",
    "open_episode_file",
    "POSITION_LIMIT",
    "QUAT_TOL",
    "read_episode",
    "STATE",
    "validate",
    "VIEW_DATASETS",
    "write_episode",
]
