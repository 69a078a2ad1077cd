"""Scripted experts (privileged: they read object poses from the simulator) and a random policy.

Every expert is a phase machine over one pick-and-place: approach above the object with the gripper
aligned to its faces, descend, close, lift, then (Stack, PickPlaceCan) carry over the goal, lower,
release and retreat. A failed grasp (the object does not follow the hand) re-opens and starts again.
Actions are proportional moves towards the phase's end-effector target (see :mod:`sawam.sim.env`
for the 7-D action units) plus Gaussian noise of std ``noise`` on the six arm dimensions, clipped
to [-1, 1]; the recorded actions are the noisy ones that were executed.

Both implement :class:`sawam.protocols.Policy`; the expert is also :class:`sawam.protocols.SimulatorAware`
(``attach(env)`` once per episode: its privileged access; the random policy ignores everything). They act in one simulator: ``select_action(obs)``
returns ``(7,)`` (no batch axis, as collection steps the env with it); ``predict_chunk`` returns the next
action(s) as a 1-step chunk ``B,1,D`` (``B = 1`` for the expert; the random policy takes ``B`` from the
observation, 1 when it holds no arrays), and advances the policy exactly as ``select_action`` does. Their
:attr:`metadata`: no cameras (``cameras = ()``, ``image_size = None``), ``proprio_dim = 0``, chunks of one
action (``action_horizon = n_exec = 1``), ``delta_eef`` actions (the 7-D OSC_POSE of :mod:`sawam.sim.env`),
``uses_instruction = False`` (also ``conditions_on_text = False``: the language robustness axis does not
apply). Noise follows the protocol's seeding contract: ``reset(seed)`` restarts the numpy stream; one call's
``seed=`` draws from a fresh numpy stream, ``generator=`` (torch, float64 draws) from that generator.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..protocols import PolicyMetadata

POS_SCALE = 0.05  # metres of end-effector motion for an action of 1.0 (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians for an action of 1.0
R_DOWN = np.diag([1.0, -1.0, -1.0])  # gripper pointing down, world-aligned yaw


def quat_xyzw_to_mat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector (radians) of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-8:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    n = np.linalg.norm(axis)
    if n < 1e-8:  # angle ~ pi: axis from the symmetric part
        w, v = np.linalg.eigh((r + r.T) / 2.0)
        return v[:, np.argmax(w)] * angle
    return axis / n * angle


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def wrap(a: float, period: float) -> float:
    """``a`` wrapped into [-period/2, period/2)."""
    return (a + period / 2.0) % period - period / 2.0


@dataclass(frozen=True)
class TaskGeometry:
    """What an expert needs to know about one task, read from the live robosuite env."""

    obj_pos: Callable[[Any], np.ndarray]  # env -> object centre (world, m)
    obj_yaw: Callable[[Any], float] | None  # env -> yaw (rad) of a box-like object's faces; None: round
    goal: Callable[[Any], np.ndarray] | None  # env -> where the object centre must go; None: just lift
    grasp_dz: float = -0.005  # gripper target relative to the object centre when grasping
    lift_height: float = 0.12  # lift above the grasp point (m)
    carry_z: Callable[[Any], float] | None = None  # absolute carry height of the object centre
    place_tol: float = 0.006  # how close (xy, m) the object must be over the goal before lowering


def _body_pos(env, body: str) -> np.ndarray:
    return np.array(env.sim.data.body_xpos[env.sim.model.body_name2id(body)], dtype=np.float64)


def _body_yaw(env, body: str) -> float:
    r = np.array(env.sim.data.body_xmat[env.sim.model.body_name2id(body)]).reshape(3, 3)
    return float(np.arctan2(r[1, 0], r[0, 0]))


def _geometry(task: str) -> TaskGeometry:
    if task == "Lift":
        return TaskGeometry(lambda e: _body_pos(e, e.cube.root_body), lambda e: _body_yaw(e, e.cube.root_body), None)
    if task == "Stack":
        def goal(e):
            top = _body_pos(e, e.cubeB.root_body)
            return top + [0.0, 0.0, e.cubeA.size[2] + e.cubeB.size[2] + 0.006]
        return TaskGeometry(lambda e: _body_pos(e, e.cubeA.root_body), lambda e: _body_yaw(e, e.cubeA.root_body),
                            goal, carry_z=lambda e: _body_pos(e, e.cubeB.root_body)[2] + 0.10)
    if task.startswith("PickPlace") and task[len("PickPlace"):].lower() in PICK_PLACE_OBJECTS:
        name = task[len("PickPlace"):].lower()

        def bin_goal(e):
            target = np.array(e.target_bin_placements[e.object_to_id[name]], dtype=np.float64)
            return np.array([target[0], target[1], e.bin2_pos[2] + 0.07])
        yaw = None if name == "can" else (lambda e: _body_yaw(e, e.objects[e.object_id].root_body))
        return TaskGeometry(lambda e: _body_pos(e, e.objects[e.object_id].root_body), yaw, bin_goal,
                            grasp_dz=0.0, lift_height=0.18, carry_z=lambda e: e.bin2_pos[2] + 0.17,
                            place_tol=0.05)
    raise ValueError(f"no scripted expert for task {task!r} (experts: Lift, Stack, PickPlaceCan)")


EXPERT_TASKS = ("Lift", "Stack", "PickPlaceCan")
# the can's strategy generalises in code, but grasping milk / bread / cereal needs per-object grasp poses:
# measured 5/6, 5/6 and 1/6 on seeded episodes, so only the can is offered
PICK_PLACE_OBJECTS = ("can",)


def scripted_metadata(action_dim: int) -> PolicyMetadata:
    """What the expert and the random policy declare: no images, no proprio, 1-step chunks of delta_eef."""
    return PolicyMetadata(cameras=(), image_size=None, action_dim=action_dim, proprio_dim=0, action_horizon=1,
                          n_exec=1, with_depth=False, action_space="delta_eef", uses_instruction=False)


class _TorchDraws:
    """``normal`` / ``uniform`` like a numpy Generator's (float64 numpy out), drawn from a ``torch.Generator``."""

    def __init__(self, generator) -> None:
        import torch

        self.torch, self.generator = torch, generator

    def normal(self, loc: float, scale: float, size) -> np.ndarray:
        x = self.torch.randn(size, generator=self.generator, dtype=self.torch.float64).numpy()
        return loc + scale * x

    def uniform(self, low: float, high: float, size) -> np.ndarray:
        x = self.torch.rand(size, generator=self.generator, dtype=self.torch.float64).numpy()
        return low + (high - low) * x


