"""open drawer (3 placements; "open the _ drawer"): a cabinet with three drawers; pull the named one out by its handle."""

from __future__ import annotations


from mgwarp.tasks.sim.base import Task
from .furniture import DRAWER_NAMES, add_cabinet, facing_quat, handle_position
from mgwarp.tasks.sim.motion import pose_action

OPEN_THRESHOLD = 0.12  # metres pulled out (travel 0.2)


class OpenDrawer(Task):
    name = "open_drawer"
    variation_count = 3

    def instruction(self, variation: int) -> str:
        return f"open the {DRAWER_NAMES[self.check_variation(variation)]} drawer"

    def build(self, env, scene, variation, rng):
        xy = (rng.uniform(-0.02, 0.08), rng.uniform(-0.15, 0.15))
        yaw = rng.uniform(-0.35, 0.35)
        env.handles["cabinet"] = add_cabinet(scene, xy, yaw)
        env.handles["drawer"] = variation

    def expert(self, env):
        cab, k = env.handles["cabinet"], env.handles["drawer"]
        q = facing_quat(cab["yaw"])
        h = handle_position(cab, k)
        out = cab["R"][:, 0]
        yield pose_action(h + 0.1 * out, q, True, False)
        yield pose_action(h, q, True, True)
        yield pose_action(h, q, False, True)
        yield pose_action(h + 0.17 * out, q, False, True)

    def success(self, env):
        return env.joint_position(f"drawer_{DRAWER_NAMES[env.handles['drawer']]}") > OPEN_THRESHOLD
