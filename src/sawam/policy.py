"""SAWAMPolicy: RGB-D observation -> action chunk (+ optional future RGB, depth, value).

One object for training (``compute_loss``) and inference (``predict_chunk``, ``select_action``),
so normalisation, depth codec, latent layout and tokenizer are applied identically in both.
Shape contracts of observations and batches are in :mod:`sawam.batch`.

Saved as a folder (``save_pretrained``), safetensors + JSON only::

    config.json  model.safetensors  normalization.json  depth_codec.json  tokenizer/  [text_embeddings.safetensors]

Inference (``predict_chunk``) encodes only the conditioning prefix of the latent sequence (the current
images; in ``sequence`` tokenizer mode only the causal prefix), decodes the future frames only when asked,
and keeps its per-policy constants (condition mask, schedules, blank latent, instruction embeddings,
the conditioning buffer) in an :class:`_InferenceBuffers` built on first use and dropped whenever the
policy moves, changes dtype or loads weights. Optional: ``set_inference_dtype(torch.bfloat16)`` (autocast
of the DiT) and ``compile()`` (``torch.compile`` in place). Measurements: BENCHMARKS.md.
"""
from __future__ import annotations

import contextlib
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from . import batch as K
from .compiling import enable_cache as enable_compile_cache
from .config import SAWAMConfig
from .depth import DepthCodec
from .diffusion import karras_sigmas, sample_2ab, sample_training_sigma, weighted_x0_loss
from .images import as_tensor, model_to_rgb
from .io import atomic_dir, read_json, read_safetensors, write_json, write_safetensors
from .layout import SlotKind, tile
from .models.slot_encoder import slot_encoder
from .models.text import CACHE_ONLY_KINDS, CachedEmbeddingsOnly
from .models.text_cache import InstructionEmbedder, TextEmbeddingCache
from .normalize import Normalization
from .observation import Observation
from .protocols import PolicyMetadata
from .transforms import PolicyInputs, PolicyOutputs

FORMAT_VERSION = 1


