"""The forward sawam runs for diffusers' ``CosmosTransformer3DModel``: the same parameters and the same
function, in fewer and larger ops (what a small DiT on a CPU, and any DiT under ``torch.compile``, is
bound by). :func:`sawam.models.backbone.dit_forward` calls :func:`fused_forward` when
:func:`supports_fused` holds and diffusers' own forward otherwise (or when asked for the reference).

What differs from diffusers' forward (equal to float rounding; tests/models/test_backbone.py):

* AdaLN-LoRA per latent frame, not per token: the timestep embedding is per frame, so diffusers'
  broadcast to every token before the modulation MLPs repeats them ``h*w/4`` times (the original Cosmos
  code modulates per frame too). All blocks' first LoRA layers run as one matmul (they share their
  input), the second ones as one batched matmul, and ``1 + scale`` is folded into its bias;
* self-attention Q, K and V in one matmul (K and V of the cross-attention in one), the Q and K
  RMS norms and RoPE of both in one pass, the RMS-norm weights folded into the RoPE tables;
* modulation and gated residuals as ``addcmul`` (one op each); the learnable position embedding built
  once per call for one sample (diffusers repeats it over the batch); RoPE tables cached per layout
  (they depend only on the grid) outside ``torch.compile``.

Shapes: as :func:`sawam.models.backbone.dit_forward` (``x: B,C,T,h,w``, ``timestep: B,T`` float32,
``cond_mask: B,1,T,h,w``, ``text: B,L,D``; all already on the model's device and dtype).

Through modules (FSDP2, :func:`install_module_calls`): the fused forward then runs as a method of the DiT
(``sawam_fused_forward``) and each block's part as a method of that block (``sawam_fused_block``), both
registered with ``register_fsdp_forward_method``, so FSDP all-gathers a unit's parameters before its part
runs and reshards and reduce-scatters it after, as for a module call. Each block then computes its own
AdaLN-LoRA modulations (its parameters are only whole inside its call), and its part may be compiled
alone (:func:`compile_blocks`: ``torch.compile`` per block, FSDP's hooks outside the compiled graph).
"""
from __future__ import annotations

import math
import warnings
from collections import OrderedDict
from contextlib import contextmanager
from types import MethodType

import torch
import torch.nn.functional as F
from diffusers.models.attention_processor import Attention
from diffusers.models.normalization import RMSNorm
from diffusers.models.transformers.transformer_cosmos import (
    CosmosAdaLayerNormZero,
    CosmosAttnProcessor2_0,
    CosmosTransformerBlock,
)
from torch import nn
from torch.distributed.fsdp import FSDPModule, register_fsdp_forward_method
from torch.utils.checkpoint import checkpoint

_ROPE_CACHE: OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
_ROPE_CACHE_SIZE = 16
ROOT_METHOD, BLOCK_METHOD = "sawam_fused_forward", "sawam_fused_block"  # see install_module_calls
_COMPILED = "_sawam_compiled_block"


def _unwrapped_type(module: nn.Module) -> type:
    """The module's own class (FSDP2's ``fully_shard`` swaps in a subclass ``FSDP<Class>(FSDPModule, Class)``)."""
    cls = type(module)
    return cls.__bases__[-1] if isinstance(module, FSDPModule) else cls


# ---------------------------------------------------------------------------------------- support
def _plain_attention(attn: nn.Module) -> bool:
    return (type(attn) is Attention and type(attn.processor) is CosmosAttnProcessor2_0
            and isinstance(attn.norm_q, RMSNorm) and isinstance(attn.norm_k, RMSNorm)
            and attn.norm_q.weight is not None and attn.norm_k.weight is not None
            and attn.norm_q.eps == attn.norm_k.eps and not attn.to_out[1].p
            and all(m.bias is None for m in (attn.to_q, attn.to_k, attn.to_v))
            and attn.to_q.out_features == attn.to_k.out_features == attn.to_v.out_features)


