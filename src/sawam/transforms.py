"""Input and output transforms of a policy, shared by training, the latent cache, inference and serving.

Each transform is a small typed callable ``t(x, *, device=None) -> y`` (:class:`Transform`; ``device``: where
the tensors it makes go, None: where they are) and :class:`Compose` chains them in order. The policy builds its
own once (``SAWAMPolicy.input_transform``, ``.output_transform``: :class:`PolicyInputs`, :class:`PolicyOutputs`)
and every path that turns an observation into model inputs, or model outputs into dataset units, goes through
them, so the conversions are written once:

    ImageInputs          Observation | batch -> {slot name: B,3,H,W float32 in [-1,1]} (RGB: ``rgb_to_model``;
                         depth: the codec, after ``resize_depth``; optionally the test-time centre crop first,
                         ``sawam.images.center_crop``)
    Normalize            ...,D dataset units <-> [-1,1] by the policy's ``Normalization`` of the actions or the
                         proprio (``unnormalize``: the other way; ``.inverse``: the opposite transform)
    Waypoints            ...,8 waypoints -> renormalised, sign-canonical quaternions (the serving layer's function)

Only foundations are imported (below the models and the policy): the waypoint canonicalisation
(``sawam.serve.keystep``) sits in a higher layer, so whoever builds :class:`Waypoints` passes that function in.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import torch

from .depth import DepthCodec
from .devices import check_finite
from .images import as_tensor, center_crop, resize_depth, rgb_to_model
from .layout import LatentLayout, SlotKind
from .normalize import MinMaxNormalizer, Normalization
from .observation import Observation, channels_first, validate_images
from .protocols import PolicyMetadata

Device = torch.device | str | None
Stats = Literal["action", "proprio"]  # which normaliser of a Normalization


@runtime_checkable
class Transform(Protocol):
    def __call__(self, x: Any, *, device: Device = None) -> Any: ...


def _to(x: torch.Tensor, device: Device) -> torch.Tensor:
    return x if device is None else x.to(device)


@dataclass(frozen=True, init=False)
class Compose:
    """The transforms in order: ``Compose([f, g])(x) == g(f(x))``; ``inverse`` undoes them in reverse order
    (every transform must have an ``inverse``)."""

    transforms: tuple[Transform, ...]

    def __init__(self, transforms: Sequence[Transform]) -> None:
        object.__setattr__(self, "transforms", tuple(transforms))

    def __call__(self, x: Any, *, device: Device = None) -> Any:
        for t in self.transforms:
            x = t(x, device=device)
        return x

    @property
    def inverse(self) -> "Compose":
        missing = [type(t).__name__ for t in self.transforms if not hasattr(t, "inverse")]
        if missing:
            raise TypeError(f"Compose.inverse: {missing} have no inverse")
        return Compose([t.inverse for t in reversed(self.transforms)])


# ------------------------------------------------------------------------------------------ vectors
def _float(x: Any, what: str, device: Device, check: bool = False) -> torch.Tensor:
    """``x`` as float32 on ``device``; ``check``: finite, checked before the move (no device sync for CPU input)."""
    v = as_tensor(x, what).to(torch.float32)
    if check:
        check_finite(v, what)
    return _to(v, device)


@dataclass(frozen=True)
class Normalize:
    """``...,D`` vectors (numpy or torch) -> float32 torch, through ``norm``'s normaliser of ``which``:
    dataset units -> [-1,1] (:meth:`~sawam.normalize.MinMaxNormalizer.normalize`), or with ``unnormalize``
    [-1,1] -> dataset units. Proprio ``B,P`` in (``Normalize(norm, "proprio")``), actions ``B,H,D`` out
    (``Normalize(norm, "action", unnormalize=True)``); ``inverse`` is the other direction (training targets,
    a predicted future proprio)."""

    norm: Normalization
    which: Stats
    unnormalize: bool = False

    def __post_init__(self) -> None:
        if self.which not in ("action", "proprio"):
            raise ValueError(f"Normalize: which must be 'action' or 'proprio', got {self.which!r}")

    @property
    def normalizer(self) -> MinMaxNormalizer:
        return self.norm.action if self.which == "action" else self.norm.proprio

    def __call__(self, x: Any, *, device: Device = None) -> torch.Tensor:
        v = _float(x, self.which, device, check=not self.unnormalize)
        return self.normalizer.unnormalize(v) if self.unnormalize else self.normalizer.normalize(v)

    @property
    def inverse(self) -> "Normalize":
        return replace(self, unnormalize=not self.unnormalize)


@dataclass(frozen=True)
class Waypoints:
    """``...,8`` key-step waypoints (x, y, z, qx, qy, qz, qw, gripper) in dataset units -> the same with
    quaternions renormalised and sign-canonicalised by ``postprocess`` (the serving layer's
    ``sawam.serve.keystep.postprocess_waypoints``, numpy in numpy out, torch in torch out). ``device`` is
    not used: the waypoints stay where they are."""

    postprocess: Callable[[Any], Any]

    def __call__(self, x: Any, *, device: Device = None) -> Any:
        return self.postprocess(x)


# ------------------------------------------------------------------------------------------ images
@dataclass(frozen=True)
class ImageInputs:
    """Observation -> image slots' model inputs ``{slot name: B,3,h,w float32 in [-1,1]}``, ``(h, w) =
    image_size``, for the current (or, ``future``, a training batch's future) image slots of ``layout``.

    RGB ``B,H,W,3`` / ``B,3,H,W`` uint8 -> :func:`~sawam.images.rgb_to_model`; depth ``B,H,W`` metres ->
    ``codec.encode`` after :func:`~sawam.images.resize_depth`. ``crop``: each image first goes through
    :func:`~sawam.images.center_crop` to ``image_size`` (the test-time view of a policy trained with
    augmentation); depth then goes to the codec as the crop returns it. ``meta``: the policy's metadata,
    against which a mapping that is no :class:`~sawam.observation.Observation` (a training batch) is checked
    (:func:`~sawam.observation.validate_images`, other image sizes resized); an Observation of the current
    images is read as it is (checked where it was built).
    """

    layout: LatentLayout
    image_size: tuple[int, int]
    codec: DepthCodec | None = None
    crop: bool = False
    future: bool = False
    meta: PolicyMetadata | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        depth = [s.name for s in self.layout.image_slots(self.future) if s.kind is SlotKind.DEPTH]
        if depth and self.codec is None:
            raise ValueError(f"ImageInputs: depth slots {depth} need a depth codec (codec=None)")

    def with_view(self, *, crop: bool | None = None, future: bool | None = None) -> "ImageInputs":
        """The same conversions with / without the crop and/or of the other (current / future) image slots
        (None: as this one)."""
        return replace(self, crop=self.crop if crop is None else crop, future=self.future if future is None else future)

    def rgb(self, x: torch.Tensor) -> torch.Tensor:
        """``B,3,H,W`` uint8 (on the device it is to be converted on) -> ``B,3,h,w`` float32 in [-1,1]."""
        return rgb_to_model(center_crop(x, self.image_size) if self.crop else x, self.image_size)

    def depth(self, x: torch.Tensor, camera: str) -> torch.Tensor:
        """``B,H,W`` float32 metres of ``camera`` -> ``B,3,h,w`` float32 in [-1,1] (the codec's image)."""
        x = center_crop(x, self.image_size) if self.crop else resize_depth(x, self.image_size)
        return self.codec.encode(x, camera)

    def __call__(self, obs: Mapping[str, Any], *, device: Device = None) -> dict[str, torch.Tensor]:
        if isinstance(obs, Observation) and not self.future:
            obs_rgb, obs_depth = obs.rgb, obs.depth
        else:
            obs_rgb, obs_depth, _ = validate_images(obs, meta=self.meta, resize=True, future=self.future)
        out = {}
        for slot in self.layout.image_slots(self.future):
            cam = slot.camera
            if slot.kind is SlotKind.RGB:
                x = channels_first(obs_rgb[cam])  # B,3,H,W uint8 with the strides it was given in
                out[slot.name] = self.rgb(_to(torch.from_numpy(x) if isinstance(x, np.ndarray) else x, device))
            else:
                x = _to(as_tensor(obs_depth[cam], f"depth/{cam}"), device).to(torch.float32)
                out[slot.name] = self.depth(x, cam)
        return out


# ------------------------------------------------------------------------------------------ a policy's
@dataclass(frozen=True)
class PolicyInputs:
    """A policy's input side: its current images (as given, or through the centre crop: ``cropped``), a training
    batch's future images (likewise: ``future_cropped``), its proprio normalisation and its training targets'
    action normalisation."""

    images: ImageInputs
    cropped: ImageInputs
    future_images: ImageInputs
    future_cropped: ImageInputs
    proprio: Normalize
    actions: Normalize

    @classmethod
    def build(cls, layout: LatentLayout, meta: PolicyMetadata, norm: Normalization,
              codec: DepthCodec | None) -> "PolicyInputs":
        images = ImageInputs(layout, meta.image_size, codec, meta=meta)
        future = images.with_view(future=True)
        return cls(images, images.with_view(crop=True), future, future.with_view(crop=True),
                   Normalize(norm, "proprio"), Normalize(norm, "action"))

    def pixels(self, obs: Mapping[str, Any], *, crop: bool = False, future: bool = False,
               device: Device = None) -> dict[str, torch.Tensor]:
        """:class:`ImageInputs` of ``obs``: its current or ``future`` images, through the centre crop or not."""
        if future:
            images = self.future_cropped if crop else self.future_images
        else:
            images = self.cropped if crop else self.images
        return images(obs, device=device)


@dataclass(frozen=True)
class PolicyOutputs:
    """A policy's output side: its denoised actions and future proprio back to dataset units."""

    actions: Normalize
    future_proprio: Normalize

    @classmethod
    def build(cls, norm: Normalization) -> "PolicyOutputs":
        return cls(Normalize(norm, "action", unnormalize=True), Normalize(norm, "proprio", unnormalize=True))


__all__ = ["Compose", "ImageInputs", "Normalize", "PolicyInputs", "PolicyOutputs", "Stats", "Transform", "Waypoints"]
