"""The tasks of the paper (SPEC §6), their bodies and the control-step environment."""
from __future__ import annotations

from hvc_core.tasks.base import Task, TaskEnv, TaskStep
from hvc_core.tasks.bodies import BODIES

TASK_NAMES = ("go_to_target", "walls", "gaps", "forage", "heterogeneous_forage")


def make_task(name: str) -> Task:
    """A fresh task object by its name (the names used in the CLI, files and configs)."""
    if name == "go_to_target":
        from hvc_core.tasks.go_to_target import GoToTarget
        return GoToTarget()
    if name in ("walls", "gaps"):
        from hvc_core.tasks.corridors import Gaps, Walls
        return Walls() if name == "walls" else Gaps()
    if name in ("forage", "heterogeneous_forage"):
        from hvc_core.tasks.forage import Forage, HeterogeneousForage
        return Forage() if name == "forage" else HeterogeneousForage()
    raise ValueError(f"unknown task {name!r} (valid: {', '.join(TASK_NAMES)})")


def make_task_env(name: str, body: str = "humanoid", **kw) -> TaskEnv:
    return TaskEnv(make_task(name), body=body, **kw)


__all__ = ["TASK_NAMES", "BODIES", "Task", "TaskEnv", "TaskStep", "make_task", "make_task_env"]
