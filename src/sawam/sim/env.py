"""A robosuite task as an RGB-D source: Panda, OSC_POSE, seeded resets, rendering on demand.

    env = SimEnv("Lift", cameras=("wrist", "agentview"), image_size=(64, 64))
    env.reset(seed=3)                      # low-dim robosuite observation dict
    frame = env.observe()                  # Frame: rgb/depth/extrinsics per camera, proprio, state
    obs, reward, success = env.step(a)     # a: 7 floats in [-1, 1] (clipped)

Actions (7-D, robosuite units after scaling): ``[dx, dy, dz]`` end-effector position deltas (1.0 =
5 cm), ``[dax, day, daz]`` axis-angle rotation deltas in the world frame (1.0 = 0.5 rad), gripper
(-1 open, +1 close). Proprio (9-D, Cosmos-Policy's): ``robot0_gripper_qpos`` (2, metres),
``robot0_eef_pos`` (3, metres, world), ``robot0_eef_quat`` (4, x,y,z,w).

Determinism: the model (object sizes, textures) is built from ``model_seed`` so every process builds
the same one, and ``reset(seed)`` reseeds robosuite's generator in place, so the same seed gives the
same initial state in any process. Rendering never touches the simulation: an episode is the same
whether it is rendered at every step or never.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import GL_BACKEND  # noqa: F401  (sets MUJOCO_GL before mujoco is imported)
from .render import CameraRenderer, RenderSettings, SceneHook
from .tasks import TaskSpec, task_spec

PROPRIO_KEYS = ("robot0_gripper_qpos", "robot0_eef_pos", "robot0_eef_quat")
PROPRIO_DIM = 9
ACTION_DIM = 7


@dataclass
class Frame:
    """One observation. ``rgb[c]`` H,W,3 uint8 top-down; ``depth[c]`` H,W float32 metres (0 = hole);
    ``extrinsics[c]`` 4,4 camera-to-world (OpenCV); ``proprio`` 9 float32; ``state`` S float64."""

    rgb: dict[str, np.ndarray]
    depth: dict[str, np.ndarray]
    extrinsics: dict[str, np.ndarray]
    proprio: np.ndarray
    state: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def policy_obs(self, instruction: str) -> dict[str, Any]:
        """A batch of one in the :mod:`sawam.batch` contract: rgb ``1,H,W,3`` uint8, depth ``1,H,W``
        metres, proprio ``1,9`` float32, instruction."""
        return {"rgb": {c: v[None] for c, v in self.rgb.items()},
                "depth": {c: v[None] for c, v in self.depth.items()},
                "proprio": self.proprio[None].astype(np.float32), "instruction": instruction}


def _quiet_robosuite() -> None:
    for name in ("robosuite", "robosuite_logs"):
        logging.getLogger(name).setLevel(logging.ERROR)


def controller_config() -> dict:
    """robosuite 1.5's BASIC composite controller for the Panda: OSC_POSE arm, delta input."""
    from robosuite.controllers import load_composite_controller_config

    with contextlib.redirect_stdout(io.StringIO()):
        cfg = load_composite_controller_config(controller="BASIC", robot="Panda")
    arm = cfg["body_parts"]["right"]
    if arm.get("type") != "OSC_POSE" or arm.get("input_type", "delta") != "delta":
        raise RuntimeError(f"expected an OSC_POSE delta arm controller, got {arm.get('type')}/{arm.get('input_type')}")
    return cfg


