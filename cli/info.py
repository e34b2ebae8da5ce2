"""``mg info`` (versions, devices, kernel cache) and ``mg quickstart`` (the README's main job: the whole pipeline)."""

from __future__ import annotations

from pathlib import Path

import typer

from ._common import guarded, start_warp


def register(app: typer.Typer) -> None:
    app.command("info", help="Versions of mgwarp/warp/newton/torch, devices seen by Warp and torch, the Warp kernel cache.")(info)
    app.command(
        "quickstart", help="generate-demos -> train -> eval on configs/quick.yaml (resumable); says where the results are."
    )(quickstart)


@guarded("info")
def info() -> None:
    import importlib.metadata as md

    import torch
    import warp as wp
    from rich.console import Console
    from rich.table import Table

    from mgwarp.kernels import init_warp
    from mgwarp.procs import init_warp_quietly

    driver = init_warp_quietly()  # the one place the missing-driver notice appears (other verbs start Warp quietly)
    init_warp()
    t = Table(title="mgwarp", show_header=False)
    for pkg in ("mgwarp", "warp-lang", "newton", "mujoco", "mujoco-warp", "torch", "numpy"):
        try:
            t.add_row(pkg, md.version(pkg))
        except md.PackageNotFoundError:
            t.add_row(pkg, "not installed")
    t.add_row("cuda", "available" if driver else "not available: Warp could not find or load the NVIDIA CUDA driver (CPU only)")
    t.add_row("warp devices", ", ".join(f"{d.alias} ({d.name})" for d in wp.get_devices()))
    cuda = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else []
    t.add_row("torch devices", ", ".join(["cpu"] + [f"cuda:{i} ({n})" for i, n in enumerate(cuda)]))
    t.add_row("warp kernel cache", str(wp.config.kernel_cache_dir))
    Console().print(t)


@guarded("quickstart")
def quickstart(
    overrides: list[str] = typer.Argument(None, help="Dotted overrides of configs/quick.yaml, e.g. train.steps=50."),
    config: str = typer.Option("quick", "--config", help="Experiment YAML file or shipped name."),
    pretrained: bool = typer.Option(
        True,
        "--pretrained/--no-pretrained",
        help="Also evaluate the policy shipped with mgwarp (configs/cpu_multi.yaml's three tasks, trained on an H100; "
        "its card says how and what it measured).",
    ),
) -> None:
    """generate-demos -> train -> eval on ``configs/quick.yaml``: the whole pipeline, resumable at every stage.

    Demos already on disk are kept, an unfinished training run of this experiment resumes, a finished one is evaluated.
    """
    from rich.console import Console

    from mgwarp.config import load_experiment
    from mgwarp.io import check_writable

    exp = load_experiment(config, overrides or [])
    check_writable(Path(exp.run_root) / exp.name, "run_root")
    start_warp()  # only now: a bad override is one line, before Warp, Newton and torch are imported
    from mgwarp import stages
    from mgwarp.evaluation.evaluate import evaluate

    console = Console()
    parts = 4 if pretrained else 3
    console.rule(f"1/{parts} demos")
    stages.demos(exp, "train", log=console.print)
    stages.demos(exp, "test", log=console.print)
    picture = voxel_picture(exp)
    console.print(f"demos under {exp.data.root} (first front view voxelized: {picture})")
    console.rule(f"2/{parts} train")
    run = stages.run_directory(exp, ["mg", "quickstart", *(overrides or [])], reuse_latest=True)
    result = stages.train(
        exp,
        run,
        on_start=lambda tr: console.print(
            f"run {run}: step {tr.step} of {exp.train.steps} on {tr.device}, {len(tr.dataset)} samples"
        ),
    )
    if result.get("trained_before"):
        console.print(f"run {run}: already trained ({result['step']} steps)")
    elif not stages.ended(result):
        console.print(f"interrupted at step {result['step']}; run `mg quickstart` again to resume")
        raise typer.Exit(130)
    console.rule(f"3/{parts} eval")
    summary, out_dir = evaluate(run)
    from mgwarp.evaluation.tables import INTERVAL_NOTE, text_lines

    for line in text_lines(summary):  # successes/episodes, rate and Wilson 95 % interval per task, category, Average
        console.print(f"  {line}", markup=False)
    console.print(f"  {INTERVAL_NOTE}", markup=False, style="dim")
    console.print(f"run directory: {run} (config, metrics.csv, previews/, checkpoints/); eval tables and episodes: {out_dir}")
    if pretrained:
        shipped_policy(exp, console)


def shipped_policy(exp, console, name: str | None = None) -> dict:
    """Step 4 of the quickstart: the policy shipped in mgwarp.pretrained (``QUICKSTART`` unless ``name``), evaluated
    closed-loop on its card's quickstart subset of its test episodes (built here when missing, under data.root's parent),
    so a newcomer sees a policy that works beside the few-step one above."""
    from mgwarp.evaluation.evaluate import evaluate
    from mgwarp.evaluation.tables import text_lines
    from mgwarp.pretrained import QUICKSTART, card, install_run, quickstart_overrides

    name = name or QUICKSTART
    info = card(name)
    console.rule("4/4 a policy that learned")
    console.print(f"{name}: {info['what']} Reproduce it with `{info['command']}` ({info['measured']}).", markup=False)
    q = info.get("quickstart")
    if q is not None:
        console.print(
            f"Here on its first {q['episodes']} {', '.join(q['tasks'])} test episode(s) (where it was measured: "
            f"{q['successes']}/{q['episodes'] * len(q['tasks'])}).",
            markup=False,
        )
    run = install_run(
        name, Path(exp.run_root) / "pretrained" / name, Path(exp.data.root).parent / info["data_root"], quickstart_overrides(name)
    )
    summary, out_dir = evaluate(run)
    for line in text_lines(summary):
        console.print(f"  {line}", markup=False)
    console.print(f"eval tables and episodes of the shipped policy: {out_dir}")
    return summary


def voxel_picture(exp) -> str:
    """rgb | depth of the first training demo's first front frame | the voxels (top, front, side) of that frame as the policy
    sees it (every input camera fused, :func:`mgwarp.observation.observe`)."""
    from mgwarp.data.store import find_episodes
    from mgwarp.data.episode import read_episode
    from mgwarp.observation import episode_frames, observe
    from mgwarp.rig import FRONT
    from mgwarp.viz import depth_to_rgb, save_png, tile, upscale, voxel_projections

    path = find_episodes(exp.data.root, "train", exp.tasks[:1], 1)[exp.tasks[0]][0]
    ep = read_episode(path)
    cam = ep.cameras[FRONT]
    rgb = cam.rgb[0].astype("float32") / 255.0
    grid = observe(
        episode_frames(ep, 0, exp.data.input_cameras), exp.data.input_cameras, exp.data.bounds, exp.model.voxel_size, "cpu"
    )["voxels"][0].numpy()
    grid[:3] = (grid[:3] + 1.0) / 2.0  # the grid's colours are in [-1, 1]; the picture's in [0, 1]
    h = 3 * max(64, exp.data.image_size)
    sheet = tile(
        [upscale(rgb, h), upscale(depth_to_rgb(cam.depth[0]), h), upscale(voxel_projections(grid), h)],
        labels=["front rgb", "front depth", "voxels: top | front | side"],
    )
    return str(save_png(Path(exp.run_root) / exp.name / "voxels.png", sheet))