def noise_sources(own: np.random.Generator, seed: int | None, generator: Any, batch: int, who: str) -> list:
    """One noise source per sample for a ``predict_chunk`` call (the protocol's seeding contract): a fresh numpy
    stream from ``seed``; ``generator`` (a ``torch.Generator`` for the batch, or one per sample); else ``own``."""
    if seed is not None and generator is not None:
        raise ValueError(f"{who}.predict_chunk: pass seed or generator, not both")
    if seed is not None:
        return [np.random.default_rng(int(seed))] * batch
    if generator is None:
        return [own] * batch
    import torch

    gens = [generator] * batch if isinstance(generator, torch.Generator) else list(generator)
    if len(gens) != batch or not all(isinstance(g, torch.Generator) for g in gens):
        raise ValueError(f"{who}.predict_chunk: generator must be one torch.Generator or {batch} of them (one per "
                         f"sample), got {len(gens)} objects")
    return [_TorchDraws(g) for g in gens]


def check_chunk_request(who: str, return_future: bool, num_steps: int | None) -> None:
    if return_future:
        raise ValueError(f"{who}.predict_chunk: return_future=True, but a scripted policy predicts no future frames")
    if num_steps is not None:
        raise ValueError(f"{who}.predict_chunk: num_steps={num_steps!r}, but a scripted policy has no denoising "
                         "steps (pass None)")


