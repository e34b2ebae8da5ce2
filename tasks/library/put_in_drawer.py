"""put in drawer (3 placements: bottom/middle/top; "put the item in the _ drawer"): open the named drawer of the cabinet
(furniture.add_cabinet, as in open_drawer), pick the item from the cabinet top and put it inside the drawer.

Success (strict): the item lies inside the named drawer (its centre within the drawer's inner walls, resting on its floor),
at rest, and the gripper has let go of it.
"""

from __future__ import annotations

import numpy as np

from mgwarp.tasks.sim.base import Task
from .furniture import CAB_D, CAB_W, DRAWER_H, DRAWER_NAMES, PLATE, add_cabinet, drawer_centre_z, facing_quat, handle_position
from mgwarp.geometry import down_quat, quat_to_matrix, yaw_quat
from mgwarp.tasks.sim.motion import held_bodies, pose_action
from .parts import carry_yaw, grasp_yaw, quat_yaw

ITEM_HALF = 0.02
ITEM_COLOR = (0.2, 0.55, 0.75)
PULL = 0.19  # of the drawer's 0.2 m travel
CAB_H = 3 * DRAWER_H + 4 * PLATE
FLOOR_TOP = -(DRAWER_H / 2 - 0.004) + 0.008  # drawer floor's top face in the drawer frame
WALL_TOP = -0.01 + (DRAWER_H / 2 - 0.004 - 0.01)  # side walls' top in the drawer frame
INNER_X = CAB_D / 2 - PLATE / 2 - 0.004 - 0.012  # inner half length (front plate / back wall), drawer frame
INNER_Y = CAB_W / 2 - PLATE - 0.004 - 0.01  # inner half width
DROP = 0.024  # item bottom above the drawer floor when released (the palm stays above the drawer's walls)


class PutInDrawer(Task):
    name = "put_in_drawer"
    variation_count = len(DRAWER_NAMES)

    def instruction(self, variation: int) -> str:
        return f"put the item in the {DRAWER_NAMES[self.check_variation(variation)]} drawer"

    def build(self, env, scene, variation, rng):
        xy = (rng.uniform(-0.02, 0.08), rng.uniform(-0.15, 0.15))
        yaw = rng.uniform(-0.35, 0.35)
        cab = add_cabinet(scene, xy, yaw)
        local = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.07, 0.07), CAB_H + ITEM_HALF])
        p = cab["origin"] + cab["R"] @ local
        scene.add_free_box("obj_item", p, yaw_quat(yaw + rng.uniform(-0.6, 0.6)), (ITEM_HALF,) * 3, ITEM_COLOR, mass=0.05, mu=0.8)
        env.handles.update(cabinet=cab, drawer=variation)

    def _drawer_local(self, env, p):
        name = DRAWER_NAMES[env.handles["drawer"]]
        d = env.body_pose(f"drawer_{name}")
        return quat_to_matrix(d[3:]).T @ (np.asarray(p[:3], np.float64) - d[:3])

    def expert(self, env):
        cab, k = env.handles["cabinet"], env.handles["drawer"]
        R, yaw = cab["R"], cab["yaw"]
        out = R[:, 0]
        qf = facing_quat(yaw)
        h = handle_position(cab, k)
        # Open the drawer by its handle. Every gripper action here acts on arrival of its move (the gripper acts while the arm
        # settles): stopping first and then acting at the same pose is two keyframes for PerAct's heuristic.
        yield pose_action(h + 0.1 * out, qf, True, False)
        yield pose_action(h, qf, False, True)  # close on the handle
        yield pose_action(h + PULL * out, qf, True, True)  # pull, let go
        yield pose_action(h + (PULL + 0.08) * out, qf, True, True)
        # Pick the item from the cabinet top.
        p = env.body_pose("obj_item")
        gy = grasp_yaw(quat_yaw(p[3:]), yaw)
        q = down_quat(gy)
        grip = p[:3] + (0, 0, 0.018 - ITEM_HALF)  # fingertips 3 mm above the item's bottom
        yield pose_action(grip + (0, 0, 0.08), q, True, False)
        yield pose_action(grip, q, False, True)
        # Into the exposed part of the drawer: between the cabinet's front and the drawer's front plate.
        name = DRAWER_NAMES[k]
        opened = env.joint_position(f"drawer_{name}")
        front = CAB_D / 2  # carcass front face (cabinet frame x)
        plate = PLATE / 2 + opened + INNER_X  # drawer front plate's inner face (cabinet frame x)
        x = 0.5 * (front + plate) + 0.01
        floor = drawer_centre_z(k) + FLOOR_TOP
        dest = cab["origin"] + R @ np.array([x, 0.0, 0.0])
        dest[2] = floor + DROP + ITEM_HALF
        # Lift, turning the gripper's x axis along the drawer (the carry runs along it: see parts.carry_yaw).
        gy = carry_yaw(out[:2], gy)
        q = down_quat(gy)
        lift = grip + (0, 0, 0.08)
        yield pose_action(lift, q, False, True)
        tip, now = env.tip_pose(), env.body_pose("obj_item")
        place = dest + (tip[:3] - now[:3])
        yield pose_action(np.array([place[0], place[1], lift[2]]), q, False, False)
        yield pose_action(place, q, True, True)  # lower into the drawer, let go
        yield pose_action(place + (0, 0, 0.1), q, True, True)

    def success(self, env):
        body = env.scene.bodies["obj_item"]
        loc = self._drawer_local(env, env.body_pose("obj_item"))
        inside = abs(loc[0]) < INNER_X - ITEM_HALF * 0.5 and abs(loc[1]) < INNER_Y - ITEM_HALF * 0.5
        on_floor = FLOOR_TOP < loc[2] < FLOOR_TOP + 2 * ITEM_HALF + 0.01
        still = float(np.linalg.norm(env.sim.body_qd()[body])) < 0.05
        return bool(inside and on_floor and still and env.open and body not in held_bodies(env.sim, env.robot))

    def debug(self, env):
        return {
            "item_in_drawer": np.round(self._drawer_local(env, env.body_pose("obj_item")), 3).tolist(),
            "opened": round(env.joint_position(f"drawer_{DRAWER_NAMES[env.handles['drawer']]}"), 3),
        }