class SAWAMPolicy(nn.Module):
    needs_observation = True  # sawam.protocols.Policy: it reads the cameras, proprio and instruction

    def __init__(self, cfg: SAWAMConfig, tokenizer, denoiser, normalization: Normalization,
                 codec: DepthCodec | None = None, text: InstructionEmbedder | None = None) -> None:
        super().__init__()
        self.cfg = cfg.validate()
        self.layout = cfg.layout()
        self.tokenizer = tokenizer
        self.denoiser = denoiser
        normalization.check_dims(cfg.policy.action_dim, cfg.policy.proprio_dim)
        self._normalization = normalization
        if cfg.policy.with_depth:
            if codec is None:
                raise ValueError("this policy uses depth: fit a DepthCodec on the training depth and pass it")
            missing = [c for c in cfg.policy.cameras if c not in codec.bounds]
            if missing:
                raise ValueError(f"the depth codec has no bounds for cameras {missing} (it has {list(codec.bounds)})")
            if codec.mode != cfg.policy.depth_mode:
                raise ValueError(f"depth codec mode {codec.mode!r} differs from the config's {cfg.policy.depth_mode!r}")
        self._codec = codec
        self._build_transforms()
        self.text = text or instruction_embedder(cfg.text)  # T5: cached embeddings only
        self._queue: torch.Tensor | None = None
        self._generator_seed = cfg.seed
        self._generator: torch.Generator | None = None
        self._inference: _InferenceBuffers | None = None  # built by predict_chunk; never saved
        self._inference_dtype: torch.dtype = torch.float32
        self.encoder = slot_encoder(self.cfg, tokenizer, self.layout)  # pixels <-> slot latents (tokenizer mode)

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, cfg: SAWAMConfig, normalization: Normalization | None = None,
              codec: DepthCodec | None = None, text_embeddings: str | Path | None = None) -> "SAWAMPolicy":
        """A policy with the tokenizer of ``cfg.tokenizer`` and the DiT of ``cfg.dit_weights`` (or a seeded
        random one). A part with the published architecture needs its published weights unless
        ``cfg.from_scratch`` (:meth:`SAWAMConfig.require_pretrained`). ``text_embeddings``: a
        ``text_embeddings.safetensors`` (``sawam cache``) to take instruction embeddings from
        (:func:`instruction_embedder`)."""
        from .models.denoiser import Denoiser
        from .models.tokenizer import build_tokenizer

        cfg = cfg.validate().require_pretrained()
        dit = _initial_dit(cfg)
        norm = normalization or Normalization.identity(cfg.policy.action_dim, cfg.policy.proprio_dim)
        return cls(cfg, build_tokenizer(cfg.tokenizer), Denoiser(dit, cfg.diffusion), norm, codec,
                   instruction_embedder(cfg.text, text_embeddings))

    def use_text_embeddings(self, path: str | Path | None, require: Sequence[str] = ()) -> "SAWAMPolicy":
        """Take instruction embeddings from ``path`` (a ``sawam cache`` text_embeddings.safetensors) from now
        on, replacing the ones held (``None`` keeps them; see :func:`instruction_embedder`), then make sure
        every instruction in ``require`` is there: a cache-only encoder (T5) raises
        ``MissingTextEmbeddingError`` naming the missing ones, a light one encodes them now. With a
        cache-only encoder, no ``path`` and nothing held, this refuses at once (training would fail at
        its first batch)."""
        if path is not None:
            self.text = instruction_embedder(self.cfg.text, path)
            self.clear_inference_cache()
        elif self.cfg.text.kind in CACHE_ONLY_KINDS and not len(self.text.cache):
            raise ValueError(
                f"text.kind={self.cfg.text.kind!r}: instruction embeddings come from a text-embedding cache, and "
                "none was given: run `sawam cache --preset ... --data DATA --out DIR` (it loads the encoder once "
                "and writes DIR/text_embeddings.safetensors), then train with --latent-cache DIR or "
                "--text-cache DIR/text_embeddings.safetensors")
        self.text.cache.precompute(list(require))
        return self

    @property
    def device(self) -> torch.device:
        return next(self.denoiser.parameters()).device

    @property
    def metadata(self) -> PolicyMetadata:
        """:class:`~sawam.protocols.PolicyMetadata` of ``cfg.policy`` (the instruction always conditions it)."""
        pc = self.cfg.policy
        return PolicyMetadata(cameras=tuple(pc.cameras), image_size=tuple(pc.image_size), action_dim=pc.action_dim,
                              proprio_dim=pc.proprio_dim, action_horizon=pc.action_horizon, n_exec=pc.n_exec,
                              with_depth=pc.with_depth, action_space=pc.action_space, uses_instruction=True)

    @property
    def latent_frame_shape(self) -> tuple[int, int, int]:
        """``C,h,w`` of one latent frame (VAE channels, latent height and width)."""
        return self._frame_shape()

    # ------------------------------------------------------------------ transforms
    @property
    def normalization(self) -> Normalization:
        return self._normalization

    @normalization.setter
    def normalization(self, value: Normalization) -> None:
        value.check_dims(self.cfg.policy.action_dim, self.cfg.policy.proprio_dim)
        self._normalization = value
        self._build_transforms()

    @property
    def codec(self) -> DepthCodec | None:
        return self._codec

    @codec.setter
    def codec(self, value: DepthCodec | None) -> None:
        self._codec = value
        self._build_transforms()

    def _build_transforms(self) -> None:
        """``input_transform`` / ``output_transform`` (:mod:`sawam.transforms`) of the current normalisation and
        depth codec; rebuilt whenever either is assigned."""
        from .data.augment import center_crop

        self.input_transform = PolicyInputs.build(self.layout, self.metadata, self._normalization, self._codec,
                                                  center_crop)
        self.output_transform = PolicyOutputs.build(self._normalization)

    # ------------------------------------------------------------------ observation -> pixels
    def _pixels(self, obs: Mapping[str, Any], future: bool, crop: bool = False) -> dict[str, torch.Tensor]:
        """Image slots' model inputs ``B,3,H,W`` in [-1,1], keyed by slot name, on the policy's device
        (``input_transform.pixels``: :class:`~sawam.transforms.ImageInputs`).

        ``obs``: an :class:`~sawam.observation.Observation` (checked: read as it is) or a training batch
        (:mod:`sawam.batch` keys; its current or ``future`` images are checked by
        :func:`~sawam.observation.validate_images`). ``crop``: the test-time view of a policy trained with
        augmentation (the centred 90%-area crop, resized to the model's size), so a raw camera image is seen as
        the training crops were.
        """
        return self.input_transform.pixels(obs, crop=crop, future=future, device=self.device)

    def _vector(self, obs: Mapping[str, Any], key: str, size: int, batch: int) -> torch.Tensor:
        """``B,size`` float32 on the device: an Observation's proprio (checked already), or a batch's vector."""
        if isinstance(obs, Observation) and key == K.PROPRIO:
            v = as_tensor(obs.proprio, key).to(self.device, torch.float32)
            if v.shape != (batch, size):
                raise ValueError(f"{key}: expected shape ({batch}, {size}), got {tuple(v.shape)}")
            return v
        if key not in obs:
            raise KeyError(f"observation has no {key!r} (expected B,{size})")
        v = as_tensor(obs[key], key).to(self.device, torch.float32)
        if v.shape != (batch, size):
            raise ValueError(f"{key}: expected shape ({batch}, {size}), got {tuple(v.shape)}")
        if not torch.isfinite(v).all():
            raise ValueError(f"{key}: contains NaN or inf")
        return v

    def _instructions(self, obs: Mapping[str, Any], batch: int) -> list[str]:
        if isinstance(obs, Observation):
            return list(obs.instruction)
        text = obs.get(K.INSTRUCTION)
        texts = [text] * batch if isinstance(text, str) else list(text or [])
        if len(texts) != batch or not all(isinstance(t, str) for t in texts):
            raise ValueError(f"{K.INSTRUCTION!r}: expected {batch} strings (or one string), got {text!r}")
        return texts

    # ------------------------------------------------------------------ pixels -> latents
    def _encode(self, pixels: Mapping[str, torch.Tensor], upto: int) -> torch.Tensor:
        """Raw latents ``B,C,upto,h,w`` of slots ``[0, upto)``; vector slots hold placeholders."""
        return self.encoder.encode_sequence(pixels, upto)

    @torch.no_grad()
    def encode_latents(self, batch: Mapping[str, Any]) -> torch.Tensor:
        """``B,C,T,h,w`` tokenizer latents of every slot of a training batch (current and future images);
        vector slots hold placeholders. What a latent cache stores and ``batch["latents"]`` carries."""
        pix = {**self._pixels(batch, future=False), **self._pixels(batch, future=True)}
        return self._encode(pix, len(self.layout))

    def _frame_shape(self) -> tuple[int, int, int]:
        h, w = self.cfg.latent_hw
        return (self.cfg.tokenizer.vae.z_dim, h, w)

    def pack_sequence(self, latents: torch.Tensor, vectors: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Full ``B,C,T,h,w`` from raw latents (first slots) and normalised vectors; rest zero."""
        parts = {s.name: latents[:, :, s.index] for s in self.layout.slots[: latents.shape[2]] if not s.is_vector}
        parts.update(vectors)
        zero = torch.zeros(1, *self._frame_shape(), device=latents.device)
        return self.layout.pack(parts, self._frame_shape(), fill={s.name: zero for s in self.layout.slots})

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: Mapping[str, Any], generator: torch.Generator | None = None,
                     sample_seeds: Sequence[int] | None = None, denoiser: nn.Module | None = None
                     ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Weighted x0 loss of one training batch (keys in :mod:`sawam.batch`; pixels or ``latents``).

        Noise levels and noise come from ``generator``, or, with ``sample_seeds`` (one int per sample),
        from a generator per sample: then a sample's loss term does not depend on which batch or rank
        it lands in (what makes data-parallel training reproduce single-process training).
        ``denoiser``: the module to run instead of ``self.denoiser`` (its DDP/FSDP-wrapped self).
        The metrics (``loss``, ``action_l1_norm``, ``sigma_mean``) are detached 0-d tensors on the device,
        so a training step never waits for the device; read them (``float``) only when logging.
        """
        pc, lay = self.cfg.policy, self.layout
        if K.LATENTS in batch:
            latents = as_tensor(batch[K.LATENTS], K.LATENTS).to(self.device, torch.float32)
            b = latents.shape[0]
            want = (b, *self._frame_shape()[:1], len(lay), *self._frame_shape()[1:])
            if tuple(latents.shape) != want:
                raise ValueError(f"{K.LATENTS}: expected {want} (B,C,T,h,w), got {tuple(latents.shape)}")
        else:
            latents = self.encode_latents(batch)
            b = latents.shape[0]
        actions = as_tensor(batch[K.ACTIONS], K.ACTIONS).to(self.device, torch.float32)
        if actions.shape != (b, pc.action_horizon, pc.action_dim):
            raise ValueError(f"{K.ACTIONS}: expected ({b}, {pc.action_horizon}, {pc.action_dim}), got {tuple(actions.shape)}")
        inputs = self.input_transform
        vectors = {"proprio": inputs.proprio(self._vector(batch, K.PROPRIO, pc.proprio_dim, b)),
                   "future_proprio": inputs.proprio(self._vector(batch, K.FUTURE_PROPRIO, pc.proprio_dim, b)),
                   "action": inputs.actions(actions)}
        if pc.with_value:
            if K.VALUE not in batch:
                raise KeyError(f"batch has no {K.VALUE!r} (expected B values in [-1,1])")
            value = as_tensor(batch[K.VALUE], K.VALUE).reshape(-1, 1)
            vectors["value"] = self._vector({K.VALUE: value}, K.VALUE, 1, b)
        x0 = self.pack_sequence(latents, vectors)
        weights = self._loss_weights(batch, b)
        cfg = self.cfg.diffusion
        sigma, noise = self._training_noise(x0.shape, generator, sample_seeds)
        x_sigma = x0 + sigma.view(-1, 1, 1, 1, 1) * noise
        text = self.text(self._instructions(batch, b), self.device)
        model = self.denoiser if denoiser is None else denoiser  # (no truthiness: a compiled module has no len)
        x0_hat = model(x_sigma, sigma, x0, ~lay.target_frames(self.device), text)
        c, _, h, w = x0.shape[1:]
        loss = weighted_x0_loss(x0_hat, x0, sigma, weights, cfg, c * h * w * len(lay.targets))
        with torch.no_grad():
            a_err = (lay.extract(x0_hat, "action") - vectors["action"]).abs().mean()
            metrics = {"loss": loss.detach(), "action_l1_norm": a_err, "sigma_mean": sigma.mean()}
        return loss, metrics

    def _training_noise(self, shape, generator, sample_seeds) -> tuple[torch.Tensor, torch.Tensor]:
        cfg, frames = self.cfg.diffusion, len(self.layout)
        if sample_seeds is None:
            sigma = sample_training_sigma(shape[0], cfg, frames, generator=generator)
            noise = torch.randn(shape, generator=generator)
        else:
            if len(sample_seeds) != shape[0]:
                raise ValueError(f"sample_seeds: expected {shape[0]} seeds, got {len(sample_seeds)}")
            gens = [torch.Generator().manual_seed(int(s)) for s in sample_seeds]
            sigma = torch.cat([sample_training_sigma(1, cfg, frames, generator=g) for g in gens])
            noise = torch.stack([torch.randn(shape[1:], generator=g) for g in gens])
        return sigma.to(self.device), noise.to(self.device)

    def _loss_weights(self, batch: Mapping[str, Any], b: int) -> torch.Tensor:
        """``B,1|C,T,h,w``: 1 on denoised slots, 0 on conditioning slots and on padded action steps."""
        lay, shape = self.layout, self._frame_shape()
        w = lay.target_frames(self.device).to(torch.float32).view(1, 1, -1, 1, 1).expand(b, shape[0], -1, *shape[1:])
        w = w.clone()
        pad = batch.get(K.ACTION_IS_PAD)
        if pad is not None:
            pad = as_tensor(pad, K.ACTION_IS_PAD).to(self.device).bool()
            if pad.shape != (b, self.cfg.policy.action_horizon):
                raise ValueError(f"{K.ACTION_IS_PAD}: expected ({b}, {self.cfg.policy.action_horizon}), got {tuple(pad.shape)}")
            keep = (~pad).to(torch.float32).repeat_interleave(self.cfg.policy.action_dim, dim=1)
            w[:, :, lay.index("action")] = tile(keep, shape)
        return w

    # ------------------------------------------------------------------ inference
    def noise_stream(self, seed: int | None = None) -> torch.Generator:
        """The CPU generator ``predict_chunk(seed=seed)`` draws its noise from: a fresh one seeded ``seed``, else
        the policy's own stream (advanced by every such draw, restarted by ``reset``)."""
        if seed is not None:
            return torch.Generator().manual_seed(int(seed))
        if self._generator is None:
            self._generator = torch.Generator().manual_seed(self._generator_seed)
        return self._generator

    def noise_generator(self, seed: int | None = None) -> torch.Generator:
        """A CPU generator for ``predict_chunk(generator=...)``: seeded with ``seed``, or the config's seed, so
        it draws what a freshly ``reset`` policy draws."""
        return torch.Generator().manual_seed(self.cfg.seed if seed is None else int(seed))

    def _draw_noise(self, out: torch.Tensor, seed: int | None,
                    generator: torch.Generator | Sequence[torch.Generator] | None) -> torch.Tensor:
        """Fill the CPU buffer ``out: B,...`` with standard normal noise: from ``seed``, from ``generator`` (one
        for the batch, or one per sample: sample ``i`` then draws exactly what it would draw alone from
        ``generator[i]``), else from the policy's own stream (restarted by ``reset``)."""
        if generator is None:
            return torch.randn(out.shape, generator=self.noise_stream(seed), out=out)
        if seed is not None:
            raise ValueError("predict_chunk: pass seed or generator, not both")
        if isinstance(generator, torch.Generator):
            return torch.randn(out.shape, generator=generator, out=out)
        gens = list(generator)
        if len(gens) != out.shape[0] or not all(isinstance(g, torch.Generator) for g in gens):
            raise ValueError(f"predict_chunk: generator must be one torch.Generator or {out.shape[0]} of them "
                             f"(one per sample), got {len(gens)} objects")
        for row, g in zip(out, gens):
            torch.randn(row.shape, generator=g, out=row)
        return out

    @torch.inference_mode()
    def predict_chunk(self, obs: Mapping[str, Any], *, return_future: bool = False, seed: int | None = None,
                      generator: torch.Generator | Sequence[torch.Generator] | None = None,
                      num_steps: int | None = None, crop: bool | None = None) -> dict[str, Any]:
        """One action chunk per sample of ``obs`` (an :class:`~sawam.observation.Observation`, or a mapping in the
        :mod:`sawam.batch` contract, checked once here; images of another size are resized).

        Sampling noise: from ``seed``; else from ``generator`` (a CPU ``torch.Generator`` for the batch, or a
        sequence of one per sample, so a batch of independent episodes draws what each would draw alone);
        else from the policy's own stream, restarted by ``reset(seed)``.

        ``crop``: apply the test-time centre crop (default: when the policy was trained with
        augmentation, ``cfg.train.augment``); pass False for images already cropped by the data pipeline.

        Returns ``actions: B,H,D`` (dataset units), ``value: B`` (in [-1,1], with ``with_value``) and,
        when ``return_future``: ``future_rgb {camera: B,3,H,W uint8}``, ``future_depth {camera: B,H,W
        metres}`` and ``future_proprio: B,P``. Same observation and ``seed``, same chunk.

        Only the conditioning prefix is encoded (the denoised slots start from noise, so encoding
        placeholders for them would change nothing), and the future frames are decoded only with
        ``return_future``. Not thread-safe: calls share the noise stream and the conditioning buffer.
        """
        if self.training or self.denoiser.training or self.denoiser.dit.training:
            self.eval()  # a walk over every submodule: skipped when already in eval mode (the tokenizer always is)
        pc, cfg = self.cfg.policy, self.cfg.diffusion
        obs = Observation.from_mapping(obs, meta=self.metadata, resize=True)  # the one check (shapes only if built)
        pix = self._pixels(obs, future=False, crop=self.cfg.train.augment if crop is None else crop)
        b = next(iter(pix.values())).shape[0]
        proprio = self.input_transform.proprio(self._vector(obs, K.PROPRIO, pc.proprio_dim, b))
        texts = self._instructions(obs, b)
        bufs = self._inference_buffers()
        text = bufs.text(self, texts)
        cond, raw = self._conditioning(pix, proprio, bufs)
        cond_frames = bufs.cond_frames
        noise = bufs.noise(cond.shape)
        self._draw_noise(noise, seed, generator)
        x = torch.where(cond_frames.view(1, 1, -1, 1, 1), cond, cfg.sigma_max * noise.to(self.device))
        sigmas, sigma_batch = bufs.schedule(num_steps or cfg.num_steps, b)

        def denoise(x_t: torch.Tensor, sigma: float) -> torch.Tensor:
            return self.denoiser(x_t, sigma_batch[sigma], cond, cond_frames, text)

        with self.autocast():
            x0 = sample_2ab(denoise, x, sigmas)
        return self.chunk_outputs(x0, raw, return_future)

    def chunk_outputs(self, x0: torch.Tensor, raw: torch.Tensor, return_future: bool) -> dict[str, Any]:
        """What ``predict_chunk`` returns, read from the denoised sequence ``x0: B,C,T,h,w`` (``raw``: the raw
        prefix latents ``B,C,n,h,w``, used to decode the future frames with ``return_future``), through
        ``output_transform``."""
        lay = self.layout
        out: dict[str, Any] = {K.ACTIONS: self.output_transform.actions(lay.extract(x0, "action"))}
        if self.cfg.policy.with_value:
            out[K.VALUE] = lay.extract(x0, "value").clamp(-1.0, 1.0)
        if return_future:
            out.update(self._decode_future(x0, raw))
        return out

    def _conditioning(self, pix: Mapping[str, torch.Tensor], proprio: torch.Tensor,
                      bufs: "_InferenceBuffers") -> tuple[torch.Tensor, torch.Tensor]:
        """The ``B,C,T,h,w`` conditioning sequence (the prefix written into a reused buffer, the denoised
        slots zero): what ``pack_sequence(_encode(pix, n), {"proprio": ...})`` computes, without encoding the blank
        frame again or building a new sequence every call (``self.encoder.encode_prefix``). Also returns the
        raw prefix latents ``B,C,n,h,w`` that ``_decode_future`` takes."""
        lay, n = self.layout, self.layout.num_conditioning
        cond = bufs.cond(proprio.shape[0])
        raw = self.encoder.encode_prefix(pix, n, out=cond[:, :, :n], memo=bufs.encoder_memo)
        cond[:, :, lay.index("proprio")] = tile(proprio, self._frame_shape())
        return cond, raw

    def _inference_buffers(self) -> "_InferenceBuffers":
        bufs = self._inference
        if bufs is None or bufs.device != self.device:
            bufs = self._inference = _InferenceBuffers(self, self.device)
        return bufs

    def clear_inference_cache(self) -> None:
        """Drop the inference constants (rebuilt on the next ``predict_chunk``). Done automatically on
        ``.to()``/dtype changes and ``load_state_dict``; call it after changing tokenizer weights in place."""
        self._inference = None

    def set_inference_dtype(self, dtype: torch.dtype | None) -> "SAWAMPolicy":
        """Run the DiT of ``predict_chunk`` under autocast to ``dtype`` (``torch.bfloat16``; ``float16`` on
        GPU); ``None`` or ``torch.float32``: full precision (the default). The weights stay as they are;
        the tokenizer and the sampler's arithmetic stay in float32."""
        dtype = torch.float32 if dtype is None else dtype
        if dtype not in (torch.float32, torch.bfloat16, torch.float16):
            raise ValueError(f"inference dtype must be float32, bfloat16 or float16, got {dtype}")
        self._inference_dtype = dtype
        return self

    @property
    def inference_dtype(self) -> torch.dtype:
        return self._inference_dtype

    def autocast(self):
        """The context ``predict_chunk`` runs the DiT under (``set_inference_dtype``; none in float32)."""
        if self._inference_dtype == torch.float32:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self._inference_dtype)

    def compile(self, *, tokenizer: bool = False, **kwargs: Any) -> "SAWAMPolicy":
        """``torch.compile`` the denoiser (preconditioning + DiT) in place (``nn.Module.compile``: same
        modules, same state dict, same checkpoints); ``tokenizer=True`` also compiles the VAE encoder and
        decoder. ``kwargs`` go to ``torch.compile`` (default ``dynamic=False``). The first call per input
        shape compiles: minutes on a CPU the first time on a machine, seconds afterwards, from the
        persistent cache of :mod:`sawam.compiling`."""
        enable_compile_cache()
        kwargs.setdefault("dynamic", False)
        self.denoiser.compile(**kwargs)
        if tokenizer:
            self.tokenizer.vae.encoder.compile(**kwargs)
            self.tokenizer.vae.decoder.compile(**kwargs)
        return self

    def _apply(self, fn, recurse: bool = True):
        self._inference = None  # device / dtype change: the cached constants would be stale
        return super()._apply(fn, recurse)

    def load_state_dict(self, *args, **kwargs):
        self._inference = None
        return super().load_state_dict(*args, **kwargs)

    def _decode_future(self, x0: torch.Tensor, raw: torch.Tensor) -> dict[str, Any]:
        """The future RGB / depth / proprio of a denoised sequence ``x0: B,C,T,h,w`` (``raw``: the prefix
        latents of ``_conditioning``), in the units ``predict_chunk`` returns."""
        lay = self.layout
        slots = lay.image_slots(future=True)
        images = self.encoder.decode_future(x0, raw)
        rgb = {s.camera: model_to_rgb(images[s.name]) for s in slots if s.kind is SlotKind.RGB}
        depth = {s.camera: self.codec.decode(images[s.name], s.camera) for s in slots if s.kind is SlotKind.DEPTH}
        out = {K.FUTURE_RGB: rgb, K.FUTURE_PROPRIO: self.output_transform.future_proprio(
            lay.extract(x0, "future_proprio"))}
        if depth:
            out[K.FUTURE_DEPTH] = depth
        return out

    def reset(self, seed: int | None = None) -> None:
        """Clear the action queue; restart the sampling noise stream (``seed`` or the config's)."""
        self._queue = None
        self._generator_seed = self.cfg.seed if seed is None else int(seed)
        self._generator = None

    def select_action(self, obs: Mapping[str, Any]) -> torch.Tensor:
        """``B,D``: the next action; a new chunk is predicted (``predict_chunk(obs)``) every ``n_exec`` calls."""
        if self._queue is None or self._queue.shape[1] == 0:
            self._queue = self.predict_chunk(obs)[K.ACTIONS][:, : self.cfg.policy.n_exec]
        action, self._queue = self._queue[:, 0], self._queue[:, 1:]
        return action

    # ------------------------------------------------------------------ persistence
    def save_pretrained(self, path: str | Path, dit_state: Mapping[str, torch.Tensor] | None = None) -> Path:
        """Write the policy folder atomically (a reader sees the old folder or the complete new one).

        ``dit_state``: the DiT weights to write instead of ``self.denoiser.dit``'s (a gathered, unsharded
        state dict when training under FSDP)."""
        path = Path(path)
        with atomic_dir(path) as tmp:
            write_json(tmp / "config.json", self.cfg.to_dict())
            write_safetensors(tmp / "model.safetensors", dit_state or self.denoiser.dit.state_dict(),
                              metadata={"format": "sawam", "version": str(FORMAT_VERSION)})
            write_json(tmp / "normalization.json", self.normalization.to_dict())
            if self.codec is not None:
                self.codec.save(tmp / "depth_codec.json")
            self.tokenizer.save_pretrained(tmp / "tokenizer")
            self.text.save(tmp / "text_embeddings.safetensors")
            write_json(tmp / "sawam.json", {"format_version": FORMAT_VERSION, "layout": self.layout.names,
                                            "tokenizer_fingerprint": self.tokenizer.fingerprint()})
        return path

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> "SAWAMPolicy":
        from .models.backbone import build_dit, load_strict
        from .models.denoiser import Denoiser
        from .models.tokenizer import WanTokenizer

        path = Path(path)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(f"{path}: not a sawam policy folder (no config.json)")
        meta = read_json(path / "sawam.json")
        if meta.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: policy format {meta.get('format_version')} is not {FORMAT_VERSION}")
        cfg = SAWAMConfig.from_dict(read_json(path / "config.json"))
        dit = load_strict(build_dit(cfg.dit, "meta"), read_safetensors(path / "model.safetensors"),
                          path / "model.safetensors")
        codec = DepthCodec.load(path / "depth_codec.json") if (path / "depth_codec.json").exists() else None
        text_file = path / "text_embeddings.safetensors"
        text = instruction_embedder(cfg.text, text_file if text_file.exists() else None)
        norm = Normalization.from_dict(read_json(path / "normalization.json"))
        policy = cls(cfg, WanTokenizer.from_pretrained(path / "tokenizer"), Denoiser(dit, cfg.diffusion), norm,
                     codec, text)
        return policy.to(device)


