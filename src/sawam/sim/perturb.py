"""Sensor perturbations for robustness checks (LIBERO-Plus-style sensor noise), seeded per episode.

    spec = parse_perturbations("depth_holes=0.05,rgb_noise=0.03,camera_pos=0.01")
    p = Perturbation(spec, seed=episode_seed)       # one per episode
    frame = env.observe(scene_hook=p.scene_hook)    # pose jitter / lighting act inside the renderer
    frame = p.apply(frame)                          # pixel noise / depth noise / holes act on the arrays

Keys (all default 0 = off):
    rgb_noise     Gaussian pixel noise, std as a fraction of 255 (RGB only: depth has its own noise)
    depth_noise   depth noise proportional to distance: z' = z * (1 + depth_noise * N(0,1))
    depth_holes   fraction of depth pixels dropped to 0 (a hole), i.i.d. per frame
    camera_pos    camera position jitter, std in metres, drawn once per episode and camera
    camera_rot    camera orientation jitter, std in degrees, drawn once per episode and camera
    light         lighting change: every light's diffuse/ambient scaled by 1 + light * U(-1, 1) and its
                  direction tilted by up to ``light`` * 30 degrees, drawn once per episode

Pose jitter moves the GL camera before drawing, so RGB and depth see the same moved camera (the
reported extrinsics stay the nominal ones, as a policy would believe); lighting changes RGB only.
Nothing here writes to the simulator: the state, the model and the episode's physics are untouched.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

from .env import Frame


@dataclass(frozen=True)
class PerturbationSpec:
    rgb_noise: float = 0.0
    depth_noise: float = 0.0
    depth_holes: float = 0.0
    camera_pos: float = 0.0
    camera_rot: float = 0.0
    light: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and v >= 0):
                raise ValueError(f"perturbation {f.name} must be a number >= 0, got {v!r}")
        if self.depth_holes > 1:
            raise ValueError(f"depth_holes is a fraction in [0, 1], got {self.depth_holes}")

    @property
    def active(self) -> bool:
        return any(getattr(self, f.name) > 0 for f in fields(self))

    def to_dict(self) -> dict[str, float]:
        return {k: v for k, v in asdict(self).items() if v}


def parse_perturbations(text: str | None) -> PerturbationSpec:
    """``"depth_holes=0.05,rgb_noise=0.02"`` -> :class:`PerturbationSpec` (unknown keys are errors)."""
    if not text:
        return PerturbationSpec()
    names = {f.name for f in fields(PerturbationSpec)}
    kwargs = {}
    for part in text.split(","):
        key, sep, value = part.strip().partition("=")
        if not sep or key not in names:
            raise ValueError(f"bad perturbation {part!r}: expected key=value with key in {sorted(names)}")
        kwargs[key] = float(value)
    return PerturbationSpec(**kwargs)


def _small_rotation(rng: np.random.Generator, std_rad: float) -> np.ndarray:
    v = rng.normal(0.0, std_rad, 3)
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * kx @ kx


class Perturbation:
    """The perturbations of one episode; every draw comes from ``seed`` in a fixed order."""

    def __init__(self, spec: PerturbationSpec, seed: int) -> None:
        self.spec = spec
        self.seed = int(seed)
        self._pixel_rng = np.random.default_rng([self.seed, 1])
        self._pose: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        light_rng = np.random.default_rng([self.seed, 3])
        self._light_scale = 1.0 + spec.light * light_rng.uniform(-1.0, 1.0)
        self._light_rot = _small_rotation(light_rng, np.deg2rad(30.0) * spec.light / np.sqrt(3))

    def _camera_offset(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        if camera not in self._pose:
            # one stream per camera name, so the offsets do not depend on the order cameras are drawn
            rng = np.random.default_rng([self.seed, 2, *camera.encode()])
            self._pose[camera] = (rng.normal(0.0, self.spec.camera_pos, 3),
                                  _small_rotation(rng, np.deg2rad(self.spec.camera_rot)))
        return self._pose[camera]

    def scene_hook(self, scene, camera: str) -> None:
        """Edit the GL scene of ``camera`` (pose jitter, lighting); only the render scene changes."""
        s = self.spec
        if s.camera_pos > 0 or s.camera_rot > 0:
            dpos, rot = self._camera_offset(camera)
            for glcam in scene.camera:
                glcam.pos[:] = np.asarray(glcam.pos) + dpos
                glcam.forward[:] = rot @ np.asarray(glcam.forward)
                glcam.up[:] = rot @ np.asarray(glcam.up)
        if s.light > 0:
            for i in range(scene.nlight):
                light = scene.lights[i]
                light.diffuse[:] = np.clip(np.asarray(light.diffuse) * self._light_scale, 0.0, 1.0)
                light.ambient[:] = np.clip(np.asarray(light.ambient) * self._light_scale, 0.0, 1.0)
                light.dir[:] = self._light_rot @ np.asarray(light.dir)

    @property
    def needs_scene_hook(self) -> bool:
        s = self.spec
        return s.camera_pos > 0 or s.camera_rot > 0 or s.light > 0

    def apply(self, frame: Frame) -> Frame:
        """A new :class:`Frame` with pixel noise, depth noise and holes applied (the input is not modified)."""
        s, rng = self.spec, self._pixel_rng
        rgb, depth = dict(frame.rgb), dict(frame.depth)
        for cam in sorted(frame.rgb):
            if s.rgb_noise > 0:
                noisy = rgb[cam].astype(np.float32) + rng.normal(0.0, 255.0 * s.rgb_noise, rgb[cam].shape)
                rgb[cam] = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
            d = depth[cam]
            if s.depth_noise > 0:
                d = (d * (1.0 + s.depth_noise * rng.standard_normal(d.shape))).astype(np.float32)
                d = np.maximum(d, 0.0)
            if s.depth_holes > 0:
                d = np.where(rng.random(d.shape) < s.depth_holes, np.float32(0.0), d).astype(np.float32)
            depth[cam] = d
        return Frame(rgb, depth, frame.extrinsics, frame.proprio, frame.state,
                     {**frame.meta, "perturbations": s.to_dict()}, masks=frame.masks)
