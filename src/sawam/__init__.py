"""sawam: Spatially Aware World Action Models (SA-WAM) on a frozen Wan2.1 tokenizer and a Cosmos DiT.

    from sawam import DepthCodec, LatentLayout, SAWAMPolicy, preset

Everything is imported lazily: ``import sawam`` (and ``from sawam.client import PolicyClient``, which
a simulator environment with other pins may use) loads no torch until a name below is touched.
"""
from importlib import import_module

__version__ = "0.1.0"

_EXPORTS = {
    "DepthCodec": ".depth", "LatentLayout": ".layout", "Slot": ".layout", "SlotKind": ".layout",
    "MinMaxNormalizer": ".normalize", "Normalization": ".normalize", "PRESETS": ".config",
    "SAWAMConfig": ".config", "preset": ".config", "SAWAMPolicy": ".policy",
    "Policy": ".protocols", "PolicyMetadata": ".protocols",
}


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module 'sawam' has no attribute {name!r}")


__all__ = [*_EXPORTS, "__version__"]