class _InferenceBuffers:
    """What ``predict_chunk`` would otherwise rebuild every call, for one device: the condition mask,
    the sampling schedules and per-batch sigma tensors, the slot encoder's constants (``encoder_memo``: the
    placeholder image and blank latent), the instruction embeddings and the conditioning / noise buffers
    (per batch size). Plain attributes, not
    module buffers: never in a state dict or a checkpoint. The policy drops the whole object on ``.to()``,
    dtype changes and ``load_state_dict``."""

    MAX_ENTRIES = 32  # per dict: batch sizes, instruction tuples, step counts

    def __init__(self, policy: SAWAMPolicy, device: torch.device) -> None:
        self.device = device
        self.cfg = policy.cfg
        self.frame_shape = policy._frame_shape()
        self.num_slots = len(policy.layout)
        self.cond_frames = ~policy.layout.target_frames(device)
        self.encoder_memo: dict = {}  # SlotEncoder.encode_prefix's constants (a few tensors)
        self._cond: dict[int, torch.Tensor] = {}
        self._noise: dict[tuple[int, ...], torch.Tensor] = {}
        self._schedules: dict[tuple[int, int], tuple[torch.Tensor, dict[float, torch.Tensor]]] = {}
        self._text: OrderedDict[tuple, torch.Tensor] = OrderedDict()

    @classmethod
    def _put(cls, table: dict, key, value):
        if len(table) >= cls.MAX_ENTRIES:
            table.pop(next(iter(table)))
        table[key] = value
        return value

    def cond(self, batch: int) -> torch.Tensor:
        """``B,C,T,h,w`` zeros; the caller rewrites the conditioning prefix, the denoised slots stay zero."""
        buf = self._cond.get(batch)
        if buf is None:
            c, h, w = self.frame_shape
            buf = self._put(self._cond, batch, torch.zeros(batch, c, self.num_slots, h, w, device=self.device))
        return buf

    def noise(self, shape: torch.Size) -> torch.Tensor:
        """A CPU buffer for the sampling noise (the policy's generators are CPU generators)."""
        key = tuple(shape)
        buf = self._noise.get(key)
        return buf if buf is not None else self._put(self._noise, key, torch.empty(key))

    def schedule(self, steps: int, batch: int) -> tuple[torch.Tensor, dict[float, torch.Tensor]]:
        """The Karras noise levels and, per level, the ``B`` sigma tensor the denoiser takes."""
        key = (steps, batch)
        hit = self._schedules.get(key)
        if hit is None:
            d = self.cfg.diffusion
            sigmas = karras_sigmas(steps, d.sigma_min, d.sigma_max, d.rho)
            per = {float(s): torch.full((batch,), float(s), device=self.device) for s in sigmas}
            hit = self._put(self._schedules, key, (sigmas, per))
        return hit

    def text(self, policy: SAWAMPolicy, texts: list[str]) -> torch.Tensor:
        """``B,L,D`` instruction embeddings on the device, looked up and stacked once per instruction tuple
        (keyed by the embedding cache object too, so loading another cache is never served stale rows)."""
        key = (policy.text.cache, tuple(texts))
        emb = self._text.get(key)
        if emb is None:
            emb = self._put(self._text, key, policy.text(texts, self.device))
        else:
            self._text.move_to_end(key)
        return emb