def _plain_block(block: nn.Module) -> bool:
    norms = (block.norm1, block.norm2, block.norm3)
    ff = block.ff.net
    return (_unwrapped_type(block) is CosmosTransformerBlock and block.before_proj is None and block.after_proj is None
            and all(type(n) is CosmosAdaLayerNormZero and isinstance(n.linear_1, nn.Linear) for n in norms)
            and _plain_attention(block.attn1) and _plain_attention(block.attn2)
            and len(ff) == 3 and getattr(ff[0], "approximate", None) == "none" and not ff[1].p)


def supports_fused(model: nn.Module) -> bool:
    """Whether :func:`fused_forward` computes this model's forward: the layouts sawam builds and loads
    (no padding-mask channel, no ControlNet or image context, temporal patch 1, plain Cosmos blocks)."""
    c = model.config
    return (not c.concat_padding_mask and c.controlnet_block_every_n is None and not c.img_context_dim_in
            and c.patch_size[0] == 1 and all(_plain_block(b) for b in model.transformer_blocks))


# ---------------------------------------------------------------------------------------- constants
def _rope_tables(model: nn.Module, grid: tuple[int, int, int], device: torch.device
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, signed_sin)``, each ``L,1,1,Dh`` float32, with ``x*cos + swap_halves(x)*signed_sin`` equal to
    diffusers' rotary embedding (``use_real_unbind_dim=-2``); cached per grid outside torch.compile."""
    rope = model.rope
    compiling = torch.compiler.is_compiling()
    if not compiling:  # (inference tensors, made under inference_mode, cannot be saved for a backward)
        key = (rope.dim_t, rope.dim_h, rope.dim_w, rope.t_ntk_factor, rope.h_ntk_factor, rope.w_ntk_factor,
               tuple(rope.max_size), tuple(rope.patch_size), grid, str(device), torch.is_inference_mode_enabled())
        hit = _ROPE_CACHE.get(key)
        if hit is not None:
            return hit
    t, h, w = grid
    p = rope.patch_size
    cos, sin = rope(torch.empty(1, 1, t * p[0], h * p[1], w * p[2], device=device, dtype=torch.float32))
    half = cos.shape[-1] // 2
    signed = torch.cat([-sin[:, :half], sin[:, half:]], dim=-1)
    tables = (cos[:, None, None, :], signed[:, None, None, :])
    if not compiling:
        _ROPE_CACHE[key] = tables
        if len(_ROPE_CACHE) > _ROPE_CACHE_SIZE:
            _ROPE_CACHE.popitem(last=False)
    return tables


def _learnable_position(model: nn.Module, grid: tuple[int, int, int], dtype: torch.dtype) -> torch.Tensor | None:
    """``1,L,d``: diffusers' normalised learnable position embedding, for one sample (it is the same for all)."""
    pe = model.learnable_pos_embed
    if pe is None:
        return None
    t, h, w = grid
    emb = pe.pos_emb_t[:t][:, None, None, :] + pe.pos_emb_h[:h][None, :, None, :] + pe.pos_emb_w[:w][None, None, :, :]
    emb = emb.flatten(0, 2)
    norm = torch.linalg.vector_norm(emb, dim=-1, keepdim=True, dtype=torch.float32)
    norm = torch.add(pe.eps, norm, alpha=math.sqrt(1.0 / emb.shape[-1]))
    return (emb / norm).to(dtype)[None]


