"""push buttons (50 colour sequences of 1-3 buttons; "push the _ button, [then the _ button]").

Three spring-loaded buttons (caps on prismatic joints with a passive spring); a press is a cap pushed past
``PRESS_DEPTH``. Success: the presses, in order, are exactly the instructed sequence.
"""

from __future__ import annotations

import numpy as np

from mgwarp.tasks.sim import palette
from mgwarp.tasks.sim.base import Task
from mgwarp.geometry import down_quat
from .layout import place_apart
from mgwarp.tasks.sim.motion import pose_action
from mgwarp.tasks.sim.robot import FINGER_HALF, FINGER_Z
from mgwarp.tasks.sim.scene import TABLE_TOP

NUM_BUTTONS = 3
BASE_HALF = (0.04, 0.04, 0.012)
CAP_HALF = (0.025, 0.025, 0.01)
TRAVEL = 0.012
PRESS_DEPTH = 0.007


def _variations() -> list[tuple[str, ...]]:
    rng = np.random.default_rng(20240713)
    out: list[tuple[str, ...]] = []
    while len(out) < 50:
        n = 1 + len(out) % 3
        seq = tuple(str(c) for c in rng.choice(palette.COLOR_NAMES, size=n, replace=False))
        if seq not in out:
            out.append(seq)
    return out


VARIATIONS = _variations()


class PushButtons(Task):
    name = "push_buttons"
    variation_count = len(VARIATIONS)

    def instruction(self, variation: int) -> str:
        seq = VARIATIONS[self.check_variation(variation)]
        return "push the " + ", then the ".join(f"{c} button" for c in seq)

    def build(self, env, scene, variation, rng):
        import warp as wp

        seq = VARIATIONS[variation]
        others = [c for c in palette.COLOR_NAMES if c not in seq]
        colors = list(seq) + [str(c) for c in rng.choice(others, size=NUM_BUTTONS - len(seq), replace=False)]
        order = rng.permutation(NUM_BUTTONS)
        xy = place_apart(rng, NUM_BUTTONS, (0.0, 0.3), (-0.25, 0.25), 0.13)
        b = scene.builder
        buttons = {}
        for slot, k in enumerate(order):
            name = colors[k]
            x, y = xy[slot]
            base_z = TABLE_TOP + BASE_HALF[2]
            scene.add_static_box(f"button_base_{name}", (x, y, base_z), None, BASE_HALF, (0.3, 0.3, 0.32))
            # The cap floats TRAVEL above the base on its joint (a visual-only stem joins them), so a press is free travel.
            cap_z = TABLE_TOP + 2 * BASE_HALF[2] + TRAVEL + 0.002 + CAP_HALF[2]
            scene.add_static_box(
                f"button_stem_{name}",
                (x, y, TABLE_TOP + 2 * BASE_HALF[2] + 0.01),
                None,
                (0.012, 0.012, 0.01),
                (0.5, 0.5, 0.52),
                collides=False,
            )
            cap = scene.add_link(f"button_{name}", (x, y, cap_z))
            scene.add_box(cap, f"button_cap_{name}", (0, 0, 0), None, CAP_HALF, palette.color(name), density=400.0)
            j = b.add_joint_prismatic(
                -1,
                cap,
                parent_xform=wp.transform(wp.vec3(x, y, cap_z), wp.quat_identity()),
                axis=(0.0, 0.0, 1.0),
                limit_lower=-TRAVEL,
                limit_upper=0.0,
                stiffness=400.0,
                rest_q=0.0,
                damping=4.0,
                armature=0.01,
                label=f"button_{name}",
            )
            b.add_articulation([j], label=f"button_{name}")
            scene.joints[f"button_{name}"] = j
            buttons[name] = np.array([x, y, cap_z + CAP_HALF[2]])  # cap top centre
        env.handles.update(buttons=buttons, sequence=seq, presses=[], down=set())

    def on_frame(self, env):
        down = env.handles["down"]
        for name in env.handles["buttons"]:
            q = env.joint_position(f"button_{name}")
            if q < -PRESS_DEPTH and name not in down:
                down.add(name)
                env.handles["presses"].append(name)
            elif q > -PRESS_DEPTH * 0.5 and name in down:
                down.discard(name)

    def expert(self, env):
        q = down_quat(0.0)
        tip = FINGER_HALF[2] + FINGER_Z  # fingertips beyond the tip frame along the approach axis
        for name in env.handles["sequence"]:
            top = env.handles["buttons"][name]
            yield pose_action(top + (0, 0, 0.08), q, False, False)
            yield pose_action(top + (0, 0, tip - TRAVEL + 0.001), q, False, True)
        # The demonstration ends on the last press (it completes the sequence): a lift after it was one more keyframe.

    def success(self, env):
        return list(env.handles["presses"]) == list(env.handles["sequence"])
