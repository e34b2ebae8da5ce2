"""``mg view``: a real demo replayed from its recorded body poses (and, without them, from the expert re-run and checked), an
evaluation record replayed to its outcome, a trained run's keyframe Gaussians, USD export, and the page itself in headless
Chromium: it loads, lists every body, and moving the slider in the browser moves the bodies on screen."""

from __future__ import annotations

import json
import shutil
import socket
import time

import h5py
import numpy as np
import pytest

from mgwarp.evaluation.viewer import scene as v

SIZE, VIEWS = 16, 3


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """A real Newton demo (open_drawer), small images."""
    from mgwarp.data.episode import write_episode
    from mgwarp.tasks.demos.record import record_episode

    ep, why = record_episode("open_drawer", 0, 7, "train", image_size=SIZE, views=VIEWS)
    assert why is None, why
    return write_episode(tmp_path_factory.mktemp("view") / "demo.h5", ep), ep


def _strip_body_q(src, dst, shift: float = 0.0):
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        del f["state/body_q"]
        f["state/gripper_pose"][:, 0] += shift
    return dst


def test_demo_replay_from_recorded_poses_and_from_the_expert(demo, tmp_path):
    path, ep = demo
    r = v.load_demo(path)
    assert r.body_names[:3] == ["gripper_palm", "gripper_finger_left", "gripper_finger_right"] and "drawer_bottom" in r.body_names
    assert r.body_q.shape == (ep.num_frames, len(r.body_names), 7) and np.array_equal(r.body_q, ep.body_q.astype(np.float64))
    assert "recorded" in r.source and r.instruction == ep.instruction and list(r.keyframes) == list(ep.keyframes)
    assert {c.name for c in r.cameras} == {"front", *(f"view_{i:02d}" for i in range(VIEWS))}
    assert len([b for b in r.boxes if b.body >= 0]) > len(r.body_names) - 1 and all(np.all(b.half > 0) for b in r.boxes)
    # the drawer moves during the demo; the cabinet (a fixed link) does not
    drawer = r.body_names.index("drawer_bottom")
    assert np.abs(r.body_q[-1, drawer, :3] - r.body_q[0, drawer, :3]).max() > 0.05
    front = next(c for c in r.cameras if c.name == "front")
    assert np.array_equal(front.image_at(40)[1], ep.cameras["front"].rgb[40])
    view = next(c for c in r.cameras if c.name == "view_01")
    t = next(t for t in range(ep.num_frames) if t not in set(ep.view_frames.tolist()))  # views are recorded at some frames only
    f, img = view.image_at(t)
    assert f == max(x for x in ep.view_frames if x <= t) and np.array_equal(img, ep.view_rgb[list(ep.view_frames).index(f), 1])

    # a demo written before /state/body_q existed: the expert is run again and must reproduce the recorded gripper
    old = v.load_demo(_strip_body_q(path, tmp_path / "old.h5"))
    assert "expert" in old.source and np.allclose(old.body_q, r.body_q, atol=1e-5)
    with pytest.raises(ValueError, match="does not reproduce"):
        v.load_demo(_strip_body_q(path, tmp_path / "moved.h5", shift=0.01))


def test_eval_record_replayed_to_its_outcome(demo, tmp_path):
    """An evaluation record (the keys mg eval writes) executes again from its reset; the page compares the outcomes."""
    path, ep = demo
    actions = [[round(float(x), 6) for x in a] for a in ep.actions[:2]]
    rec = {
        "task": "open_drawer",
        "index": 0,
        "variation": 0,
        "seed": 7,
        "category": "",
        "instruction": ep.instruction,
        "success": False,
        "reason": "max steps reached",
        "steps": 2,
        "actions": actions,
        "seconds": 1.0,
    }
    d = tmp_path / "run" / "eval" / "last"
    d.mkdir(parents=True)
    (d / "episodes.jsonl").write_text(json.dumps(rec) + "\n" + json.dumps({**rec, "success": True, "reason": "success"}) + "\n")
    r = v.load_eval_episode(d, 0)
    assert r.outcome["matches"] and r.outcome["replayed"] == {"success": False, "reason": "max steps reached", "steps": 2}
    assert len(r.steps) == 2 and r.keyframes[-1] == r.num_frames - 1
    # the expert's first two keyframes, executed again, reach the demo's poses at those keyframes
    reached = np.asarray([s["reached"] for s in r.steps])
    assert np.abs(reached[:, :3] - ep.gripper_pose[ep.keyframes[:2], :3]).max() < 0.01
    assert not v.load_eval_episode(d, 1).outcome["matches"]
    with pytest.raises(ValueError, match="--episode"):
        v.load_eval_episode(d, 2)
    img = v.render_frame(r, r.cameras[0], r.num_frames - 1)  # eval episodes record no images: frusta render on click
    assert img.shape == (128, 128, 3) and img.std() > 5


