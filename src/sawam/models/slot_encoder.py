"""Pixels <-> slot latents, one encoder per tokenizer mode, behind one small interface.

The latent sequence (:mod:`sawam.layout`) holds one latent frame per slot. How the image slots' pixels become
those frames is the tokenizer mode (``cfg.tokenizer.mode``), and :func:`slot_encoder` is the one place that
reads it; the policy (training, the inference fast path), the latent cache and the benchmarks' reference path
only call the interface:

    encode_prefix(pixels, n, out, memo)   -> raw B,C,n,h,w    the conditioning prefix, at inference
    encode_sequence(pixels, upto)         -> B,C,upto,h,w     every slot (training, the reference path)
    decode_future(x0, raw)                -> {future image slot: B,3,H,W in [-1,1]}
    cache_kind, cache_row_shape(), cache_steps(batch_size), encode_cache_rows(...), cache_blank()
                                                              what a latent cache stores per step

``pixels`` maps slot names (``rgb/wrist``, ``future_depth/left``) to model inputs ``B,3,H,W`` in [-1,1]; the
blank slot and the vector slots need none (they get the placeholder: a black image, value
``tokenizer.blank_value``).

* :class:`IndependentEncoder` (``"independent"``): every image a 1-frame clip, all of a call's images in one
  VAE batch; the blank and vector slots hold the latent of the placeholder image. A frame's latent depends on
  that frame only, so a latent cache stores frames (``"frame"``) and assembles sequences when read.
* :class:`SequenceEncoder` (``"sequence"``, Cosmos-Policy): one causal pass over ``[blank, slot 1 xk, ...]``
  (``k`` the tokenizer's ``temporal_factor``, 4 for the Wan2.1 VAE; ``Tokenizer.encode_sequence``), vector slots
  fed the placeholder image; encoding a prefix of the slots gives exactly that prefix's latents. A latent depends on every slot before it, so a latent cache stores
  whole samples (``"sample"``). The future frames are decoded as part of the whole sequence (vector slots
  replaced by the prefix's placeholder latent) and the ``temporal_factor`` decoded frames of a slot averaged.

Inference tricks kept here: the conditioning images go through one VAE call; the blank latent is encoded
once per ``memo`` (a dict the caller owns and drops when the device or the tokenizer weights change);
``channels_last`` (None: on CPU only, where oneDNN's convolutions and the VAE's channel RMS norm are faster;
latents agree to ~3e-7) sets the VAE input layout of ``encode_prefix``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, MutableMapping, Sequence
from typing import ClassVar

import torch

from ..config import TOKENIZER_MODES, SAWAMConfig
from ..layout import LatentLayout, Slot
from .tokenizers.base import Tokenizer


class SlotEncoder(ABC):
    """Pixels of the image slots <-> the latent sequence, for one tokenizer mode (module docstring).

    ``tokenizer``: a :class:`~sawam.models.tokenizers.base.Tokenizer` (shared with the policy, never copied; None
    where only shapes are asked, ``cache_row_shape``);
    ``frame_shape``: ``(C, h, w)`` of one latent frame; ``image_size``: ``(H, W)`` of the model inputs.
    """

    cache_kind: ClassVar[str]

    def __init__(self, tokenizer: Tokenizer | None, layout: LatentLayout, *, image_size: tuple[int, int],
                 frame_shape: tuple[int, int, int], blank_value: float) -> None:
        self.tokenizer, self.layout = tokenizer, layout
        self.image_size, self.frame_shape = tuple(image_size), tuple(frame_shape)
        self.blank_value = float(blank_value)
        self.channels_last: bool | None = None  # VAE input layout at inference; None: channels-last on CPU

    # ------------------------------------------------------------------ shared helpers
    def vae_channels_last(self, device: torch.device) -> bool:
        """Whether inference feeds the VAE channels-last input on ``device`` (``channels_last`` resolved)."""
        return device.type == "cpu" if self.channels_last is None else bool(self.channels_last)

    def black(self, device: torch.device, memo: MutableMapping | None = None) -> torch.Tensor:
        """``1,3,H,W``: the placeholder image (constant ``blank_value``), kept in ``memo`` when given."""
        key = ("black", device)
        img = memo.get(key) if memo is not None else None
        if img is None:
            img = torch.full((1, 3, *self.image_size), self.blank_value, device=device)
            if memo is not None:
                memo[key] = img
        return img

    def _frames(self, pixels: Mapping[str, torch.Tensor], slots: Sequence[Slot]) -> list[Slot]:
        """The image slots of ``slots``, each checked to be in ``pixels``."""
        images = [s for s in slots if s.is_image]
        missing = [s.name for s in images if s.name not in pixels]
        if missing:
            raise KeyError(f"pixels have no image slots {missing} (given: {sorted(pixels)}; expected B,3,H,W "
                           "in [-1,1] for every image slot encoded)")
        return images

    def _upto(self, upto: int | None) -> int:
        n = len(self.layout) if upto is None else int(upto)
        if not 1 <= n <= len(self.layout):
            raise ValueError(f"upto must be in [1, {len(self.layout)}] (the layout's slots), got {upto!r}")
        return n

    @staticmethod
    def _batch(pixels: Mapping[str, torch.Tensor]) -> tuple[int, torch.device]:
        if not pixels:
            raise ValueError("pixels is empty: expected B,3,H,W model inputs keyed by slot name")
        first = next(iter(pixels.values()))
        return first.shape[0], first.device

    # ------------------------------------------------------------------ the interface
    @abstractmethod
    def encode_prefix(self, pixels: Mapping[str, torch.Tensor], n: int, out: torch.Tensor | None = None,
                      memo: MutableMapping | None = None) -> torch.Tensor:
        """Raw latents ``B,C,n,h,w`` of slots ``[0, n)`` at inference (vector slots: the placeholder latent).

        ``pixels``: ``B,3,H,W`` of every image slot in the prefix. ``out``: a ``B,C,n,h,w`` tensor (the
        conditioning buffer's prefix) the latents are also written into; the caller may then overwrite its
        vector slots. The returned tensor is what :meth:`decode_future` takes: ``out`` itself where decoding
        never reads it, else a tensor of its own. ``memo``: constants computed once (module docstring)."""

    @abstractmethod
    def encode_sequence(self, pixels: Mapping[str, torch.Tensor], upto: int | None = None, *,
                        channels_last: bool = False) -> torch.Tensor:
        """``B,C,upto,h,w`` latents of slots ``[0, upto)`` (default: all), as training sees them.

        ``pixels``: ``B,3,H,W`` of every image slot there; a slot without pixels (blank, vector slots) gets
        the placeholder, one given for such a slot is used as its frame (except the blank slot in sequence
        mode: always the constant image). ``channels_last``: the VAE input layout where the encoder feeds the
        VAE single images (independent mode)."""

    @abstractmethod
    def decode_future(self, x0: torch.Tensor, raw: torch.Tensor) -> dict[str, torch.Tensor]:
        """``x0: B,C,T,h,w`` (a denoised sequence) and ``raw`` (:meth:`encode_prefix`'s result) -> every future
        image slot's ``B,3,H,W`` in [-1,1], keyed by slot name."""

    @abstractmethod
    def cache_row_shape(self) -> tuple[int, ...]:
        """Shape of what a latent cache stores per time step (:meth:`encode_cache_rows`)."""

    @abstractmethod
    def cache_steps(self, batch_size: int) -> int:
        """Time steps per :meth:`encode_cache_rows` call for about ``batch_size`` images per VAE call."""

    @abstractmethod
    def encode_cache_rows(self, frames: Mapping[str, torch.Tensor], steps: range,
                          future: Sequence[int]) -> torch.Tensor:
        """``N,*cache_row_shape()`` for the ``N`` steps ``steps`` of one episode.

        ``frames``: ``T,3,H,W`` model inputs of every frame of the episode, keyed by the current image slots'
        names; ``future[i]``: the step whose images fill the future slots of sample ``steps[i]``."""

    def cache_blank(self) -> torch.Tensor | None:
        """``C,h,w``: the placeholder latent a ``"frame"`` cache stores (None: the cache needs none)."""
        return None


class IndependentEncoder(SlotEncoder):
    """``tokenizer.mode="independent"``: every image encoded alone as a 1-frame clip (module docstring)."""

    cache_kind = "frame"

    def _vae(self, images: torch.Tensor, channels_last: bool) -> torch.Tensor:
        """``N,3,H,W`` -> ``N,C,h,w`` in one VAE call."""
        if channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        return self.tokenizer.encode_images(images)

    def blank_latent(self, device: torch.device, memo: MutableMapping | None = None) -> torch.Tensor:
        """``1,C,h,w``: the placeholder image's latent at inference. Encoded as a batch of two because the
        VAE's batch-of-one kernels round differently (~3e-7) from the batched ones that encode it next to
        other images everywhere else (training, the full-sequence reference in sawam.perf); keyed by the
        VAE input layout, which changes the rounding too."""
        cl = self.vae_channels_last(device)
        key = ("blank", device, cl)
        lat = memo.get(key) if memo is not None else None
        if lat is None:
            lat = self._vae(torch.full((2, 3, *self.image_size), self.blank_value, device=device), cl)[:1]
            if memo is not None:
                memo[key] = lat
        return lat

    def encode_prefix(self, pixels, n, out=None, memo=None):
        slots = self.layout.slots[:self._upto(n)]
        names = [s.name for s in self._frames(pixels, slots)]
        b, dev = self._batch(pixels)
        lat = self._vae(torch.cat([pixels[name] for name in names]), self.vae_channels_last(dev))
        by_name = dict(zip(names, lat.view(len(names), b, *lat.shape[1:])))
        blank = self.blank_latent(dev, memo)
        if out is None:
            out = lat.new_empty(b, self.frame_shape[0], len(slots), *self.frame_shape[1:])
        for s in slots:
            out[:, :, s.index] = by_name.get(s.name, blank)
        return out

    def encode_sequence(self, pixels, upto=None, *, channels_last=False):
        slots = self.layout.slots[:self._upto(upto)]
        self._frames(pixels, slots)
        b, dev = self._batch(pixels)
        names = [s.name for s in slots if s.name in pixels]
        lead = [self.black(dev)] if len(names) < len(slots) else []  # the placeholder, in the same VAE call
        lat = self._vae(torch.cat(lead + [pixels[name] for name in names]), channels_last)
        blank, rest = lat[:len(lead)], lat[len(lead):].view(len(names), b, *lat.shape[1:])
        by_name = dict(zip(names, rest))
        return torch.stack([by_name[s.name] if s.name in by_name else blank.expand(b, -1, -1, -1)
                            for s in slots], dim=2)

    def decode_future(self, x0, raw):
        slots = self.layout.image_slots(future=True)
        flat = self.tokenizer.decode_images(torch.cat([x0[:, :, s.index] for s in slots]))
        return dict(zip((s.name for s in slots), flat.chunk(len(slots))))

    def cache_row_shape(self):
        return (len(self.layout.image_slots(future=False)), *self.frame_shape)

    def cache_steps(self, batch_size):
        return max(1, int(batch_size) // len(self.layout.image_slots(future=False)))

    def encode_cache_rows(self, frames, steps, future):
        """``N,S,C,h,w``: the latent of each current image slot (layout order) at each step."""
        names = [s.name for s in self._frames(frames, self.layout.image_slots(future=False))]
        chunk = torch.cat([frames[name][steps.start:steps.stop] for name in names]).to(self.tokenizer.device)
        return self.tokenizer.encode_images(chunk).unflatten(0, (len(names), -1)).transpose(0, 1)

    def cache_blank(self):
        """Encoded alone (a batch of one), as the caches built so far hold it."""
        return self.tokenizer.encode_images(self.black(self.tokenizer.device))[0]


class SequenceEncoder(SlotEncoder):
    """``tokenizer.mode="sequence"``: one causal pass over the slots, Cosmos-Policy's (module docstring)."""

    cache_kind = "sample"

    def _clip(self, pixels: Mapping[str, torch.Tensor], slots: Sequence[Slot],
              memo: MutableMapping | None = None) -> torch.Tensor:
        """``B,S,3,H,W``: the frames of ``slots`` (after the blank one), vector slots the placeholder image."""
        self._frames(pixels, slots)
        b, dev = self._batch(pixels)
        black = self.black(dev, memo).expand(b, -1, -1, -1)
        return torch.stack([pixels.get(s.name, black) for s in slots[1:]], dim=1)

    def encode_prefix(self, pixels, n, out=None, memo=None):
        slots = self.layout.slots[:self._upto(n)]
        raw = self.tokenizer.encode_sequence(self._clip(pixels, slots, memo), blank_value=self.blank_value)
        if out is not None:
            out.copy_(raw)
        return raw  # its own tensor: decode_future reads its placeholder latent

    def encode_sequence(self, pixels, upto=None, *, channels_last=False):
        slots = self.layout.slots[:self._upto(upto)]
        return self.tokenizer.encode_sequence(self._clip(pixels, slots), blank_value=self.blank_value)

    def decode_future(self, x0, raw):
        lay, k = self.layout, self.tokenizer.temporal_factor
        placeholder = raw[:, :, lay.index("proprio")]
        seq = torch.stack([placeholder if s.is_vector else x0[:, :, s.index] for s in lay.slots], dim=2)
        video = self.tokenizer.decode_clip(seq)  # B,3,1+k(T-1),H,W; slot i -> frames k(i-1)+1 .. ki
        return {s.name: video[:, :, k * (s.index - 1) + 1: k * s.index + 1].mean(dim=2)
                for s in lay.image_slots(future=True)}

    def cache_row_shape(self):
        c, h, w = self.frame_shape
        return (c, len(self.layout), h, w)

    def cache_steps(self, batch_size):
        clip_frames = 1 + self.tokenizer.temporal_factor * (len(self.layout) - 1)
        return max(1, int(batch_size) // clip_frames)

    def encode_cache_rows(self, frames, steps, future):
        """``N,C,T,h,w``: each sample's whole sequence (:meth:`encode_sequence`)."""
        now, later = torch.as_tensor(list(steps)), torch.as_tensor(list(future))
        current = self._frames(frames, self.layout.image_slots(future=False))
        pixels = {s.name: frames[s.name][now] for s in current}
        for s in self.layout.image_slots(future=True):
            pixels[s.name] = frames[f"{s.kind.value}/{s.camera}"][later]
        return self.encode_sequence(pixels)


ENCODERS: dict[str, type[SlotEncoder]] = dict(zip(TOKENIZER_MODES, (IndependentEncoder, SequenceEncoder), strict=True))


def clips_per_sample(cfg: SAWAMConfig) -> tuple[int, int]:
    """``(clips, frames per clip)`` the tokenizer encodes for one training sample in ``cfg.tokenizer.mode`` (the
    memory planner's encode working set): every image slot a 1-frame clip (``independent``), or one causal clip
    of the blank frame and every slot repeated ``temporal_factor`` times (``sequence``)."""
    mode, layout = cfg.tokenizer.mode, cfg.layout()
    if mode not in ENCODERS:
        raise ValueError(f"tokenizer.mode must be one of {sorted(ENCODERS)}, got {mode!r}")
    if ENCODERS[mode] is SequenceEncoder:
        return 1, 1 + cfg.tokenizer.temporal_factor * len(layout)
    return sum(1 for s in layout.slots if s.is_image), 1


def slot_encoder(cfg: SAWAMConfig, tokenizer: Tokenizer | None, layout: LatentLayout | None = None) -> SlotEncoder:
    """The encoder of ``cfg.tokenizer.mode`` over ``tokenizer`` and ``layout`` (default ``cfg.layout()``): with
    :func:`clips_per_sample`, the only reader of the mode outside the config."""
    mode = cfg.tokenizer.mode
    if mode not in ENCODERS:
        raise ValueError(f"tokenizer.mode must be one of {sorted(ENCODERS)}, got {mode!r}")
    if tokenizer is not None:
        check_tokenizer(cfg, tokenizer)
    return ENCODERS[mode](tokenizer, cfg.layout() if layout is None else layout,
                          image_size=tuple(cfg.policy.image_size),
                          frame_shape=(cfg.tokenizer.latent_channels, *cfg.latent_hw),
                          blank_value=cfg.tokenizer.blank_value)


def check_tokenizer(cfg: SAWAMConfig, tokenizer: Tokenizer) -> None:
    """ValueError unless ``tokenizer`` is the kind ``cfg.tokenizer`` describes, with its latent channels and
    spatial and temporal factors (a tokenizer folder of another kind or size than the config's)."""
    tc = cfg.tokenizer
    want = (tc.kind, tc.latent_channels, tc.spatial_factor, tc.temporal_factor)
    got = (tokenizer.kind, tokenizer.latent_channels, tokenizer.spatial_factor, tokenizer.temporal_factor)
    if got != want:
        raise ValueError(f"the tokenizer is (kind, latent channels, spatial factor, temporal factor) {got}, the "
                         f"config's tokenizer is {want}")


__all__ = ["ENCODERS", "IndependentEncoder", "SequenceEncoder", "SlotEncoder", "check_tokenizer", "clips_per_sample",
           "slot_encoder"]