def instruction_embedder(text_cfg: Any, path: str | Path | None = None) -> InstructionEmbedder:
    """The instruction embedder of a policy, for ``text_cfg`` (a ``TextConfig``) and an optional cache file.

    A heavy encoder (``text.kind`` in ``CACHE_ONLY_KINDS``: T5-11B) is never loaded here: every instruction
    must be in ``path``, and one that is not raises ``MissingTextEmbeddingError`` (naming it and the file)
    when it is first asked for. A light encoder (the bundled MiniLM) reads ``path`` when given and encodes
    what is missing on first use. Errors in the file (not a cache, other width or length) name the file.
    """
    embedder = InstructionEmbedder(text_cfg)
    if text_cfg.kind not in CACHE_ONLY_KINDS:
        if path is not None:
            embedder.load(path)
        return embedder
    stand_in = CachedEmbeddingsOnly(text_cfg.kind, text_cfg.max_tokens, text_cfg.dim, path)
    if path is None:
        embedder.cache = TextEmbeddingCache(stand_in)
        return embedder
    cache = TextEmbeddingCache.load(path, stand_in)
    stand_in.fingerprint, stand_in.known = cache.fingerprint, cache.texts
    embedder.cache = cache
    return embedder


def _initial_dit(cfg: SAWAMConfig) -> nn.Module:
    """The DiT to start from: ``cfg.dit_weights`` (diffusers folder or original .pt) or a seeded random init."""
    from .config import DiTConfig
    from .models.backbone import build_dit, load_dit_original, load_dit_pretrained

    if cfg.dit_weights is None:
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            return build_dit(cfg.dit)
    path = Path(cfg.dit_weights)
    dit = load_dit_pretrained(path) if path.is_dir() else load_dit_original(path, cfg.dit)
    got = DiTConfig.from_diffusers_kwargs(dict(dit.config))
    if got != cfg.dit:
        raise ValueError(f"DiT weights {str(path)!r} have architecture {got}, the config says {cfg.dit}")
    return dit.train()