def test_usd_export(demo, tmp_path):
    pytest.importorskip("pxr", reason="usd-core not installed")
    from pxr import Usd, UsdGeom

    from mgwarp.cli.app import app
    from typer.testing import CliRunner

    path, ep = demo
    out = tmp_path / "scene.usda"
    res = CliRunner().invoke(app, ["view", str(path), "--export", str(out)])
    assert res.exit_code == 0, res.output
    stage = Usd.Stage.Open(str(out))
    assert stage.GetEndTimeCode() - stage.GetStartTimeCode() >= ep.num_frames - 2
    xforms = [p for p in stage.Traverse() if p.IsA(UsdGeom.Xformable)]
    moving = [p for p in xforms if any(op.GetNumTimeSamples() > 1 for op in UsdGeom.Xformable(p).GetOrderedXformOps())]
    assert moving, "no time-sampled transforms in the exported stage"
    res = CliRunner().invoke(app, ["view", str(path), "--export", str(tmp_path / "scene.obj")])
    assert res.exit_code == 2 and "--export" in res.output


def test_gaussians_of_a_keyframe(demo, tmp_path):
    from mgwarp.config import load_experiment
    from mgwarp.data.fixture import write_fixture_demos
    from mgwarp.runs import create_run_dir
    from mgwarp.training.trainer import Trainer
    from tiny import TINY_MODEL

    path, ep = demo
    write_fixture_demos(tmp_path / "data", ["open_drawer"], episodes=1, image_size=SIZE, views=VIEWS)
    exp = load_experiment(
        "quick",
        TINY_MODEL
        + [
            f"data.image_size={SIZE}",
            f"data.supervision_views={VIEWS}",
            "data.train_episodes=1",
            "train.workers=0",
            "train.batch_size=2",
            "train.steps=1",
            "tasks=[open_drawer]",
            f"data.root={tmp_path / 'data'}",
            f"run_root={tmp_path / 'runs'}",
        ],
    )
    run = create_run_dir(exp, ["test"])
    assert Trainer(exp, run).run()["status"] == "finished"
    g = v.load_gaussians(run, path, keyframe=1)
    n = int((ep.cameras["front"].depth[g.transitions[1]["obs_frame"]] > 0).sum())
    assert 0 < len(g.current.centers) <= n and g.current.covariances.shape == (len(g.current.centers), 3, 3)
    assert np.all(np.linalg.eigvalsh(g.current.covariances) > 0) and g.current.semantic.shape == g.current.rgb.shape
    assert g.current.rgb.min() >= 0 and g.current.rgb.max() <= 1 and len(g.future.centers) > 0 and len(g.truth_points) > n
    assert np.allclose(g.action, ep.actions[g.transitions[1]["keyframe"], :8], atol=1e-6)
    b = np.asarray(exp.data.bounds)
    assert np.all((g.truth_points >= b[:3] - 1e-6) & (g.truth_points <= b[3:] + 1e-6))
    with pytest.raises(ValueError, match="--keyframe"):
        v.load_gaussians(run, path, keyframe=len(g.transitions))
    pytest.importorskip("viser", reason="viser not installed (pip install -e '.[view]')")
    from mgwarp.evaluation.viewer.page import GaussiansPage

    page = GaussiansPage(g, load=lambda k: v.load_gaussians(run, path, k), port=_free_port())
    try:
        page.draw.value, page.colour.value = "splats", "semantic"
        page.select(0)
        assert page.scene.keyframe == 0
    finally:
        page.close()


# ------------------------------------------------------------------------------------------------ the opening camera


def _page_xy(position, target, points, fov_deg: float, aspect: float):
    """Where ``points`` land on the page (x: 0..1 from the left, y: 0..1 from the top) for three.js's perspective camera at
    ``position`` looking at ``target``, z up, vertical field of view ``fov_deg``."""
    position, target = np.asarray(position, np.float64), np.asarray(target, np.float64)
    forward = (target - position) / np.linalg.norm(target - position)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rel = np.asarray(points, np.float64) - position
    depth = rel @ forward
    assert np.all(depth > 0), "a point behind the camera"
    t = np.tan(np.radians(fov_deg) / 2)
    return ((rel @ right) / (depth * t * aspect) + 1) / 2, (1 - (rel @ up) / (depth * t)) / 2


def test_opening_camera_frames_its_points_left_of_the_panel():
    from mgwarp.evaluation.viewer.page import FOV_DEG, FREE_WIDTH, PAGE_ASPECT, frame_points

    rng = np.random.default_rng(0)
    for direction in [(1.0, -0.5, 0.75), (1.0, -0.3, 0.6), (-0.2, 1.0, 0.4), (0.3, 0.1, 2.0)]:
        pts = rng.uniform((-0.3, -0.5, 0.7), (0.7, 0.5, 1.4), (300, 3)) * rng.uniform(0.5, 3.0)
        pos, target = frame_points(pts, direction)
        back = (pos - target) / np.linalg.norm(pos - target)
        assert np.allclose(back, np.asarray(direction) / np.linalg.norm(direction))
        x, y = _page_xy(pos, target, pts, FOV_DEG, PAGE_ASPECT)
        assert x.min() > 0 and x.max() < FREE_WIDTH and y.min() > 0 and y.max() < 1, direction  # all seen, none under the panel
        # as near as that allows: along one axis the points span the whole allowed range (the margin's 8 % less)
        spans = [(x.max() - x.min()) / FREE_WIDTH, y.max() - y.min()]
        assert max(spans) > 0.91, (direction, spans)


