"""Test-wide settings: no hub access, deterministic CPU threads, shared fixture paths."""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_HUB_DISABLE_TELEMETRY", "1")
# every `sawam` command a test runs picks its torch threads the same way (the CLI's default follows the machine's
# load, which would make two runs of one test differ in float round-off); tests of the choice clear it
os.environ.setdefault("SAWAM_THREADS", os.environ.get("OMP_NUM_THREADS") or str(min(2, os.cpu_count() or 1)))

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="session")
def original_ckpt_dir() -> Path:
    """Tiny checkpoints written by the original Wan2.1 / Cosmos-Predict2 classes (see its README.md)."""
    return FIXTURES / "original_ckpt"