class ExpertPolicy:
    """Phase-machine expert for ``task``; ``noise``: action noise std on the arm dimensions."""

    needs_observation = False  # privileged: reads the simulator, never the cameras
    conditions_on_text = False  # the task is built in: the instruction is ignored
    metadata = scripted_metadata(7)

    def __init__(self, task: str, noise: float = 0.05, seed: int = 0, gain: float = 1.5):
        self.task, self.noise, self.gain = task, float(noise), float(gain)
        self.geom = _geometry(task)
        self.sim_env = None
        self.reset(seed)

    def attach(self, sim_env) -> None:
        """Privileged access to the :class:`~sawam.sim.env.SimEnv` being controlled."""
        self.sim_env = sim_env

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(0 if seed is None else int(seed))
        self.phase, self.t_phase, self.offset, self.retries = "approach", 0, None, 0
        self.lift_target, self._prev_z = None, np.inf

    def _go(self, phase: str) -> None:
        self.phase, self.t_phase = phase, 0

    def _move(self, eef: np.ndarray, target: np.ndarray, r_cur: np.ndarray, r_des: np.ndarray, grip: float,
              speed: float = 1.0) -> np.ndarray:
        pos = np.clip(self.gain * (target - eef) / POS_SCALE, -speed, speed)
        rot = np.clip(self.gain * rotvec(r_des @ r_cur.T) / ROT_SCALE, -1.0, 1.0)
        return np.concatenate([pos, rot, [grip]])

    def select_action(self, obs: Any = None) -> np.ndarray:
        """The next ``(7,)`` action (noise from the expert's own stream)."""
        return self._step(self.rng)

    def predict_chunk(self, obs: Any = None, *, return_future: bool = False, seed: int | None = None,
                      generator: Any = None, num_steps: int | None = None) -> dict[str, np.ndarray]:
        """``{"actions": 1,1,7}``: the next action as a chunk of one (one simulator: batch 1)."""
        check_chunk_request("ExpertPolicy", return_future, num_steps)
        (noise,) = noise_sources(self.rng, seed, generator, 1, "ExpertPolicy")
        return {"actions": self._step(noise)[None, None]}

    def _step(self, noise) -> np.ndarray:
        """One phase-machine step; ``noise``: where the arm noise is drawn (``.normal(loc, scale, size)``)."""
        if self.sim_env is None:
            raise RuntimeError("ExpertPolicy needs attach(sim_env) before select_action / predict_chunk")
        env, g = self.sim_env.env, self.geom
        o = self.sim_env.raw_obs
        eef = np.asarray(o["robot0_eef_pos"], dtype=np.float64)
        r_cur = quat_xyzw_to_mat(o["robot0_eef_quat"])
        obj = g.obj_pos(env)
        psi = float(np.arctan2(r_cur[1, 0], r_cur[0, 0]))
        if g.obj_yaw is not None and self.phase in ("approach", "descend"):
            psi_des = psi + wrap(g.obj_yaw(env) - psi, np.pi / 2)
        else:
            psi_des = psi
        r_des = rot_z(psi_des) @ R_DOWN
        self.t_phase += 1
        grasp_pt = obj + [0.0, 0.0, g.grasp_dz]
        if self.phase == "approach":
            target = grasp_pt + [0.0, 0.0, 0.08]
            a = self._move(eef, target, r_cur, r_des, -1.0)
            yaw_ok = abs(wrap(psi_des - psi, 2 * np.pi)) < 0.08
            if (np.linalg.norm((target - eef)[:2]) < 0.008 and abs(target[2] - eef[2]) < 0.02 and yaw_ok) \
                    or self.t_phase > 80:
                self._go("descend")
        elif self.phase == "descend":
            a = self._move(eef, grasp_pt, r_cur, r_des, -1.0, speed=0.6)
            if np.linalg.norm(grasp_pt - eef) < 0.008 or self.t_phase > 40:
                self._go("grasp")
        elif self.phase == "grasp":
            a = self._move(eef, grasp_pt, r_cur, r_des, 1.0, speed=0.3)
            if self.t_phase >= 10:
                self.offset = eef - obj
                z = eef[2] + g.lift_height if g.carry_z is None else max(g.carry_z(self.sim_env.env) + self.offset[2],
                                                                         eef[2] + 0.05)
                self.lift_target = np.array([eef[0], eef[1], z])
                self._go("lift")
        else:
            a = self._carry(eef, obj, r_cur, r_des)
        a[:6] += noise.normal(0.0, self.noise, 6) if self.noise > 0 else 0.0
        return np.clip(a, -1.0, 1.0)

    def _carry(self, eef, obj, r_cur, r_des) -> np.ndarray:
        g, env = self.geom, self.sim_env.env
        holding = self.offset is not None and np.linalg.norm(eef - obj - self.offset) < 0.03
        if self.phase in ("lift", "carry", "lower") and not holding:
            self.retries += 1
            self._go("regrasp")
        if self.phase == "regrasp":  # open and rise before trying again
            a = self._move(eef, eef + [0.0, 0.0, 0.05], r_cur, r_des, -1.0)
            if self.t_phase > 8:
                self._go("approach")
            return a
        if self.phase == "lift":
            target = self.lift_target
            if g.goal is not None and (eef[2] > target[2] - 0.02 or self.t_phase > 40):
                self._go("carry")
            return self._move(eef, target, r_cur, r_des, 1.0)
        goal = g.goal(env)
        if self.phase == "carry":
            z = g.carry_z(env) if g.carry_z is not None else goal[2] + 0.08
            target = np.array([goal[0], goal[1], z]) + self.offset
            target[2] = max(target[2], eef[2]) if np.linalg.norm((target - eef)[:2]) > 0.02 else target[2]
            if np.linalg.norm((goal - obj)[:2]) < g.place_tol or self.t_phase > 100:
                self._go("lower")
            return self._move(eef, target, r_cur, r_des, 1.0)
        if self.phase == "lower":
            target = goal + self.offset
            stalled = self.t_phase > 10 and abs(obj[2] - self._prev_z) < 5e-4  # resting on something
            self._prev_z = obj[2]
            if obj[2] - goal[2] < 0.006 or stalled or self.t_phase > 50:
                self._go("release")
            return self._move(eef, target, r_cur, r_des, 1.0, speed=0.5)
        if self.phase == "release":
            if self.t_phase > 8:
                self._go("retreat")
            return self._move(eef, eef, r_cur, r_des, -1.0, speed=0.0)
        # retreat: straight up, open
        return self._move(eef, np.array([eef[0], eef[1], goal[2] + 0.2]), r_cur, r_des, -1.0)