def test_page_opens_framed_on_the_workspace(demo):
    """A demo's page opens on its scene: the whole workspace's table top in view left of the panel, the camera as near as
    that allows; a body that flew off (a diverged evaluation) does not move the camera out."""
    pytest.importorskip("viser", reason="viser not installed (pip install -e '.[view]')")
    import dataclasses

    from mgwarp.evaluation.viewer.page import FOV_DEG, FREE_WIDTH, PAGE_ASPECT, REPLAY_DIRECTION, ReplayPage, frame_points

    path, ep = demo
    r = v.load_demo(path)
    b = np.asarray(r.bounds, np.float64)
    pts = v.occupied_points(r)
    assert np.all(pts.min(0)[:2] <= b[:2]) and np.all(pts.max(0)[:2] >= b[3:5])  # the table covers the workspace
    assert pts.max(0)[2] >= r.body_q[:, r.body_names.index("gripper_palm"), 2].max()  # the gripper's whole path
    q = r.body_q.copy()
    q[-1, r.body_names.index("drawer_bottom"), :3] = (50.0, -80.0, 30.0)
    far = v.occupied_points(dataclasses.replace(r, body_q=q))
    assert np.all(far >= b[:3] - 0.2 - 1e-9) and np.all(far <= b[3:] + 0.2 + 1e-9)

    page = ReplayPage(r, port=_free_port())
    try:
        cam = page.server.initial_camera
        pos, target = frame_points(pts, REPLAY_DIRECTION)
        assert np.allclose(cam.position, pos) and np.allclose(cam.look_at, target) and np.isclose(cam.fov, np.radians(FOV_DEG))
        table_top = [[x, y, 0.752] for x in (b[0], b[3]) for y in (b[1], b[4])]
        x, y = _page_xy(cam.position, cam.look_at, table_top, FOV_DEG, PAGE_ASPECT)
        assert x.min() > 0 and x.max() < FREE_WIDTH and y.min() > 0 and y.max() < 1
        assert (x.max() - x.min()) / FREE_WIDTH > 0.6  # the workspace spans most of the free width (it was 40 % before)
    finally:
        page.close()


# ------------------------------------------------------------------------------------------------ a real browser


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _browser():
    """Headless chromium through selenium, or a skip naming what is missing."""
    pytest.importorskip("viser", reason="viser not installed (pip install -e '.[view]')")
    if shutil.which("chromium") is None or shutil.which("chromedriver") is None:
        pytest.skip("no headless browser (apt-get install chromium chromium-driver)")
    pytest.importorskip("selenium", reason="selenium not installed")
    from mgwarp.evaluation.viewer.page import chrome

    return chrome((640, 420))


def _canvas_png(driver) -> np.ndarray:
    import io

    from PIL import Image
    from selenium.webdriver.common.by import By

    from mgwarp.evaluation.viewer.page import png as shot

    png = shot(driver, driver.find_element(By.TAG_NAME, "canvas"))
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.float64)


def test_page_in_headless_chromium(demo):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait

    from mgwarp.evaluation.viewer.page import ReplayPage, wait_for_canvas

    driver = _browser()
    path, ep = demo
    r = v.load_demo(path)
    page = ReplayPage(r, port=_free_port())
    try:
        assert page.url.startswith("http://127.0.0.1:")
        driver.get(page.url)
        wait_for_canvas(driver)

        def rows(d):
            return [x.text.split() for x in d.find_elements(By.CSS_SELECTOR, "table tbody tr")]

        WebDriverWait(driver, 300).until(lambda d: len(rows(d)) == len(r.body_names))  # every body listed by the page
        assert [x[0] for x in rows(driver)] == r.body_names
        assert len(page.server.get_clients()) == 1
        time.sleep(2.0)  # let the first frames render (software WebGL)
        before = _canvas_png(driver)
        assert before.std() > 10 and len(np.unique(before.reshape(-1, 3), axis=0)) > 50, "blank canvas"

        palm = r.body_names.index("gripper_palm")
        last = r.num_frames - 1
        want = [f"{x:.3f}" for x in r.body_q[last, palm, :3]]
        assert want != [f"{x:.3f}" for x in r.body_q[0, palm, :3]]
        slider = driver.find_element(By.CSS_SELECTOR, "[role=slider]")
        slider.click()
        slider.send_keys(Keys.END)  # in the browser: the slider to the last frame
        WebDriverWait(driver, 300).until(
            lambda d: page.frame == last and rows(d)[palm][1:] == want
        )  # browser -> server -> browser
        assert int(slider.get_attribute("aria-valuenow")) == last and np.allclose(
            page.body_nodes["gripper_palm"].position, r.body_q[last, palm, :3]
        )
        time.sleep(2.0)
        after = _canvas_png(driver)
        changed = np.abs(after - before).max(-1) > 30
        assert changed.mean() > 0.002, "the bodies did not move on screen"
    finally:
        driver.quit()
        page.close()
