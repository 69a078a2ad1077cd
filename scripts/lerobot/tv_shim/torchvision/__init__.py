"""A stand-in for the two pieces of ``torchvision`` that ``lerobot-dataset`` 0.4.x imports.

torchvision cannot be installed beside torch 2.13 here (no matching wheel may pull another torch), and its
video reader was removed from recent releases anyway. LeRobot's ``decode_video_frames_torchvision`` only
needs ``set_video_backend``, ``io.VideoReader`` (seek + iterate ``{"data": C,H,W uint8, "pts": s}``) and
``transforms.ToTensor``; these are provided here on top of PyAV, which is what torchvision's own "pyav"
backend wraps. Used only by the scripts in ``scripts/lerobot/`` (put on ``sys.path`` by them).
"""
from . import io, transforms

__all__ = ["io", "set_video_backend", "transforms"]
_BACKEND = "pyav"


def set_video_backend(backend: str) -> None:
    global _BACKEND
    if backend != "pyav":
        raise ValueError(f"this torchvision stand-in decodes with PyAV only, got backend {backend!r}")
    _BACKEND = backend
