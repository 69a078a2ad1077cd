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


def test_linear_decay_to_zero():
    """The UR5 key-step recipe: 300 warm-up steps, then linear to exactly 0 at step 2,400."""
    cfg = TrainConfig(warmup_steps=300, decay_until=2400, min_factor=0.0, final_drop=1.0, max_steps=2400)
    assert lr_factor(0, cfg) == pytest.approx(1 / 300) and lr_factor(299, cfg) == pytest.approx(1.0)
    assert lr_factor(1350, cfg) == pytest.approx(0.5)
    assert lr_factor(2399, cfg) == pytest.approx(1 / 2100)
    assert lr_factor(2400, cfg) == 0.0 and lr_factor(5000, cfg) == 0.0
    values = [lr_factor(s, cfg) for s in range(300, 2401)]
    assert all(b < a for a, b in zip(values, values[1:]))  # strictly decreasing to the floor


def test_no_warmup_starts_at_the_peak():
    cfg = TrainConfig(warmup_steps=0, decay_until=100, min_factor=0.0, final_drop=1.0, max_steps=100)
    assert lr_factor(0, cfg) == 1.0 and lr_factor(50, cfg) == pytest.approx(0.5)