def _modulations(norms: list[nn.Module], temb: torch.Tensor, emb: torch.Tensor, batch: int
                 ) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The AdaLN-LoRA modulations of ``norms`` (``CosmosAdaLayerNormZero``), per frame: their first LoRA
    layers as one matmul (they share their input), the second ones as one batched matmul. ``temb: BT,3d``,
    ``emb: BT,d`` (the embedded timestep). Returns per norm ``(shift, 1+scale, gate)``, each ``B,T,1,d``."""
    n, d = len(norms), emb.shape[-1]
    rank = norms[0].linear_1.out_features
    lora = F.linear(F.silu(emb), torch.cat([m.linear_1.weight for m in norms]))
    one = torch.tensor([0.0, 1.0, 0.0], dtype=temb.dtype, device=temb.device).repeat_interleave(d)
    z = lora.view(-1, n, rank).transpose(0, 1)  # n,BT,r
    w2 = torch.stack([m.linear_2.weight for m in norms]).transpose(1, 2)  # n,r,3d
    mods = torch.baddbmm((temb + one)[None], z, w2).view(n, batch, -1, 1, 3 * d)
    shift, scale1, gate = mods.chunk(3, dim=-1)  # each n,B,T,1,d
    return [(shift[i], scale1[i], gate[i]) for i in range(n)]


def _output_modulation(norm: nn.Module, temb: torch.Tensor, emb: torch.Tensor, batch: int
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """The output norm's ``(shift, 1+scale)``, each ``B,T,1,d`` (``temb: BT,3d``, ``emb: BT,d``)."""
    d = emb.shape[-1]
    one = torch.tensor([0.0, 1.0], dtype=temb.dtype, device=temb.device).repeat_interleave(d)
    out = F.linear(F.linear(F.silu(emb), norm.linear_1.weight), norm.linear_2.weight) + (temb[:, : 2 * d] + one)
    shift, scale1 = out.view(batch, -1, 1, 2 * d).chunk(2, dim=-1)
    return shift, scale1


def _block_norms(block: nn.Module) -> list[nn.Module]:
    return [block.norm1, block.norm2, block.norm3]


# ---------------------------------------------------------------------------------------- block parts
def _modulate(hs: torch.Tensor, eps: float, shift: torch.Tensor, scale1: torch.Tensor) -> torch.Tensor:
    """``LayerNorm(hs) * (1 + scale) + shift`` per frame: ``hs B,L,d``, ``shift, scale1 B,T,1,d``."""
    b, length, d = hs.shape
    x = F.layer_norm(hs, (d,), eps=eps).view(b, shift.shape[1], -1, d)
    return torch.addcmul(shift, x, scale1).view(b, length, d)


