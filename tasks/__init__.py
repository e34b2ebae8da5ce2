"""Newton tabletop tasks (RLBench-like), expert demonstrations and keyframes, in three wings: ``sim/`` the simulation
core (scene, robot, motion layer, TaskEnv, cameras, batched worlds), ``library/`` the ten tasks, ``demos/`` demo
generation (recording, keyframes, contact sheets).

    from mgwarp.tasks import get_task, list_tasks, TaskEnv
    env = TaskEnv(get_task("open_drawer"))
    env.reset(variation=0, seed=3)
    result = env.step(action9)          # xyz, quat xyzw, open, ignore_collisions -> StepResult(ok, reason)
    env.success()

The paper's ten tasks (166 variations; docs/tasks.md). A new task: a module in ``library/`` with a :class:`Task` subclass,
registered in ``_load`` below, and its name in :data:`mgwarp.schema.PAPER_TASKS` (the experiment's task list).
"""

from __future__ import annotations

from .sim.base import Task, TaskEnv, StepResult
from .sim.motion import Action, PlanningError

_REGISTRY: dict[str, type[Task]] = {}


def register(cls: type[Task]) -> type[Task]:
    _REGISTRY[cls.name] = cls
    return cls


def _load() -> None:
    if _REGISTRY:
        return
    from .library.close_jar import CloseJar
    from .library.drag_stick import DragStick
    from .library.meat_off_grill import MeatOffGrill
    from .library.open_drawer import OpenDrawer
    from .library.push_buttons import PushButtons
    from .library.put_in_drawer import PutInDrawer
    from .library.slide_block import SlideBlock
    from .library.stack_blocks import StackBlocks
    from .library.sweep_to_dustpan import SweepToDustpan
    from .library.turn_tap import TurnTap

    for cls in (
        OpenDrawer,
        SlideBlock,
        PushButtons,
        StackBlocks,
        CloseJar,
        TurnTap,
        MeatOffGrill,
        PutInDrawer,
        SweepToDustpan,
        DragStick,
    ):
        register(cls)


def list_tasks() -> list[str]:
    _load()
    return list(_REGISTRY)


def get_task(name: str) -> Task:
    _load()
    if name not in _REGISTRY:
        raise ValueError(f"task: expected one of {list(_REGISTRY)}, got {name!r}")
    return _REGISTRY[name]()


__all__ = ["Task", "TaskEnv", "StepResult", "Action", "PlanningError", "get_task", "list_tasks", "register"]
