"""What ``mg view`` shows, as plain arrays: a demo or an evaluation episode replayed in its Newton scene, or one keyframe's
Gaussians. The page itself is :mod:`mgwarp.evaluation.viewer.page` (viser); ``--export scene.usd`` is :func:`export_usd`.

**Bodies** are the boxes of the episode's scene, rebuilt from its (task, variation, seed) exactly as demos and evaluation build
it (``TaskEnv.reset`` is deterministic). Their poses per frame come from

- a demo: its recorded ``/state/body_q``; a demo written before that dataset existed is replayed by running the task's expert
  again on CPU MuJoCo, accepted only if the replay reproduces the recorded gripper trajectory (else: an error naming the file);
- an evaluation episode (one line of ``episodes.jsonl``): the recorded actions executed again from the episode's reset, step
  by step as :func:`~mgwarp.evaluation.rollout.run_episode` does. CPU physics is bit-for-bit repeatable, so the replay
  reaches the recorded outcome; where it does not (an evaluation made with ``--batch-worlds``, whose mujoco_warp physics is
  not CPU MuJoCo's) the page says so beside the recorded outcome.

**Gaussians** of one keyframe transition are computed as ``mg render`` computes them (:mod:`mgwarp.evaluation.episode_renders`): the
regressor's Gaussians of the observation frame, the deformation predictor's future Gaussians under the demo's keyframe action,
and as ground truth the next observation frame's front and supervision depth lifted to coloured points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mgwarp.config import load_experiment
from mgwarp.runs import config_path
from mgwarp.data.episode import read_episode
from mgwarp.geometry import quat_to_matrix
from mgwarp.io import atomic_path
from mgwarp.rig import FRONT

# Newton (mgwarp.tasks), torch and the models are imported in the functions that need them: a replay page needs no torch,
# and building the page's arrays should not wait for Newton where a recorded episode has its poses.

REPLAY_TOLERANCE_M = 1e-4  # a re-run expert must reproduce the recorded gripper positions this closely


@dataclass
class Box:
    """One box shape: the body it rides on (-1: static), its pose in that body's frame (quat x, y, z, w), half extents, RGB 0..1."""

    name: str
    body: int
    pos: np.ndarray
    quat: np.ndarray
    half: np.ndarray
    color: np.ndarray


@dataclass
class Camera:
    """A camera of the episode: world-to-camera ``viewmat`` (OpenCV; [4,4], or [T,4,4] for one that moves), ``K``, image size,
    and the recorded images, ``images[i]`` taken at frame ``frames[i]`` (None: nothing recorded, rendered on demand)."""

    name: str
    viewmat: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    frames: np.ndarray | None = None
    images: np.ndarray | None = None

    def viewmat_at(self, t: int) -> np.ndarray:
        return self.viewmat[min(t, len(self.viewmat) - 1)] if self.viewmat.ndim == 3 else self.viewmat

    def image_at(self, t: int):
        """(frame, image) of the latest recorded image at or before frame ``t`` (the first one before any), or None."""
        if self.images is None or self.frames is None or not len(self.frames):
            return None
        i = max(int(np.searchsorted(self.frames, t, side="right")) - 1, 0)
        return int(self.frames[i]), self.images[i]


@dataclass
class Replay:
    """A demo or evaluation episode: per-frame body poses [T, B, 7] (xyz + quat x, y, z, w), the boxes, keyframes and targets."""

    title: str
    task: str
    variation: int
    seed: int
    instruction: str
    dt: float
    body_names: list[str]
    boxes: list[Box]
    body_q: np.ndarray
    keyframes: np.ndarray  # frame indices
    targets: np.ndarray  # [K, 8] the gripper's keyframe targets: xyz, quat (x, y, z, w), open
    cameras: list[Camera]
    source: str  # how the poses were obtained
    steps: list[dict] = field(default_factory=list)  # evaluation: per step frame, predicted [8], reached [7]
    outcome: dict | None = None  # evaluation: recorded success/reason/steps and the replay's
    image_size: int = 128
    bounds: tuple | None = None  # the workspace (x0, y0, z0, x1, y1, z1) the page opens framed on; None: every box

    @property
    def num_frames(self) -> int:
        return int(self.body_q.shape[0])