def _gated(hs: torch.Tensor, gate: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """``hs + gate * out`` with a per-frame ``gate B,T,1,d``."""
    b, length, d = hs.shape
    t = gate.shape[1]
    return torch.addcmul(hs.view(b, t, -1, d), gate, out.view(b, t, -1, d)).view(b, length, d)


def _attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``B,L,H,Dh`` queries against ``B,S,H,Dh`` keys/values -> ``B,L,H*Dh``."""
    dt = v.dtype
    out = F.scaled_dot_product_attention(q.transpose(1, 2).to(dt), k.transpose(1, 2).to(dt), v.transpose(1, 2))
    return out.transpose(1, 2).flatten(2)


def _swap_halves(x: torch.Tensor) -> torch.Tensor:
    """``[x1, x2] -> [x2, x1]`` over the last dim (what RoPE rotates; two contiguous copies, which
    inductor vectorises, where ``roll``'s wrapped index does not)."""
    half = x.shape[-1] // 2
    return torch.cat([x[..., half:], x[..., :half]], dim=-1)


def _self_attention(attn: nn.Module, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    b, length, d = x.shape
    heads = attn.heads
    qkv = F.linear(x, torch.cat([attn.to_q.weight, attn.to_k.weight, attn.to_v.weight])).view(b, length, 3, heads, -1)
    qk = F.rms_norm(qkv[:, :, :2].float(), (qkv.shape[-1],), eps=attn.norm_q.eps)  # B,L,2,H,Dh, float32 as diffusers
    w = torch.stack([attn.norm_q.weight, attn.norm_k.weight])[:, None, :]  # 2,1,Dh
    cos, signed_sin = rope
    qk = qk * (cos * w) + _swap_halves(qk) * (signed_sin * _swap_halves(w))
    out = attn.to_out[0]
    return F.linear(_attend(qk[:, :, 0], qk[:, :, 1], qkv[:, :, 2]), out.weight, out.bias)


def _cross_attention(attn: nn.Module, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
    b, length, _ = x.shape
    heads, eps = attn.heads, attn.norm_q.eps
    q = F.linear(x, attn.to_q.weight).view(b, length, heads, -1)
    # input in the weight's dtype: F.rms_norm's fused kernel needs both alike (fp32 weights: fp32 as diffusers;
    # bf16 weights: the bf16 projection as it is, normalised in fp32 inside the kernel, bf16 out as diffusers)
    wq, wk = attn.norm_q.weight, attn.norm_k.weight
    q = F.rms_norm(q.to(wq.dtype), (q.shape[-1],), wq, eps)
    kv = F.linear(context, torch.cat([attn.to_k.weight, attn.to_v.weight])).view(b, context.shape[1], 2, heads, -1)
    k = F.rms_norm(kv[:, :, 0].to(wk.dtype), (kv.shape[-1],), wk, eps)
    out = attn.to_out[0]
    return F.linear(_attend(q, k, kv[:, :, 1]), out.weight, out.bias)


def _mlp(ff: nn.Module, x: torch.Tensor) -> torch.Tensor:
    up, down = ff.net[0].proj, ff.net[2]
    return F.linear(F.gelu(F.linear(x, up.weight, up.bias)), down.weight, down.bias)


def _block(block: nn.Module, hs: torch.Tensor, mods: tuple[torch.Tensor, ...] | None, temb: torch.Tensor,
           emb: torch.Tensor, context: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor],
           position: torch.Tensor | None) -> torch.Tensor:
    """One ``CosmosTransformerBlock``: ``hs B,L,d`` -> ``B,L,d``; ``mods``: its nine modulations, or None to
    compute them here from ``temb: BT,3d`` and ``emb: BT,d`` (inside the block's own call, under FSDP)."""
    if mods is None:
        mods = tuple(m for part in _modulations(_block_norms(block), temb, emb, hs.shape[0]) for m in part)
    if position is not None:
        hs = hs + position
    s1, c1, g1, s2, c2, g2, s3, c3, g3 = mods
    hs = _gated(hs, g1, _self_attention(block.attn1, _modulate(hs, block.norm1.norm.eps, s1, c1), rope))
    hs = _gated(hs, g2, _cross_attention(block.attn2, _modulate(hs, block.norm2.norm.eps, s2, c2), context))
    return _gated(hs, g3, _mlp(block.ff, _modulate(hs, block.norm3.norm.eps, s3, c3)))


def _block_call(block: nn.Module, *args) -> torch.Tensor:
    """``block``'s part, through the block's registered method when installed (FSDP's hooks fire there)."""
    method = getattr(block, BLOCK_METHOD, None)
    if method is not None:
        with _views_returned():
            return method(*args)
    return _block(block, *args)


@contextmanager
def _views_returned():
    """FSDP2 warns when a unit returns a view (an in-place op on it would skip its pre-backward hook): the
    fused parts return views of fresh tensors (``.view`` after ``addcmul``) and nothing modifies them in place."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="FSDP2-wrapped module .* returned a view tensor")
        yield


def _block_method(block: nn.Module, *args) -> torch.Tensor:
    """What ``block.sawam_fused_block`` runs: the block's part, compiled when :func:`compile_blocks` asked."""
    return getattr(block, _COMPILED, _block)(block, *args)


# ---------------------------------------------------------------------------------------- forward
def fused_forward(model: nn.Module, x: torch.Tensor, timestep: torch.Tensor, cond_mask: torch.Tensor,
                  text: torch.Tensor) -> torch.Tensor:
    """``B,out_channels,T,h,w``: what ``model(hidden_states=x, timestep=timestep.view(B,1,T,1,1),
    encoder_hidden_states=text, condition_mask=cond_mask, fps=None)`` returns, for a model where
    :func:`supports_fused` holds. Honours ``model.gradient_checkpointing`` (per block, non-reentrant).
    Runs through the DiT's and the blocks' registered methods when installed (:func:`install_module_calls`)."""
    method = getattr(model, ROOT_METHOD, None)
    if method is not None:
        with _views_returned():
            return method(x, timestep, cond_mask, text)
    return _forward(model, x, timestep, cond_mask, text)


def _forward(model: nn.Module, x: torch.Tensor, timestep: torch.Tensor, cond_mask: torch.Tensor,
             text: torch.Tensor) -> torch.Tensor:
    c = model.config
    b, _, t, h, w = x.shape
    pt, ph, pw = c.patch_size
    grid = (t // pt, h // ph, w // pw)
    hs = model.patch_embed(torch.cat([x, cond_mask], dim=1)).flatten(1, 3)  # B,L,d
    rope = _rope_tables(model, grid, hs.device)
    position = _learnable_position(model, grid, x.dtype)
    temb, emb = model.time_embed(hs, timestep.flatten())  # BT,3d / BT,d
    blocks = model.transformer_blocks
    per_block: list = [None] * len(blocks)  # through block calls: each block computes its own
    if not hasattr(model, ROOT_METHOD):
        mods = _modulations([n for blk in blocks for n in _block_norms(blk)], temb, emb, b)
        per_block = [tuple(m for part in mods[3 * i: 3 * i + 3] for m in part) for i in range(len(blocks))]
    shift, scale1 = _output_modulation(model.norm_out, temb, emb, b)
    context = model.crossattn_proj(text) if c.use_crossattn_projection else text
    ckpt = torch.is_grad_enabled() and model.gradient_checkpointing
    for block, mods in zip(blocks, per_block):
        args = (block, hs, mods, temb, emb, context, rope, position)
        hs = checkpoint(_block_call, *args, use_reentrant=False) if ckpt else _block_call(*args)
    hs = model.proj_out(_modulate(hs, model.norm_out.norm.eps, shift, scale1))
    hs = hs.unflatten(2, (ph, pw, pt, -1)).unflatten(1, grid)  # diffusers' unpatchify order
    return hs.permute(0, 7, 1, 6, 2, 4, 3, 5).flatten(6, 7).flatten(4, 5).flatten(2, 3)


# ---------------------------------------------------------------------------------------- module calls
def install_module_calls(model: nn.Module) -> nn.Module:
    """Run the fused forward through module methods: ``model.sawam_fused_forward`` and each block's
    ``sawam_fused_block``, registered as FSDP forward methods (a no-op registration for an unsharded
    module). Call it after ``fully_shard``; :func:`fused_forward` then takes this path. In place."""
    if not supports_fused(model):
        raise ValueError("the fused forward does not support this DiT (supports_fused is False)")
    for block in model.transformer_blocks:
        setattr(block, BLOCK_METHOD, MethodType(_block_method, block))
        register_fsdp_forward_method(block, BLOCK_METHOD)
    setattr(model, ROOT_METHOD, MethodType(_forward, model))
    register_fsdp_forward_method(model, ROOT_METHOD)
    return model


def compile_blocks(model: nn.Module, **kwargs) -> nn.Module:
    """``torch.compile`` each block's part of the fused forward (``dynamic=False`` unless given; FSDP's
    hooks stay outside the compiled graph). Needs :func:`install_module_calls` first. In place."""
    if not hasattr(model, ROOT_METHOD):
        raise ValueError("compile_blocks needs install_module_calls(model) first")
    compiled = torch.compile(_block, **{"dynamic": False, **kwargs})
    for block in model.transformer_blocks:
        setattr(block, _COMPILED, compiled)
    return model


__all__ = ["BLOCK_METHOD", "ROOT_METHOD", "compile_blocks", "fused_forward", "install_module_calls",
           "supports_fused"]