class RandomPolicy:
    """Uniform random actions in [-1, 1]^D (a floor for success rates)."""

    needs_observation = False
    conditions_on_text = False

    def __init__(self, seed: int = 0, action_dim: int = 7):
        self.action_dim = action_dim
        self.metadata = scripted_metadata(action_dim)
        self.reset(seed)

    def reset(self, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(0 if seed is None else int(seed))

    def select_action(self, obs: Any = None) -> np.ndarray:
        """The next ``(D,)`` action."""
        return self.rng.uniform(-1.0, 1.0, self.action_dim)

    def predict_chunk(self, obs: Any = None, *, return_future: bool = False, seed: int | None = None,
                      generator: Any = None, num_steps: int | None = None) -> dict[str, np.ndarray]:
        """``{"actions": B,1,D}``; ``B``: the observation's batch (1 without arrays). Sample ``i`` draws
        ``uniform(-1, 1, (1, D))`` from its source, so one generator per sample reproduces each alone."""
        check_chunk_request("RandomPolicy", return_future, num_steps)
        sources = noise_sources(self.rng, seed, generator, _batch_size(obs), "RandomPolicy")
        return {"actions": np.stack([src.uniform(-1.0, 1.0, (1, self.action_dim)) for src in sources])}


def _batch_size(obs: Any) -> int:
    """``B`` of an observation (``proprio`` first, else the first camera's RGB); 1 when it holds no arrays."""
    if not isinstance(obs, Mapping):
        return 1
    candidates = [obs.get("proprio"), *(obs.get("rgb") or {}).values()]
    for x in candidates:
        shape = getattr(x, "shape", None)
        if shape:
            return int(shape[0])
    return 1


def make_expert(task: str, noise: float = 0.05, seed: int = 0) -> ExpertPolicy:
    return ExpertPolicy(task, noise=noise, seed=seed)