def occupied_points(replay: Replay, reach: float = 0.2) -> np.ndarray:
    """[N, 3]: every corner of every box over every frame, moved into ``replay.bounds`` grown by ``reach`` metres: what the
    page opens framed on. The workspace bounds alone reach 0.85 m above the table, mostly empty air; ``reach`` keeps
    the whole table (it covers the workspace with a 10-15 cm margin) but not a body that left the scene (a diverged one)."""
    pts = []
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
    for b in replay.boxes:
        local = (quat_to_matrix(b.quat) @ (signs * b.half).T).T + b.pos  # [8, 3] in its body's frame
        if b.body < 0:
            pts.append(local)
        else:
            q = replay.body_q[:, b.body]  # [T, 7]
            q = q[np.isfinite(q).all(1)]  # an evaluation's last frame may hold a diverged (non-finite) state
            pts.append((np.einsum("tij,kj->tki", quat_to_matrix(q[:, 3:7]), local) + q[:, None, :3]).reshape(-1, 3))
    out = np.concatenate(pts) if pts else np.zeros((1, 3))
    if replay.bounds is not None:
        b = np.asarray(replay.bounds, np.float64)
        out = np.clip(out, b[:3] - reach, b[3:] + reach)
    return out


def xyzw_to_wxyz(q) -> np.ndarray:
    q = np.asarray(q, np.float64)
    return np.concatenate([q[..., 3:4], q[..., :3]], -1)


def scene_boxes(model) -> tuple[list[str], list[Box]]:
    """Body labels and box shapes of a finalized Newton model (every shape the tasks build is a box)."""
    import newton

    labels = list(model.body_label)
    body = model.shape_body.numpy()
    xf = model.shape_transform.numpy()
    scale = model.shape_scale.numpy()
    kind = model.shape_type.numpy()
    color = model.shape_color.numpy() if getattr(model, "shape_color", None) is not None else np.full((len(body), 3), 0.7)
    names = list(getattr(model, "shape_label", [f"shape_{i}" for i in range(len(body))]))
    boxes = []
    for i in range(len(body)):
        if int(kind[i]) != int(newton.GeoType.BOX):
            raise ValueError(
                f"mg view: shape {names[i]!r} is of type {int(kind[i])}; only boxes are drawn (tasks build boxes only)"
            )
        boxes.append(
            Box(
                str(names[i]),
                int(body[i]),
                xf[i, :3].astype(np.float64),
                xf[i, 3:7].astype(np.float64),
                scale[i, :3].astype(np.float64),
                np.clip(np.asarray(color[i][:3], np.float64), 0, 1),
            )
        )
    return [str(x) for x in labels], boxes


_SCENE: dict = {}  # the latest episode's TaskEnv, whose model (never its stepped state) later calls reuse


def _reset_env(task: str, variation: int, seed: int, fresh: bool = True, bounds=None):
    """The episode's TaskEnv just after reset, planning within ``bounds`` (the run's data.bounds; None: the scene box).
    ``fresh=False`` may return the one built last for the same episode, for its model only (building a Newton model and
    MuJoCo solver takes seconds)."""
    from mgwarp.tasks import TaskEnv, get_task

    key = (task, int(variation), int(seed), None if bounds is None else tuple(bounds))
    if not fresh and key in _SCENE:
        return _SCENE[key]
    env = TaskEnv(get_task(task), record=True, **({"bounds": tuple(bounds)} if bounds is not None else {}))
    env.reset(variation, seed)
    _SCENE.clear()
    _SCENE[key] = env
    return env


def _rig_cameras(image_size: int, views: int) -> list[Camera]:
    from mgwarp.tasks.sim.cameras import rig

    (fv, fK), (sv, sK) = rig(image_size, views)
    cams = [Camera(FRONT, np.asarray(fv), np.asarray(fK), (image_size, image_size))]
    cams += [Camera(f"view_{v:02d}", np.asarray(sv[v]), np.asarray(sK[v]), (image_size, image_size)) for v in range(len(sv))]
    return cams


# ------------------------------------------------------------------------------------------------ a demo


