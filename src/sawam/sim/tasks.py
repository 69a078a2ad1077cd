"""The robosuite tasks sawam knows: robosuite environment, instruction, camera names, step budget.

Sawam camera names are short and map to robosuite cameras (``DEFAULT_CAMERAS``); ``side`` is
``sideview`` except in the PickPlace arena, which has no sideview and uses ``frontview``.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

DEFAULT_CAMERAS: dict[str, str] = {"wrist": "robot0_eye_in_hand", "agentview": "agentview", "side": "sideview"}


@dataclass(frozen=True)
class TaskSpec:
    """``horizon``: evaluation step budget at ``control_freq`` Hz (the experts need about half of it).
    ``target``: the object the task picks (segmentation masks): an attribute of the robosuite env holding a
    MujocoObject (``cube``, ``cubeA``) or the name of one of ``env.objects`` (``Can``)."""

    name: str
    env_name: str
    instruction: str
    horizon: int
    side_camera: str = "sideview"
    target: str = ""
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def camera_map(self, cameras: Sequence[str] | Mapping[str, str] | None = None) -> dict[str, str]:
        """Sawam camera name -> robosuite camera. ``cameras``: sawam names (``wrist``, ``agentview``,
        ``side``), ``name=robosuite_camera`` strings, or an explicit mapping; None -> all three."""
        if isinstance(cameras, Mapping):
            return dict(cameras)
        defaults = {**DEFAULT_CAMERAS, "side": self.side_camera}
        out: dict[str, str] = {}
        for c in cameras if cameras is not None else tuple(defaults):
            name, sep, target = c.partition("=")
            if sep:
                out[name] = target
            elif name in defaults:
                out[name] = defaults[name]
            else:  # a raw robosuite camera name
                out[name] = name
        if not out:
            raise ValueError("at least one camera is needed")
        return out


TASKS: dict[str, TaskSpec] = {
    "Lift": TaskSpec("Lift", "Lift", "lift the red cube", horizon=150, target="cube"),
    "Stack": TaskSpec("Stack", "Stack", "stack the red cube on top of the green cube", horizon=250, target="cubeA"),
    "PickPlaceCan": TaskSpec("PickPlaceCan", "PickPlaceCan", "pick up the can and put it in its bin",
                             horizon=300, side_camera="frontview", target="Can"),
    "PickPlaceMilk": TaskSpec("PickPlaceMilk", "PickPlaceMilk", "pick up the milk carton and put it in its bin",
                              horizon=300, side_camera="frontview", target="Milk"),
    "PickPlaceBread": TaskSpec("PickPlaceBread", "PickPlaceBread", "pick up the bread and put it in its bin",
                               horizon=300, side_camera="frontview", target="Bread"),
    "PickPlaceCereal": TaskSpec("PickPlaceCereal", "PickPlaceCereal", "pick up the cereal box and put it in its bin",
                                horizon=300, side_camera="frontview", target="Cereal"),
}


def task_spec(name: str) -> TaskSpec:
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; tasks: {sorted(TASKS)}")
    return TASKS[name]
