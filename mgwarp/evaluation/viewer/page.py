"""The ``mg view`` page: a viser server on 127.0.0.1 showing a :class:`~mgwarp.evaluation.viewer.scene.Replay` (a demo or an
evaluation episode) or a :class:`~mgwarp.evaluation.viewer.scene.GaussianScene`.

Built on viser directly rather than Newton's ``ViewerViser`` (itself a viser client): ``ViewerViser`` drives a live simulation
(``begin_frame``/``log_state``/``end_frame`` each step, with pause/step, picking forces and a reset for the running solver), while
a replay scrubs back and forth through recorded poses, marks keyframes, and draws things no Newton model holds (camera frusta
with their recorded images, keyframe targets, predicted-vs-reached poses, Gaussians of a network). Here every body is one scene
node whose pose the time slider sets, so the page's state is exactly "frame t of the recording". Newton's own USD viewer
(``ViewerUSD``) is what ``--export`` uses (:func:`~mgwarp.evaluation.viewer.scene.export_usd`).

Conventions: world z up (RLBench's); viser frusta use the OpenCV camera frame, as ``viewmat`` does (kernels/camera.py).
"""

from __future__ import annotations

import re
import threading
import time
from typing import Any

import numpy as np

from mgwarp.rig import FRONT, INPUT_CAMERAS

from .scene import GaussianScene, GaussianSet, Replay, occupied_points, render_frame, xyzw_to_wxyz

HOST = "127.0.0.1"  # local only: reach it from elsewhere through an SSH tunnel (ssh -L PORT:127.0.0.1:PORT host)
SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")

# The opening camera (frame_points). Vertical field of view: viser's default, 75 degrees, stretches the table's near edge.
FOV_DEG = 50.0
# The page it is framed for: 1280 x 800 (what --screenshot takes), the GUI panel over its right quarter.
PAGE_ASPECT = 1280 / 800
FREE_WIDTH = 0.75
# From the front (+x, where the front camera is), a little to the right and about 34 degrees up: the table's width across
# the page, its depth foreshortened into the height.
REPLAY_DIRECTION = (1.0, -0.5, 0.75)
GAUSSIANS_DIRECTION = (1.0, -0.3, 0.6)  # the three groups in a row along y: more from the front, lower


def frame_points(
    points, direction, fov_deg: float = FOV_DEG, aspect: float = PAGE_ASPECT, free: float = FREE_WIDTH, margin: float = 0.92
) -> tuple[np.ndarray, np.ndarray]:
    """(camera position, look-at target) seeing ``points`` [N, 3] from ``direction`` (target -> camera, any length), z up, as
    near as it can with every point inside ``margin`` of the page's height and of the width left of the panel (``free`` of
    the page, from its left edge).

    The camera orbits its target, which the page shows in its middle: the target is moved across the view (along the
    screen's right and up, at the points' middle depth) so that the points sit in the middle of the free part, left of the
    panel, instead of the middle of the page, where the panel would cover their right side or leave the left unused."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    centre = (pts.min(0) + pts.max(0)) / 2
    back = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    right = np.cross(-back, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, -back)
    rel = pts - centre
    toward = rel @ back  # how much nearer the camera than the centre each point is
    t = np.tan(np.radians(fov_deg) / 2)
    # per screen axis: the points' offsets, the view's half-extent at depth 1, the allowed range in normalised coordinates
    axes = [(rel @ right, t * aspect, (free - 1) - free * margin, (free - 1) + free * margin), (rel @ up, t, -margin, margin)]

    def shifts(d: float):
        """The range of target shifts along each axis that keeps every point in its allowed range at distance d (None: none)."""
        depth = d - toward
        out = []
        for u, k, lo, hi in axes:
            a, b = float(np.max(u - k * depth * hi)), float(np.min(u - k * depth * lo))  # the shift s must satisfy a <= s <= b
            if a > b:
                return None
            out.append((a + b) / 2)
        return out

    near = float(np.max(toward)) + 1e-3
    lo, hi = near, near + 1.0
    while shifts(hi) is None:
        lo, hi = hi, 2 * hi
    for _ in range(50):  # the least distance that fits: feasibility only grows with distance
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if shifts(mid) is not None else (mid, hi)
    sx, sy = shifts(hi)
    target = centre + right * sx + up * sy
    return target + back * hi, target


def frame_box(lo, hi, direction, **kw) -> tuple[np.ndarray, np.ndarray]:
    """:func:`frame_points` of the box ``[lo, hi]``'s eight corners."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return frame_points([[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)], direction, **kw)