def load_demo(path: str | Path) -> Replay:

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"mg view: episode file not found: {path}")
    ep = read_episode(path)
    env = _reset_env(ep.task, ep.variation, ep.seed, fresh=ep.body_q is None)  # a fresh one runs the expert
    names, boxes = scene_boxes(env.sim.model)
    if ep.body_q is not None:
        if ep.body_q.shape[1] != len(names):
            raise ValueError(
                f"{path}: /state/body_q has {ep.body_q.shape[1]} bodies, the scene of {ep.task} variation "
                f"{ep.variation} seed {ep.seed} has {len(names)}"
            )
        body_q, source = np.asarray(ep.body_q, np.float64), "recorded body poses (/state/body_q)"
    else:
        res = env.run_expert()
        got = np.stack([f.tip_pose for f in env.frames]) if env.frames else np.zeros((0, 7))
        err = float(np.abs(got[:, :3] - ep.gripper_pose[:, :3]).max()) if res.ok and len(got) == ep.num_frames else float("inf")
        if not err <= REPLAY_TOLERANCE_M:
            raise ValueError(
                f"{path}: has no /state/body_q, and running the expert again on CPU does not reproduce its gripper "
                f"trajectory ({len(got)} frames against {ep.num_frames}, max position error {err:.3g} m; a demo made "
                f"with --batch-worlds?); regenerate it with mg generate-demos"
            )
        body_q, source = (
            np.stack([f.body_q for f in env.frames]).astype(np.float64),
            "the expert re-run on CPU (matches the recorded gripper)",
        )
    size = int(ep.cameras[FRONT].rgb.shape[1]) if FRONT in ep.cameras else 128
    cams = []
    for name, c in ep.cameras.items():
        cams.append(
            Camera(
                name,
                np.asarray(c.viewmat, np.float64),
                np.asarray(c.K, np.float64),
                (c.rgb.shape[2], c.rgb.shape[1]),
                np.arange(ep.num_frames),
                c.rgb,
            )
        )
    if ep.view_rgb is not None:
        assert ep.view_viewmat is not None and ep.view_K is not None  # an episode's views come whole (episode.validate)
        for v in range(ep.view_rgb.shape[1]):
            cams.append(
                Camera(
                    f"view_{v:02d}",
                    np.asarray(ep.view_viewmat[v], np.float64),
                    np.asarray(ep.view_K[v], np.float64),
                    (ep.view_rgb.shape[3], ep.view_rgb.shape[2]),
                    np.asarray(ep.view_frames),
                    ep.view_rgb[:, v],
                )
            )
    return Replay(
        title=f"demo {path.name}",
        task=ep.task,
        variation=ep.variation,
        seed=ep.seed,
        instruction=ep.instruction,
        dt=ep.dt,
        body_names=names,
        boxes=boxes,
        body_q=body_q,
        keyframes=np.asarray(ep.keyframes),
        targets=np.asarray(ep.actions[:, :8], np.float64),
        cameras=cams,
        source=source,
        image_size=size,
        bounds=tuple(env.bounds),
    )


# ------------------------------------------------------------------------------------------------ an evaluation episode


def eval_records(eval_dir: str | Path) -> list[dict]:
    p = Path(eval_dir) / "episodes.jsonl"
    if not p.is_file():
        raise FileNotFoundError(f"mg view: no episodes.jsonl in {eval_dir} (expected RUN_DIR/eval/<ckpt>/ as written by mg eval)")
    out = []
    for i, line in enumerate(p.read_text().splitlines()):
        if line.strip():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError as e:
                raise ValueError(f"{p}:{i + 1}: invalid JSON ({e.msg})") from None
    if not out:
        raise ValueError(f"{p}: no episode records")
    return out


