"""sawam: Spatially Aware World Action Models (SA-WAM) on a frozen Wan2.1 tokenizer and a Cosmos DiT.

    from sawam import DepthCodec, LatentLayout, SAWAMPolicy, preset

Heavy parts (diffusers, transformers) are imported only when a policy is built or loaded.
"""
from .config import PRESETS, SAWAMConfig, preset
from .depth import DepthCodec
from .layout import LatentLayout, Slot, SlotKind
from .normalize import MinMaxNormalizer, Normalization

__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "SAWAMPolicy":
        from .policy import SAWAMPolicy

        return SAWAMPolicy
    raise AttributeError(f"module 'sawam' has no attribute {name!r}")


__all__ = ["DepthCodec", "LatentLayout", "MinMaxNormalizer", "Normalization", "PRESETS", "SAWAMConfig",
           "SAWAMPolicy", "Slot", "SlotKind", "preset", "__version__"]
