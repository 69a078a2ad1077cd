"""The learning-rate schedule: warm-up, linear decay until a step, then a further /5 held constant."""
import pytest

from sawam.config import TrainConfig
from sawam.train.schedule import lr_factor


def test_paper_schedule():
    cfg = TrainConfig(warmup_steps=1000, decay_until=30000, min_factor=0.3, final_drop=5.0)
    assert lr_factor(0, cfg) == pytest.approx(1e-3)
    assert lr_factor(999, cfg) == pytest.approx(1.0)
    assert lr_factor(1000, cfg) == pytest.approx(1.0)
    assert lr_factor(15500, cfg) == pytest.approx(0.65)
    assert lr_factor(29999, cfg) == pytest.approx(0.3, abs=1e-4)
    assert lr_factor(30000, cfg) == pytest.approx(0.06) and lr_factor(45000, cfg) == pytest.approx(0.06)
    values = [lr_factor(s, cfg) for s in range(0, 30000, 50)]
    assert all(b <= a for a, b in zip(values[20:], values[21:]))  # monotone after warm-up