def load_eval_episode(eval_dir: str | Path, episode: int = 0) -> Replay:
    """Replay record ``episode`` (its line in episodes.jsonl, from 0) of an evaluation directory: its actions through
    evaluation's own :func:`~mgwarp.evaluation.rollout.execute_step`, in a scene planning within the run's data.bounds."""
    from mgwarp.tasks.sim.scene import FRAME_DT

    from mgwarp.evaluation.rollout import execute_step

    eval_dir = Path(eval_dir)
    records = eval_records(eval_dir)
    if not 0 <= episode < len(records):
        raise ValueError(
            f"--episode: expected 0..{len(records) - 1} ({len(records)} episodes in {eval_dir / 'episodes.jsonl'}), got {episode}"
        )
    rec = records[episode]
    for k in ("task", "variation", "seed", "actions", "success", "reason", "steps"):
        if k not in rec:
            raise ValueError(f"{eval_dir / 'episodes.jsonl'}:{episode + 1}: record has no {k!r}")
    size, views, bounds = 128, 0, None
    cfg = config_path(eval_dir.parent.parent)
    if cfg.is_file():
        exp = load_experiment(cfg)
        size, views, bounds = exp.data.image_size, exp.data.supervision_views, tuple(exp.data.bounds)
    env = _reset_env(rec["task"], int(rec["variation"]), int(rec["seed"]), bounds=bounds)
    names, boxes = scene_boxes(env.sim.model)
    steps, success, reason = [], False, "max steps reached"
    for a in rec["actions"]:  # run_episode's step, execute_step itself, with the frames recorded
        ended = execute_step(env, np.asarray(a, np.float64))
        steps.append(
            {
                "frame": len(env.frames) - 1,
                "predicted": list(a[:8]),
                "reached": env.tip_pose().tolist(),
                "ok": ended is None or not ended[1].startswith("planning failure"),
            }
        )
        if ended is not None:
            success, reason = ended
            break
    replayed = {"success": success, "reason": reason, "steps": len(steps)}
    recorded = {k: rec[k] for k in ("success", "reason", "steps")}
    outcome = {"recorded": recorded, "replayed": replayed, "matches": replayed == recorded}
    return Replay(
        title=f"eval {eval_dir.parent.parent.name}/{eval_dir.name} episode {episode} ({rec['task']} #{rec.get('index', '?')})",
        task=rec["task"],
        variation=int(rec["variation"]),
        seed=int(rec["seed"]),
        instruction=rec.get("instruction", env.instruction),
        dt=FRAME_DT,  # an evaluation record holds no dt: the recorded frame interval of the tasks
        body_names=names,
        boxes=boxes,
        body_q=np.stack([f.body_q for f in env.frames]).astype(np.float64),
        keyframes=np.asarray([s["frame"] for s in steps], np.int64),
        targets=np.asarray([s["predicted"] for s in steps], np.float64).reshape(-1, 8),
        cameras=_rig_cameras(size, views),
        source="the recorded actions executed again on CPU MuJoCo",
        steps=steps,
        outcome=outcome,
        image_size=size,
        bounds=bounds if bounds is not None else tuple(env.bounds),
    )


def render_frame(replay: Replay, camera: Camera, t: int, _cache: dict = {}) -> np.ndarray:  # noqa: B006 - one renderer per scene
    """RGB [H, W, 3] of ``camera`` at frame ``t``, rendered from the replayed body poses (Newton's SensorCamera, as demos are)."""
    from mgwarp.tasks.sim.cameras import Renderer

    key = (replay.task, replay.variation, replay.seed, camera.size[0])
    if key not in _cache:
        env = _reset_env(replay.task, replay.variation, replay.seed, fresh=False)
        _cache.clear()
        _cache[key] = (env, Renderer(env.sim.model, camera.size[0]), env.sim.model.state())
    env, renderer, state = _cache[key]
    state.body_q.assign(replay.body_q[t].astype(np.float32))
    rgb, _ = renderer.render(state, camera.viewmat_at(t), camera.K)
    return rgb[0]


# ------------------------------------------------------------------------------------------------ Gaussians of a keyframe


@dataclass
class GaussianSet:
    """Gaussians as the viewer draws them: centres [N,3], covariances [N,3,3], RGB [N,3] in 0..1 (SH degree 0 only: the colour
    seen from every direction), semantic false colour [N,3] (None without features), opacities [N]."""

    centers: np.ndarray
    covariances: np.ndarray
    rgb: np.ndarray
    opacity: np.ndarray
    semantic: np.ndarray | None = None


@dataclass
class GaussianScene:
    title: str
    instruction: str
    transitions: list[dict]  # keyframe_transitions of the demo
    keyframe: int  # index into transitions
    current: GaussianSet
    future: GaussianSet
    truth_points: np.ndarray  # [M, 3] the next observation frame's lifted depth (front + supervision views)
    truth_colors: np.ndarray  # [M, 3] 0..1
    action: np.ndarray  # [8] the demo's keyframe action the future is deformed with
    predicted: np.ndarray  # [9] the policy's own action at the observation frame
    cameras: list[Camera]
    bounds: tuple