def _node(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", name)


def _u8(rgb) -> tuple[int, int, int]:
    c = np.clip(np.asarray(rgb, np.float64), 0, 1) * 255
    return int(c[0]), int(c[1]), int(c[2])


def _c2w(viewmat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position, wxyz) of a camera from its world-to-camera OpenCV viewmat."""
    import viser.transforms as vtf

    V = np.asarray(viewmat, np.float64)
    R, t = V[:3, :3].T, -V[:3, :3].T @ V[:3, 3]
    return t, vtf.SO3.from_matrix(R).wxyz


def _start(port: int):
    try:
        import viser
    except ImportError:
        raise ValueError("mg view: needs viser (pip install -e '.[view]', or pip install viser)") from None

    server = viser.ViserServer(host=HOST, port=port, verbose=False)
    server.scene.set_up_direction("+z")
    server.scene.world_axes.visible = False
    return server


class _Page:
    """Shared server plumbing: the URL, the camera-image panel, stopping."""

    def __init__(self, port: int):
        self.server = _start(port)
        self._closed = threading.Event()

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.server.get_port()}"

    def look_at(self, position, target, fov_deg: float = FOV_DEG) -> None:
        """Initial camera of every (new) browser tab."""
        self.server.initial_camera.fov = float(np.radians(fov_deg))
        self.server.initial_camera.position = tuple(float(x) for x in position)
        self.server.initial_camera.look_at = tuple(float(x) for x in target)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def close(self) -> None:
        self._closed.set()
        self.server.stop()


class ReplayPage(_Page):
    """A replayed episode: bodies, a frame slider with play/pause and keyframe marks, cameras as clickable frusta, keyframe
    targets (and, for an evaluation episode, predicted targets beside the reached poses, with the outcome)."""

    def __init__(self, replay: Replay, port: int = 8080):
        super().__init__(port)
        self.replay = r = replay
        s, gui = self.server.scene, self.server.gui
        self.body_nodes: dict[str, Any] = {}  # viser frame handles
        with self.server.atomic():
            for b in r.boxes:
                if b.body < 0:
                    s.add_box(
                        f"/static/{_node(b.name)}",
                        color=_u8(b.color),
                        dimensions=tuple(2 * b.half),
                        position=tuple(b.pos),
                        wxyz=tuple(xyzw_to_wxyz(b.quat)),
                    )
            for name in r.body_names:
                self.body_nodes[name] = s.add_frame(f"/bodies/{_node(name)}", show_axes=False)
            for b in r.boxes:
                if b.body >= 0:
                    s.add_box(
                        f"/bodies/{_node(r.body_names[b.body])}/{_node(b.name)}",
                        color=_u8(b.color),
                        dimensions=tuple(2 * b.half),
                        position=tuple(b.pos),
                        wxyz=tuple(xyzw_to_wxyz(b.quat)),
                    )
            # parents whose visibility the checkboxes switch (a node's visibility hides its children)
            self.parents = {k: s.add_frame(k, show_axes=False) for k in ("/targets", "/reached", "/cameras")}
            self._targets()
            self._cameras()
        self._lock = threading.RLock()
        self.frame = -1
        self._gui(gui)
        self.look_at(*frame_points(occupied_points(r), REPLAY_DIRECTION))
        self.set_frame(0)
        self._player = threading.Thread(target=self._play_loop, daemon=True)
        self._player.start()

    # ------------------------------------------------------------------------------------------ scene
    def _targets(self) -> None:
        r, s = self.replay, self.server.scene
        evaluating = r.outcome is not None
        for k, tgt in enumerate(r.targets):
            name = f"/targets/{'step' if evaluating else 'kf'}_{k:02d}"
            s.add_frame(
                name,
                axes_length=0.05,
                axes_radius=0.003,
                origin_radius=0.008,
                origin_color=(230, 60, 60) if evaluating else (240, 200, 40),
                position=tuple(tgt[:3]),
                wxyz=tuple(xyzw_to_wxyz(tgt[3:7])),
            )
            grip = "open" if tgt[7] > 0.5 else "closed"
            s.add_label(
                f"{name}/label",
                f"{'predicted ' if evaluating else 'kf '}{k} ({grip})",
                position=(0.0, 0.0, 0.02),
                font_screen_scale=0.7,
            )
        if evaluating:
            seg = []
            for k, st in enumerate(r.steps):
                p = np.asarray(st["reached"], np.float64)
                s.add_frame(
                    f"/reached/step_{k:02d}",
                    axes_length=0.035,
                    axes_radius=0.002,
                    origin_radius=0.006,
                    origin_color=(60, 200, 90),
                    position=tuple(p[:3]),
                    wxyz=tuple(xyzw_to_wxyz(p[3:7])),
                )
                seg.append([st["predicted"][:3], p[:3]])
            if seg:
                s.add_line_segments("/reached/error", np.asarray(seg, np.float32), colors=(230, 60, 60), thickness=0.003)

    def _cameras(self) -> None:
        s = self.server.scene
        self.frusta = {}
        for cam in self.replay.cameras:
            W, H = cam.size
            fov = 2 * np.arctan2(H / 2, cam.K[1, 1])
            pos, wxyz = _c2w(cam.viewmat_at(0))
            main = cam.name in INPUT_CAMERAS
            h = s.add_camera_frustum(
                f"/cameras/{_node(cam.name)}",
                fov=float(fov),
                aspect=W / H,
                scale=0.09 if main else 0.05,
                thickness=1.5,
                thickness_units="screen",
                color=(30, 120, 230) if main else (120, 120, 120),
                position=tuple(pos),
                wxyz=tuple(wxyz),
            )
            h.on_click(lambda event, c=cam: self.show_camera(c.name))
            self.frusta[cam.name] = h

    # ------------------------------------------------------------------------------------------ GUI
    def _gui(self, gui) -> None:
        r = self.replay
        gui.add_markdown(
            f'**{r.title}**\n\n*"{r.instruction}"*\n\n{r.task}, variation {r.variation}, seed {r.seed}; '
            f"{r.num_frames} frames, {len(r.keyframes)} {'steps' if r.outcome else 'keyframes'}\n\nposes: {r.source}"
        )
        if r.outcome is not None:
            rec, rep = r.outcome["recorded"], r.outcome["replayed"]
            verdict = "SUCCESS" if rec["success"] else "FAILURE"
            text = f"**{verdict}** — {rec['reason']} ({rec['steps']} steps)"
            if not r.outcome["matches"]:
                text += (
                    f"\n\n⚠ the CPU replay ends differently: {rep['reason']} after {rep['steps']} steps (an evaluation with "
                    "--batch-worlds runs mujoco_warp physics)"
                )
            self.outcome = gui.add_markdown(text)
        marks = tuple((int(f), f"{'s' if r.outcome else 'kf'}{k}") for k, f in enumerate(r.keyframes))
        self.slider = gui.add_slider(
            "frame", min=0, max=max(1, r.num_frames - 1), step=1, initial_value=0, marks=marks or None, disabled=r.num_frames < 2
        )
        self.slider.on_update(lambda _: self.set_frame(int(self.slider.value), from_slider=True))
        self.play = gui.add_button("Play", icon=None)
        self.play.on_click(lambda _: self.toggle())
        self.speed = gui.add_dropdown("speed", SPEEDS, initial_value="1x")
        self.prev_kf = gui.add_button("previous keyframe")
        self.next_kf = gui.add_button("next keyframe")
        self.prev_kf.on_click(lambda _: self.jump(-1))
        self.next_kf.on_click(lambda _: self.jump(+1))
        self.status = gui.add_markdown("")
        show_t = gui.add_checkbox("targets", True)
        show_c = gui.add_checkbox("cameras", True)
        show_t.on_update(lambda _: self._visible(("/targets", "/reached"), show_t.value))
        show_c.on_update(lambda _: self._visible(("/cameras",), show_c.value))
        with gui.add_folder("camera image (click a frustum)"):
            self.camera_caption = gui.add_markdown("no camera selected")
            self.camera_image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label=None, visible=False)
        with gui.add_folder("bodies"):
            self.body_table = gui.add_markdown("")
        self.playing = False
        self.selected: str | None = None

    def _visible(self, names, on: bool) -> None:
        for n in names:
            self.parents[n].visible = on

    # ------------------------------------------------------------------------------------------ state
    def set_frame(self, t: int, from_slider: bool = False) -> None:
        """Show frame ``t``. Callbacks run on viser's threads: one frame change at a time, and the slider's own updates are
        never written back to it (a late callback must not drag the browser's slider to an older value)."""
        with self._lock:
            self._set_frame(t, from_slider)

    def _set_frame(self, t: int, from_slider: bool) -> None:
        r = self.replay
        t = int(np.clip(t, 0, r.num_frames - 1))
        if from_slider and t == self.frame:
            return
        self.frame = t
        q = r.body_q[t]
        with self.server.atomic():
            for i, name in enumerate(r.body_names):
                h = self.body_nodes[name]
                h.position = tuple(float(x) for x in q[i, :3])
                h.wxyz = tuple(float(x) for x in xyzw_to_wxyz(q[i, 3:7]))
            for cam in r.cameras:  # a camera that moves (the wrist) follows its recorded pose
                if cam.viewmat.ndim == 3:
                    pos, wxyz = _c2w(cam.viewmat_at(t))
                    self.frusta[cam.name].position, self.frusta[cam.name].wxyz = tuple(pos), tuple(wxyz)
        past = int(np.searchsorted(r.keyframes, t, side="right"))
        label = "step" if r.outcome else "keyframe"
        self.status.content = (
            f"frame **{t}** / {r.num_frames - 1} — t = {t * r.dt:.2f} s — {past} of {len(r.keyframes)} {label}s reached"
        )
        self.body_table.content = "| body | x | y | z |\n| --- | --- | --- | --- |\n" + "".join(
            f"| {name} | {q[i, 0]:.3f} | {q[i, 1]:.3f} | {q[i, 2]:.3f} |\n" for i, name in enumerate(r.body_names)
        )
        if not from_slider and int(self.slider.value) != t:
            self.slider.value = t
        if self.selected is not None:
            self.show_camera(self.selected)

    def show_camera(self, name: str) -> None:
        cam = next(c for c in self.replay.cameras if c.name == name)
        self.selected = name
        got = cam.image_at(self.frame)
        if got is not None:
            f, img = got
            note = f"recorded at frame {f}"
        else:
            img, note = render_frame(self.replay, cam, self.frame), f"rendered at frame {self.frame}"
        self.camera_caption.content = f"**{name}** — {note}"
        self.camera_image.image = np.asarray(img)
        self.camera_image.visible = True

    def jump(self, direction: int) -> None:
        kf = self.replay.keyframes
        if not len(kf):
            return
        later, earlier = kf[kf > self.frame], kf[kf < self.frame]
        target = (later[0] if len(later) else kf[-1]) if direction > 0 else (earlier[-1] if len(earlier) else 0)
        self.set_frame(int(target))

    def toggle(self) -> None:
        self.playing = not self.playing
        if self.playing and self.frame >= self.replay.num_frames - 1:
            self.set_frame(0)
        self.play.label = "Pause" if self.playing else "Play"

    def _play_loop(self) -> None:
        while not self._closed.is_set():
            speed = float(self.speed.value.rstrip("x"))
            time.sleep(self.replay.dt / speed)
            if self.playing:
                if self.frame >= self.replay.num_frames - 1:
                    self.toggle()
                else:
                    self.set_frame(self.frame + 1)


class GaussiansPage(_Page):
    """One keyframe's Gaussians: current (regressed), future (deformed with the demo's action) beside the next keyframe's
    ground truth; points or splats, RGB or semantic colours; a keyframe slider recomputes through ``load``."""

    def __init__(self, scene: GaussianScene, load=None, port: int = 8080):
        super().__init__(port)
        self.load = load
        self.scene = scene
        gui = self.server.gui
        b = np.asarray(scene.bounds, np.float64)
        self.gap = float(b[4] - b[1]) + 0.25  # the groups side by side along y
        self.title = gui.add_markdown("")
        self.draw = gui.add_dropdown("draw as", ("points", "splats"), initial_value="points")
        self.colour = gui.add_dropdown("colour", ("RGB", "semantic"), initial_value="RGB")
        self.layout = gui.add_dropdown("layout", ("side by side", "overlaid"), initial_value="side by side")
        self.size = gui.add_slider("point size (mm)", min=1, max=20, step=1, initial_value=6)
        n = len(scene.transitions)
        self.keyframe = gui.add_slider(
            "keyframe",
            min=0,
            max=max(1, n - 1),
            step=1,
            initial_value=scene.keyframe,
            disabled=n < 2 or load is None,
            marks=tuple((i, f"kf{t['keyframe']}") for i, t in enumerate(scene.transitions)),
        )
        self.groups = {
            k: gui.add_checkbox(label, True)
            for k, label in (
                ("current", "current Gaussians"),
                ("future", "future Gaussians (predicted)"),
                ("truth", "next keyframe (ground truth)"),
            )
        }
        self.info = gui.add_markdown("")
        for h in (self.draw, self.colour, self.layout, self.size, *self.groups.values()):
            h.on_update(lambda _: self.redraw())
        self.keyframe.on_update(lambda _: self.select(int(self.keyframe.value)))
        with gui.add_folder("camera image (click a frustum)"):
            self.camera_caption = gui.add_markdown("no camera selected")
            self.camera_image = gui.add_image(np.zeros((8, 8, 3), np.uint8), label=None, visible=False)
        # the three groups' boxes, side by side along y (their layout's default), seen from the front
        self.look_at(*frame_box(b[:3], b[3:] + (0.0, 2 * self.gap, 0.0), GAUSSIANS_DIRECTION))
        self.redraw()

    def select(self, k: int) -> None:
        if self.load is None or k == self.scene.keyframe:
            return
        self.info.content = f"computing keyframe {k} …"
        self.scene = self.load(k)
        self.redraw()

    def _offsets(self) -> dict[str, np.ndarray]:
        side = self.layout.value == "side by side"
        return {k: np.array([0.0, i * self.gap if side else 0.0, 0.0]) for i, k in enumerate(("current", "future", "truth"))}

    def _set(self, name: str, g: GaussianSet, offset: np.ndarray, visible: bool) -> None:
        s = self.server.scene
        cols = g.semantic if self.colour.value == "semantic" and g.semantic is not None else g.rgb
        if self.draw.value == "splats":
            s.add_gaussian_splats(
                f"/{name}",
                g.centers.astype(np.float32),
                g.covariances.astype(np.float32),
                cols.astype(np.float32),
                g.opacity[:, None].astype(np.float32),
                position=tuple(offset),
                visible=visible,
            )
        else:
            s.add_point_cloud(
                f"/{name}",
                g.centers.astype(np.float32),
                (cols * 255).astype(np.uint8),
                point_size=self.size.value / 1000,
                point_shape="circle",
                position=tuple(offset),
                visible=visible,
            )

    def redraw(self) -> None:
        sc, s = self.scene, self.server.scene
        off = self._offsets()
        b = np.asarray(sc.bounds, np.float64)
        with self.server.atomic():
            self._set("current", sc.current, off["current"], self.groups["current"].value)
            self._set("future", sc.future, off["future"], self.groups["future"].value)
            s.add_point_cloud(
                "/truth",
                sc.truth_points.astype(np.float32),
                (sc.truth_colors * 255).astype(np.uint8),
                point_size=self.size.value / 1000,
                point_shape="circle",
                position=tuple(off["truth"]),
                visible=self.groups["truth"].value,
            )
            for k, text in (("current", "current"), ("future", "future (predicted)"), ("truth", "next keyframe (ground truth)")):
                s.add_box(
                    f"/bounds_{k}",
                    color=(90, 90, 90),
                    dimensions=tuple(b[3:] - b[:3]),
                    wireframe=True,
                    position=tuple((b[:3] + b[3:]) / 2 + off[k]),
                    visible=self.groups[k].value,
                )
                s.add_label(
                    f"/bounds_{k}/label", text, position=(0.0, 0.0, float(b[5] - b[2]) / 2 + 0.05), visible=self.groups[k].value
                )
            a = sc.action
            s.add_frame(
                "/action",
                axes_length=0.06,
                axes_radius=0.004,
                position=tuple(a[:3] + off["future"]),
                wxyz=tuple(xyzw_to_wxyz(a[3:7])),
            )
            self.frusta = {}
            for cam in sc.cameras:
                W, H = cam.size
                pos, wxyz = _c2w(cam.viewmat)
                h = s.add_camera_frustum(
                    f"/cameras/{_node(cam.name)}",
                    fov=float(2 * np.arctan2(H / 2, cam.K[1, 1])),
                    aspect=W / H,
                    scale=0.09 if cam.name == FRONT else 0.05,
                    thickness=1.5,
                    thickness_units="screen",
                    color=(30, 120, 230) if cam.name == FRONT else (120, 120, 120),
                    position=tuple(pos + off["current"]),
                    wxyz=tuple(wxyz),
                )
                h.on_click(lambda event, c=cam: self.show_camera(c))
                self.frusta[cam.name] = h
        t = sc.transitions[sc.keyframe]
        p = sc.predicted
        self.title.content = (
            f'**{sc.title}**\n\n*"{sc.instruction}"*\n\nkeyframe {t["keyframe"]}: frame {t["obs_frame"]} → {t["next_frame"]}'
        )
        self.info.content = (
            f"{len(sc.current.centers)} current / {len(sc.future.centers)} future Gaussians, "
            f"{len(sc.truth_points)} ground-truth points\n\n"
            f"demo action (deforms the future): xyz {np.round(sc.action[:3], 3).tolist()}, open {int(sc.action[7] > 0.5)}\n\n"
            f"policy's prediction: xyz {np.round(p[:3], 3).tolist()}, open {int(p[7] > 0.5)}\n\n"
            f"colours: SH degree 0 (view-independent part); semantic: first 3 principal components of the features"
        )

    def show_camera(self, cam) -> None:
        f, img = cam.image_at(0)
        self.camera_caption.content = f"**{cam.name}** — recorded at frame {f}"
        self.camera_image.image = np.asarray(img)
        self.camera_image.visible = True


# ------------------------------------------------------------------------------------------------ headless screenshots


def screenshot(url: str, path, size: tuple[int, int] = (1280, 800), settle_s: float = 4.0, driver=None) -> None:
    """A PNG of the page in headless Chromium (selenium + Debian's chromium-driver), e.g. for docs/img."""
    own = driver is None
    driver = driver or chrome(size)
    try:
        driver.get(url)
        wait_for_canvas(driver)
        time.sleep(settle_s)
        from selenium.webdriver.common.by import By

        for b in driver.find_elements(By.CSS_SELECTOR, ".mantine-Notification-closeButton"):  # "software WebGL" toasts
            b.click()
        time.sleep(0.5)
        from pathlib import Path

        Path(path).write_bytes(png(driver))
    finally:
        if own:
            driver.quit()


def chrome(size: tuple[int, int] = (1280, 800)):
    """A headless Chromium driven through chromedriver, WebGL on SwiftShader (software: no GPU needed)."""
    import shutil

    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    binary = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    drv = shutil.which("chromedriver")
    if not binary or not drv:
        raise ValueError(
            "--screenshot: needs chromium and chromedriver on PATH (Debian: apt-get install chromium chromium-driver)"
        )
    opts = webdriver.ChromeOptions()
    opts.binary_location = binary
    for a in (
        "--headless=new",
        "--no-sandbox",
        "--disable-dev-shm-usage",
        "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader",
        "--ignore-gpu-blocklist",
        f"--window-size={size[0]},{size[1]}",
        "--disable-extensions",
    ):
        opts.add_argument(a)
    driver = webdriver.Chrome(service=Service(drv), options=opts)
    # software WebGL on a busy machine: a screenshot may wait long for the renderer (chromedriver's default gives up at 10 s)
    driver.set_page_load_timeout(300)
    driver.set_script_timeout(300)
    return driver


def png(driver, element=None, attempts: int = 6) -> bytes:
    """A PNG of the page (or of ``element``). chromedriver gives a busy renderer 10 s per screenshot, which software WebGL on a
    loaded machine can exceed: retried, then taken through the DevTools protocol directly."""
    import base64

    from selenium.common.exceptions import TimeoutException

    for _ in range(attempts):
        try:
            return element.screenshot_as_png if element is not None else driver.get_screenshot_as_png()
        except TimeoutException:
            time.sleep(2.0)
    args: dict[str, Any] = {"format": "png"}
    if element is not None:
        r = driver.execute_script(
            "const r = arguments[0].getBoundingClientRect(); return [r.x, r.y, r.width, r.height];", element
        )
        args["clip"] = {"x": r[0], "y": r[1], "width": r[2], "height": r[3], "scale": 1}
    return base64.b64decode(driver.execute_cdp_cmd("Page.captureScreenshot", args)["data"])


def wait_for_canvas(driver, timeout: float = 60.0) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as EC
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, timeout).until(EC.presence_of_element_located((By.TAG_NAME, "canvas")))


__all__ = [
    "chrome",
    "FOV_DEG",
    "frame_box",
    "frame_points",
    "FREE_WIDTH",
    "GAUSSIANS_DIRECTION",
    "GaussiansPage",
    "HOST",
    "PAGE_ASPECT",
    "png",
    "REPLAY_DIRECTION",
    "ReplayPage",
    "screenshot",
    "SPEEDS",
    "wait_for_canvas",
]
