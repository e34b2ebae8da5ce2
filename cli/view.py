"""``mg view``: a demo, an evaluation episode or one keyframe's Gaussians in the browser (viser, on 127.0.0.1)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from ._common import guarded


def register(app: typer.Typer) -> None:
    app.command(
        "view",
        help="Serve a 3D page on 127.0.0.1: DEMO.h5 | RUN/eval/CKPT [--episode K] | RUN --gaussians DEMO.h5 [--keyframe K].",
    )(view)


@guarded("view")
def view(
    target: Path = typer.Argument(
        ..., help="A demo (.h5), an evaluation directory (RUN/eval/last), or a run directory with --gaussians."
    ),
    episode: int = typer.Option(0, "--episode", help="Evaluation episode: its line in episodes.jsonl, from 0."),
    gaussians: Path = typer.Option(
        None, "--gaussians", help="With a run directory: the demo whose keyframe Gaussians are shown."
    ),
    keyframe: int = typer.Option(
        0, "--keyframe", help="With --gaussians: the keyframe transition, from 0 (as mg render numbers them)."
    ),
    ckpt: str = typer.Option("last", "--ckpt", help="With --gaussians: last, best, or a step number."),
    device: str = typer.Option(None, "--device", help="With --gaussians: auto, cpu or cuda (default: the run's device key)."),
    port: int = typer.Option(8080, "--port", help="Port on 127.0.0.1 (the next free one if taken)."),
    export: Path = typer.Option(None, "--export", help="Write the replay as time-sampled USD (.usd/.usda/.usdc/.usdz) and exit."),
    screenshot: Path = typer.Option(None, "--screenshot", help="Save a PNG of the page (headless chromium) and exit."),
    frame: int = typer.Option(None, "--frame", help="Start at this frame (replays; -1: the last)."),
    camera: str = typer.Option(None, "--camera", help="Show this camera's image from the start (front, view_00, ...; replays)."),
) -> None:
    from mgwarp.evaluation.viewer import scene as v
    from mgwarp.runs import config_path, eval_root

    if not 1 <= port <= 65535:
        raise ValueError(f"--port: expected 1..65535, got {port}")
    if gaussians is not None:
        if export is not None:
            raise ValueError("--export: writes the bodies of a replay (a demo or an evaluation episode), not Gaussians")
        from mgwarp.evaluation.policy import Policy
        from mgwarp.runs import open_run_dir

        run = open_run_dir(target)
        from mgwarp.config import load_experiment

        policy = Policy(run, ckpt, device or load_experiment(config_path(run)).device)
        scene = v.load_gaussians(run, gaussians, keyframe, policy=policy)
        from mgwarp.evaluation.viewer.page import GaussiansPage

        page = GaussiansPage(scene, load=lambda k: v.load_gaussians(run, gaussians, k, policy=policy), port=port)
    else:
        if target.is_file():
            replay = v.load_demo(target)
        elif target.is_dir() and (target / "episodes.jsonl").is_file():
            replay = v.load_eval_episode(target, episode)
        elif target.is_dir() and (eval_root(target) / "last" / "episodes.jsonl").is_file():
            replay = v.load_eval_episode(eval_root(target) / "last", episode)
        elif target.is_dir() and config_path(target).is_file():
            raise ValueError(
                f"{target}: a run directory; give --gaussians DEMO.h5, or its evaluation directory ({target}/eval/last)"
            )
        else:
            raise FileNotFoundError(
                f"{target}: expected a demo file (.h5), an evaluation directory holding episodes.jsonl, or a run "
                "directory with --gaussians"
            )
        if export is not None:
            out = v.export_usd(replay, export)
            print(f"wrote {out} ({replay.num_frames} frames, {len(replay.body_names)} bodies)")
            return
        from mgwarp.evaluation.viewer.page import ReplayPage

        page = ReplayPage(replay, port=port)
        if frame is not None:
            if not -replay.num_frames <= frame < replay.num_frames:
                raise ValueError(
                    f"--frame: expected {-replay.num_frames}..{replay.num_frames - 1} (negative: from the end), got {frame}"
                )
            page.set_frame(frame % replay.num_frames)
        if camera is not None:
            names = [c.name for c in replay.cameras]
            if camera not in names:
                raise ValueError(f"--camera: expected one of {', '.join(names)}, got {camera!r}")
            page.show_camera(camera)
    try:
        if screenshot is not None:
            from mgwarp.evaluation.viewer.page import screenshot as shoot

            shoot(page.url, screenshot, settle_s=15.0)  # software WebGL: let the scene and images arrive
            print(f"wrote {screenshot}")
            return
        print(f"mg view: serving {page.url}  (Ctrl-C to stop)", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        page.close()