def gaussian_set(g, semantic: bool) -> GaussianSet:
    """Scene 0 of a :class:`~mgwarp.models.gaussians.Gaussians` batch, with only valid (finite, positive opacity) Gaussians."""
    import torch

    from mgwarp.kernels._raster_constants import SH_C0, SH_COLOUR_OFFSET

    means = g.means[0].detach().float().cpu().numpy().astype(np.float64)
    q = torch.nn.functional.normalize(g.quats[0].detach().float(), dim=-1).cpu().numpy().astype(np.float64)  # w, x, y, z
    s = g.scales[0].detach().float().cpu().numpy().astype(np.float64)
    op = g.opacities[0].detach().float().cpu().numpy().astype(np.float64)
    rgb = np.clip(SH_C0 * g.sh[0, :, 0].detach().float().cpu().numpy() + SH_COLOUR_OFFSET, 0.0, 1.0)
    keep = np.isfinite(means).all(1) & np.isfinite(s).all(1) & (op > 1e-3) & (np.linalg.norm(q, axis=1) > 0.5)  # a rotation
    R = np.tile(np.eye(3), (len(q), 1, 1))
    R[keep] = quat_to_matrix(q[keep][:, [1, 2, 3, 0]])  # w, x, y, z -> x, y, z, w
    M = R * s[:, None, :]
    cov = M @ np.swapaxes(M, -1, -2)
    sem = None
    if semantic and g.semantic.shape[-1] > 0:
        from mgwarp.evaluation.episode_renders import false_colour

        f = torch.nn.functional.normalize(g.semantic[0].detach().float(), dim=-1, eps=1e-8).cpu().numpy()[keep]
        sem = false_colour(f[:, None, :], np.ones((len(f), 1))).reshape(-1, 3)
    return GaussianSet(means[keep], cov[keep], rgb[keep], op[keep], sem)


def load_gaussians(
    run_dir: str | Path, episode_path: str | Path, keyframe: int = 0, ckpt: str = "last", device: str | None = None, policy=None
) -> GaussianScene:
    """The Gaussians of transition ``keyframe`` (an index into :func:`~mgwarp.evaluation.episode_renders.keyframe_transitions`)."""
    import torch

    from mgwarp.kernels import invert_rigid, lift_points
    from mgwarp.models.actions import ActionSpace
    from mgwarp.models.agent import Branches
    from mgwarp.observation import episode_frames, episode_proprio

    from mgwarp.evaluation.policy import Policy
    from mgwarp.evaluation.episode_renders import keyframe_transitions

    run_dir, episode_path = Path(run_dir), Path(episode_path)
    if not episode_path.is_file():
        raise FileNotFoundError(f"--gaussians: episode file not found: {episode_path}")
    exp = load_experiment(config_path(run_dir))
    ep = read_episode(episode_path)
    size = exp.data.image_size
    if FRONT not in ep.cameras or tuple(ep.cameras[FRONT].rgb.shape[1:3]) != (size, size):
        raise ValueError(f"--gaussians: {episode_path} needs a front camera of {size}x{size} pixels (the run's data.image_size)")
    transitions = keyframe_transitions(ep)
    if not transitions:
        raise ValueError(f"--gaussians: no keyframe transition of {episode_path} has supervision views at both of its frames")
    if not 0 <= keyframe < len(transitions):
        raise ValueError(f"--keyframe: expected 0..{len(transitions) - 1} (transitions of {episode_path.name}), got {keyframe}")
    policy = policy or Policy(run_dir, ckpt, device or exp.device, exp)
    model, dev, exp = policy.model, policy.device, policy.exp
    f32 = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32, device=dev)  # noqa: E731
    front = ep.cameras[FRONT]
    t = transitions[keyframe]
    obs = t["obs_frame"]
    viewmat = front.viewmat[obs] if front.viewmat.ndim == 3 else front.viewmat
    action = np.asarray(ep.actions[t["keyframe"]], np.float64)
    with torch.no_grad():
        inputs = policy.inputs(
            episode_frames(ep, obs, policy.cameras), episode_proprio(ep, obs, t["step"], exp.eval.max_steps), ep.instruction
        )
        out = model(inputs | {"action": f32(action[:8])[None]}, Branches(future=True))  # Gaussians, deformed; no render
        predicted = ActionSpace.of(exp).predicted(out)
        g, fut = out["gaussians"], out["future_gaussians"]
    # ground truth of the next observation frame: its front and supervision depth as coloured world points
    assert (
        ep.view_rgb is not None and ep.view_depth is not None and ep.view_K is not None and ep.view_viewmat is not None
    )  # transitions need views
    nxt = t["next_frame"]
    vm_next = front.viewmat[nxt] if front.viewmat.ndim == 3 else front.viewmat
    depths = [front.depth[nxt]] + [ep.view_depth[t["next_view_row"], v] for v in range(ep.view_depth.shape[1])]
    rgbs = [front.rgb[nxt]] + [ep.view_rgb[t["next_view_row"], v] for v in range(ep.view_rgb.shape[1])]
    Ks = [front.K] + list(ep.view_K)
    vms = [vm_next] + list(ep.view_viewmat)
    lt = lift_points(
        torch.as_tensor(np.stack(depths), dtype=torch.float32),
        torch.as_tensor(np.stack(Ks), dtype=torch.float32),
        torch.as_tensor(np.stack([invert_rigid(np.asarray(v, np.float64)) for v in vms]), dtype=torch.float32),
        rgb=torch.as_tensor(np.stack(rgbs), dtype=torch.float32) / 255.0,
    )
    pts = lt.points.reshape(-1, 3).numpy()
    cols = lt.colors.reshape(-1, 3).numpy()
    b = np.asarray(exp.data.bounds)
    ok = lt.valid.reshape(-1).numpy().astype(bool) & np.all((pts >= b[:3]) & (pts <= b[3:]), 1)
    cams = [
        Camera(
            FRONT,
            np.asarray(viewmat, np.float64),
            np.asarray(front.K, np.float64),
            (size, size),
            np.asarray([obs]),
            front.rgb[obs][None],
        )
    ]
    for v in range(ep.view_rgb.shape[1]):
        cams.append(
            Camera(
                f"view_{v:02d}",
                np.asarray(ep.view_viewmat[v], np.float64),
                np.asarray(ep.view_K[v], np.float64),
                (size, size),
                np.asarray([obs]),
                ep.view_rgb[t["obs_view_row"], v][None],
            )
        )
    return GaussianScene(
        title=f"Gaussians {run_dir.name} @ step {policy.step} — {episode_path.name}",
        instruction=ep.instruction,
        transitions=transitions,
        keyframe=keyframe,
        current=gaussian_set(g, True),
        future=gaussian_set(fut, False),
        truth_points=pts[ok].astype(np.float64),
        truth_colors=np.clip(cols[ok], 0, 1).astype(np.float64),
        action=action[:8],
        predicted=np.asarray(predicted, np.float64),
        cameras=cams,
        bounds=tuple(exp.data.bounds),
    )


