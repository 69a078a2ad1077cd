"""Writing a DiT in the original Cosmos-Predict2 checkpoint format (a ``torch.save`` of a flat dict with keys
prefixed ``net.`` and the original module names, the RoPE tables and training counters besides, as
tests/fixtures/original_ckpt/cosmos_dit.pt), at any size: the test fixture there is tiny and fixed.

The names are diffusers' conversion (``convert_cosmos_transformer_checkpoint_to_diffusers``) run backwards, and
:func:`save_original` checks that the conversion maps every written name back to the model's."""
from __future__ import annotations

from pathlib import Path

import torch
from diffusers.loaders.single_file_utils import convert_cosmos_transformer_checkpoint_to_diffusers

# diffusers name part -> original name part, applied in this order (the conversion's renames, reversed)
_TO_ORIGINAL = [
    ("time_embed.t_embedder", "t_embedder.1"), ("time_embed.norm", "t_embedding_norm"),
    ("norm1.linear_1", "adaln_modulation_self_attn.1"), ("norm1.linear_2", "adaln_modulation_self_attn.2"),
    ("norm2.linear_1", "adaln_modulation_cross_attn.1"), ("norm2.linear_2", "adaln_modulation_cross_attn.2"),
    ("norm3.linear_1", "adaln_modulation_mlp.1"), ("norm3.linear_2", "adaln_modulation_mlp.2"),
    ("attn1", "self_attn"), ("attn2", "cross_attn"), ("to_q", "q_proj"), ("to_k", "k_proj"), ("to_v", "v_proj"),
    ("to_out.0", "output_proj"), ("norm_q", "q_norm"), ("norm_k", "k_norm"), ("ff.net.0.proj", "mlp.layer1"),
    ("ff.net.2", "mlp.layer2"), ("patch_embed.proj", "x_embedder.proj.1"),
    ("norm_out.linear_1", "final_layer.adaln_modulation.1"), ("norm_out.linear_2", "final_layer.adaln_modulation.2"),
    ("proj_out", "final_layer.linear"), ("transformer_blocks", "blocks"),
]


def original_name(name: str) -> str:
    for new, old in _TO_ORIGINAL:
        name = name.replace(new, old)
    return "net." + name


def save_original(model: torch.nn.Module, path: str | Path, dtype: torch.dtype | None = None) -> Path:
    """``torch.save`` ``model``'s weights (a ``concat_padding_mask=False`` CosmosTransformer3DModel) in the
    original format, floats cast to ``dtype`` when given (the published checkpoints store bf16)."""
    state = {original_name(k): (v.to(dtype) if dtype is not None and v.is_floating_point() else v).contiguous()
             for k, v in model.state_dict().items()}
    back = convert_cosmos_transformer_checkpoint_to_diffusers(dict.fromkeys(state))
    if sorted(back) != sorted(model.state_dict()):
        raise AssertionError(f"the original names do not convert back: {sorted(set(back) ^ set(model.state_dict()))}")
    extras = {"net.accum_iteration": torch.tensor(7), "net.pos_embedder.seq": torch.arange(8.0),
              "net.blocks.0.self_attn.q_norm._extra_state": torch.empty(0)}
    path = Path(path)
    torch.save({**state, **extras}, path)
    return path