class SimEnv:
    """``cameras``: sawam names / ``name=robosuite_cam`` / a mapping (see :meth:`TaskSpec.camera_map`);
    ``image_size`` (H, W); ``settings``: tuned rendering by default. No camera -> no GL context."""

    def __init__(self, task: str | TaskSpec, cameras: Sequence[str] | Mapping[str, str] | None = ("wrist", "agentview"),
                 image_size: tuple[int, int] = (128, 128), settings: RenderSettings | None = None,
                 control_freq: int = 20, model_seed: int = 0, horizon: int | None = None, **env_kwargs: Any) -> None:
        import robosuite

        _quiet_robosuite()
        self.spec = task if isinstance(task, TaskSpec) else task_spec(task)
        self.cameras = self.spec.camera_map(cameras) if cameras is not None and len(cameras) else {}
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.horizon = int(horizon or self.spec.horizon)
        kwargs = dict(robots="Panda", controller_configs=controller_config(), has_renderer=False,
                      has_offscreen_renderer=False, use_camera_obs=False, use_object_obs=True, hard_reset=False,
                      ignore_done=True, reward_shaping=False, control_freq=control_freq, horizon=10_000,
                      seed=model_seed)
        kwargs.update(self.spec.env_kwargs)
        kwargs.update(env_kwargs)
        with contextlib.redirect_stdout(io.StringIO()):
            self.env = robosuite.make(self.spec.env_name, **kwargs)
        self.settings = settings or RenderSettings()
        self._renderer: CameraRenderer | None = None
        self._obs: dict[str, np.ndarray] | None = None
        self.steps = 0

    # ------------------------------------------------------------------ simulation
    @property
    def instruction(self) -> str:
        return self.spec.instruction

    @property
    def model(self):
        return self.env.sim.model._model

    @property
    def data(self):
        return self.env.sim.data._data

    def model_fingerprint(self) -> str:
        """Hash of the model's sizes and geometry: a replayed state needs the same model."""
        m = self.model
        h = hashlib.sha256()
        for arr in (m.geom_size, m.body_pos, m.geom_rgba, m.body_mass):
            h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        h.update(f"{m.nq},{m.nv},{m.nu},{m.ngeom}".encode())
        return h.hexdigest()[:16]

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Reset to a seeded initial state (None: continue robosuite's generator)."""
        if seed is not None:
            self.env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state
        with contextlib.redirect_stdout(io.StringIO()):
            self._obs = self.env.reset()
        self.steps = 0
        return self._obs

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        """Apply one 7-D action (clipped to [-1, 1]); returns (low-dim obs, reward, success)."""
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"expected a {ACTION_DIM}-D action, got shape {np.shape(action)}")
        if not np.isfinite(a).all():
            raise ValueError(f"action has NaN/inf: {a}")
        self._obs, reward, _, _ = self.env.step(np.clip(a, -1.0, 1.0))
        self.steps += 1
        return self._obs, float(reward), self.success()

    def success(self) -> bool:
        return bool(self.env._check_success())

    @property
    def raw_obs(self) -> dict[str, np.ndarray]:
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs

    def proprio(self) -> np.ndarray:
        o = self.raw_obs
        return np.concatenate([np.asarray(o[k], dtype=np.float32).reshape(-1) for k in PROPRIO_KEYS])

    def get_state(self) -> np.ndarray:
        """Flattened simulator state (time, qpos, qvel) as float64."""
        return np.asarray(self.env.sim.get_state().flatten(), dtype=np.float64)

    def set_state(self, state: np.ndarray) -> None:
        """Restore a flattened state and recompute kinematics and observations (for replay)."""
        self.env.sim.set_state_from_flattened(np.asarray(state, dtype=np.float64))
        self.env.sim.forward()
        self._obs = self.env._get_observations(force_update=True)

    # ------------------------------------------------------------------ rendering
    @property
    def renderer(self) -> CameraRenderer:
        if self._renderer is None:
            if not self.cameras:
                raise RuntimeError("this SimEnv has no cameras")
            h, w = self.image_size
            self._renderer = CameraRenderer(self.model, max_size=(max(h, 256), max(w, 256)), settings=self.settings)
        return self._renderer

    def intrinsics(self, size: tuple[int, int] | None = None) -> dict[str, np.ndarray]:
        """``{camera: 3x3 K}`` at ``size`` (default: the env's image size)."""
        size = size or self.image_size
        return {c: self.renderer.intrinsics(rc, size) for c, rc in self.cameras.items()}

    def observe(self, scene_hook: SceneHook | None = None, size: tuple[int, int] | None = None) -> Frame:
        """Render every camera now (validated frames) and read proprio and the simulator state."""
        size = size or self.image_size
        names = {rc: c for c, rc in self.cameras.items()}
        hook = None if scene_hook is None else (lambda scene, rc: scene_hook(scene, names[rc]))
        frames = self.renderer.render(self.data, list(self.cameras.values()), size, scene_hook=hook)
        rgb = {c: frames[rc][0] for c, rc in self.cameras.items()}
        depth = {c: frames[rc][1] for c, rc in self.cameras.items()}
        ext = {c: self.renderer.extrinsics(self.data, rc) for c, rc in self.cameras.items()}
        return Frame(rgb, depth, ext, self.proprio(), self.get_state())

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.env.close()