# ------------------------------------------------------------------------------------------------ USD


def export_usd(replay: Replay, path: str | Path, fps: float | None = None) -> Path:
    """The replay as a time-sampled USD stage through Newton's ``ViewerUSD`` (one sample per recorded frame), written
    atomically. Needs usd-core (``pip install usd-core``); ``.usdz`` is the same stage packaged."""
    try:
        from pxr import Usd  # noqa: F401
    except ImportError:
        raise ValueError("--export: USD export needs usd-core (pip install usd-core)") from None
    from newton.viewer import ViewerUSD

    path = Path(path)
    if path.suffix not in (".usd", ".usda", ".usdc", ".usdz"):
        raise ValueError(f"--export: expected a .usd, .usda, .usdc or .usdz path, got {path}")
    env = _reset_env(replay.task, replay.variation, replay.seed, fresh=False)
    model, state = env.sim.model, env.sim.model.state()
    fps = fps or 1.0 / replay.dt
    with atomic_path(path) as tmp:
        stage_path = Path(str(tmp) + ".usdc") if path.suffix == ".usdz" else Path(str(tmp) + path.suffix)
        viewer = ViewerUSD(str(stage_path), fps=int(round(fps)), up_axis="Z", num_frames=replay.num_frames)
        viewer.set_model(model)
        for t in range(replay.num_frames):
            state.body_q.assign(replay.body_q[t].astype(np.float32))
            viewer.begin_frame(t / fps)
            viewer.log_state(state)
            viewer.end_frame()
        viewer.close()
        if path.suffix == ".usdz":
            from pxr import UsdUtils

            if not UsdUtils.CreateNewUsdzPackage(str(stage_path), str(tmp)):
                raise ValueError(f"--export: packaging {path} failed")
            stage_path.unlink()
        else:
            stage_path.replace(tmp)
    return path


__all__ = [
    "Box",
    "Camera",
    "eval_records",
    "export_usd",
    "gaussian_set",
    "GaussianScene",
    "GaussianSet",
    "load_demo",
    "load_eval_episode",
    "load_gaussians",
    "occupied_points",
    "render_frame",
    "Replay",
    "REPLAY_TOLERANCE_M",
    "scene_boxes",
    "xyzw_to_wxyz",
]
