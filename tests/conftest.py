"""Test-wide settings: no hub access, deterministic CPU threads, shared fixture paths."""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session")
def original_ckpt_dir() -> Path:
    """Tiny checkpoints written by the original Wan2.1 / Cosmos-Predict2 classes (see its README.md)."""
    return FIXTURES / "original_ckpt"

