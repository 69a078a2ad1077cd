"""Input and output transforms of a policy, shared by training, the latent cache, inference and serving.

Each transform is a small typed callable ``t(x, *, device=None) -> y`` (:class:`Transform`; ``device``: where
the tensors it makes go, None: where they are) and :class:`Compose` chains them in order. The policy builds its
own once (``SAWAMPolicy.input_transform``, ``.output_transform``: :class:`PolicyInputs`, :class:`PolicyOutputs`)
and every path that turns an observation into model inputs, or model outputs into dataset units, goes through
them, so the conversions are written once:

    ImageInputs          Observation | batch -> {slot name: B,3,H,W float32 in [-1,1]} (RGB: ``rgb_to_model``;
                         depth: the codec, after ``resize_depth``; optionally a view such as the centre crop first)
    NormalizeProprio     B,P dataset units -> B,P in [-1,1]          (inverse: UnnormalizeProprio)
    UnnormalizeActions   B,H,D in [-1,1] -> B,H,D dataset units      (inverse: NormalizeActions, training targets)
    Waypoints            ...,8 waypoints -> renormalised, sign-canonical quaternions (the serving layer's function)

Only foundations are imported (below the models and the policy): the crop view (``sawam.data.augment``) and the
waypoint canonicalisation (``sawam.serve.keystep``) sit in higher layers, so whoever builds these transforms passes
those functions in.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from .depth import DepthCodec
from .images import as_tensor, resize_depth, rgb_to_model
from .layout import LatentLayout, SlotKind
from .normalize import Normalization
from .observation import Observation, channels_first, validate_images
from .protocols import PolicyMetadata

Device = torch.device | str | None
View = Callable[[torch.Tensor, tuple[int, int]], torch.Tensor]  # (image, out size) -> image at out size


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
def _float(x: Any, what: str, device: Device) -> torch.Tensor:
    v = as_tensor(x, what)
    return v.to(torch.float32) if device is None else v.to(device, torch.float32)


@dataclass(frozen=True)
class NormalizeProprio:
    """``B,P`` proprio in dataset units (numpy or torch) -> ``B,P`` float32 in [-1,1] (``norm.proprio``)."""

    norm: Normalization

    def __call__(self, x: Any, *, device: Device = None) -> torch.Tensor:
        return self.norm.proprio.normalize(_float(x, "proprio", device))

    @property
    def inverse(self) -> "UnnormalizeProprio":
        return UnnormalizeProprio(self.norm)


@dataclass(frozen=True)
class UnnormalizeProprio:
    """``B,P`` in [-1,1] -> dataset units (a predicted future proprio)."""

    norm: Normalization

    def __call__(self, x: Any, *, device: Device = None) -> torch.Tensor:
        return self.norm.proprio.unnormalize(_float(x, "proprio", device))

    @property
    def inverse(self) -> NormalizeProprio:
        return NormalizeProprio(self.norm)


@dataclass(frozen=True)
class UnnormalizeActions:
    """``B,H,D`` actions in [-1,1] (the model's) -> dataset units (``norm.action``)."""

    norm: Normalization

    def __call__(self, x: Any, *, device: Device = None) -> torch.Tensor:
        return self.norm.action.unnormalize(_float(x, "actions", device))

    @property
    def inverse(self) -> "NormalizeActions":
        return NormalizeActions(self.norm)


@dataclass(frozen=True)
class NormalizeActions:
    """``B,H,D`` actions in dataset units -> [-1,1]: the training targets."""

    norm: Normalization

    def __call__(self, x: Any, *, device: Device = None) -> torch.Tensor:
        return self.norm.action.normalize(_float(x, "actions", device))

    @property
    def inverse(self) -> UnnormalizeActions:
        return UnnormalizeActions(self.norm)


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
    ``codec.encode`` after :func:`~sawam.images.resize_depth`. ``crop``: a view applied to each image first
    (``crop(x, image_size)``, e.g. ``sawam.data.augment.center_crop``, the test-time view of a policy trained
    with augmentation); depth then goes to the codec as the view returns it. ``meta``: the policy's metadata,
    against which a mapping that is no :class:`~sawam.observation.Observation` (a training batch) is checked
    (:func:`~sawam.observation.validate_images`, other image sizes resized); an Observation of the current
    images is read as it is (checked where it was built).
    """

    layout: LatentLayout
    image_size: tuple[int, int]
    codec: DepthCodec | None = None
    crop: View | None = None
    future: bool = False
    meta: PolicyMetadata | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        depth = [s.name for s in self.layout.image_slots(self.future) if s.kind is SlotKind.DEPTH]
        if depth and self.codec is None:
            raise ValueError(f"ImageInputs: depth slots {depth} need a depth codec (codec=None)")

    def with_view(self, *, crop: View | None = None, future: bool | None = None) -> "ImageInputs":
        """The same conversions with another view and/or the other (current / future) image slots."""
        return replace(self, crop=crop, future=self.future if future is None else future)

    def rgb(self, x: torch.Tensor) -> torch.Tensor:
        """``B,3,H,W`` uint8 (on the device it is to be converted on) -> ``B,3,h,w`` float32 in [-1,1]."""
        return rgb_to_model(self.crop(x, self.image_size) if self.crop is not None else x, self.image_size)

    def depth(self, x: torch.Tensor, camera: str) -> torch.Tensor:
        """``B,H,W`` float32 metres of ``camera`` -> ``B,3,h,w`` float32 in [-1,1] (the codec's image)."""
        x = self.crop(x, self.image_size) if self.crop is not None else resize_depth(x, self.image_size)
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
    """A policy's input side: its current images (as given, or through its crop view: ``cropped``), a training
    batch's future images, its proprio normalisation and its training targets' action normalisation."""

    images: ImageInputs
    cropped: ImageInputs
    future_images: ImageInputs
    proprio: NormalizeProprio
    actions: NormalizeActions

    @classmethod
    def build(cls, layout: LatentLayout, meta: PolicyMetadata, norm: Normalization, codec: DepthCodec | None,
              crop: View) -> "PolicyInputs":
        """``crop``: the view of ``pixels(crop=True)`` (the policy passes ``sawam.data.augment.center_crop``)."""
        images = ImageInputs(layout, meta.image_size, codec, meta=meta)
        return cls(images, images.with_view(crop=crop), images.with_view(future=True), NormalizeProprio(norm),
                   UnnormalizeActions(norm).inverse)

    def pixels(self, obs: Mapping[str, Any], *, crop: bool = False, future: bool = False,
               device: Device = None) -> dict[str, torch.Tensor]:
        """:class:`ImageInputs` of ``obs``: its current or ``future`` images, through the crop view or not."""
        if crop and future:
            images = self.future_images.with_view(crop=self.cropped.crop, future=True)
        else:
            images = self.future_images if future else self.cropped if crop else self.images
        return images(obs, device=device)


@dataclass(frozen=True)
class PolicyOutputs:
    """A policy's output side: its denoised actions and future proprio back to dataset units."""

    actions: UnnormalizeActions
    future_proprio: UnnormalizeProprio

    @classmethod
    def build(cls, norm: Normalization) -> "PolicyOutputs":
        return cls(UnnormalizeActions(norm), NormalizeProprio(norm).inverse)


__all__ = ["Compose", "ImageInputs", "NormalizeActions", "NormalizeProprio", "PolicyInputs", "PolicyOutputs",
           "Transform", "UnnormalizeActions", "UnnormalizeProprio", "View", "Waypoints"]
