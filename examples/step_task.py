"""Build one Newton task scene and drive it with the task's scripted expert, one keyframe action at a time.

What it shows: the task layer (``mgwarp.tasks``) that demos and closed-loop evaluation both run on. ``get_task`` names a
task, ``TaskEnv.reset(variation, seed)`` builds its scene deterministically, ``task.expert(env)`` yields keyframe actions
(xyz, quaternion xyzw, gripper open, ignore collisions) and ``TaskEnv.step`` plans and simulates each one; the task's
physical success check says whether it worked. The front camera's view before and after is rendered with Newton's camera
sensor (``mgwarp.tasks.sim.cameras``) and written as one PNG.

Run it from the repository root (CPU physics, a few seconds of simulation):

    python examples/step_task.py                          # slide_block, variation 0, seed 21
    python examples/step_task.py --task turn_tap --seed 5 --out out/
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from mgwarp.rig import FRONT
from mgwarp.tasks import TaskEnv, get_task, list_tasks
from mgwarp.tasks.sim.cameras import Renderer, capture
from mgwarp.viz import save_png, tile, upscale


def front_view(env: TaskEnv, renderer: Renderer, size: int):
    """RGB of the front camera on the live scene, as floats in [0, 1] (capture also returns depth, K and the viewmat)."""
    rgb, _depth, _K, _V = capture(renderer, env.sim.state, [FRONT], size, env.tip_pose)[FRONT]
    return rgb / 255.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="slide_block", choices=list_tasks())
    ap.add_argument("--variation", type=int, default=0, help="which variation of the task (its instruction's target)")
    ap.add_argument("--seed", type=int, default=21, help="the scene's layout (object positions) comes from the seed")
    ap.add_argument("--size", type=int, default=64, help="rendered image size in pixels")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: a new temporary directory)")
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="mgwarp_task_"))
    out.mkdir(parents=True, exist_ok=True)

    # record=False: keep only the latest physics frame (demo recording keeps them all, to render every frame later)
    env = TaskEnv(get_task(args.task), record=False)
    env.reset(args.variation, args.seed)  # builds the scene on the CPU and lets the objects settle
    print(f"task {args.task} variation {args.variation} seed {args.seed}: {env.instruction!r}")
    renderer = Renderer(env.sim.model, args.size)
    before = front_view(env, renderer, args.size)

    steps = 0
    for action in env.task.expert(env):  # the expert may read the live scene between actions
        result = env.step(action)  # plan a path to the keyframe pose, simulate it, open/close the gripper on arrival
        steps += 1
        x, y, z = action.position
        print(
            f"step {steps}: to ({x:.3f}, {y:.3f}, {z:.3f}) gripper {'open' if action.open else 'closed'}"
            f" -> {'ok' if result.ok else 'failed: ' + result.reason} ({result.frames} physics frames)"
        )
        if not result.ok:  # a planning failure moves nothing; the expert's next actions would assume it had
            break

    after = front_view(env, renderer, args.size)
    png = save_png(out / f"{args.task}.png", tile([upscale(before, 128), upscale(after, 128)], labels=["before", "after"]))
    print(f"front view before | after: {png}")
    print(f"success: {env.success()}")
    print(f"steps: {steps}")


if __name__ == "__main__":
    main()
