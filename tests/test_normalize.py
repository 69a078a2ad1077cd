"""Action/proprio normalisation: exact inverse, constant dims, persistence, bad input."""
import numpy as np
import pytest
import torch

from sawam.normalize import MinMaxNormalizer, Normalization


def test_fit_maps_the_data_range_to_minus_one_one_and_inverts():
    rng = np.random.default_rng(0)
    data = rng.normal(size=(500, 4)) * [1.0, 10.0, 0.01, 0.0] + [0.0, 5.0, -1.0, 0.5]
    norm = MinMaxNormalizer.fit(data, "action")
    x = torch.tensor(data)
    z = norm.normalize(x)
    assert torch.allclose(z[:, :3].min(0).values, torch.full((3,), -1.0, dtype=z.dtype))
    assert torch.allclose(z[:, :3].max(0).values, torch.ones(3, dtype=z.dtype))
    assert torch.all(z[:, 3] == 0)  # constant dimension maps to 0
    back = norm.unnormalize(z)
    assert torch.allclose(back, x, atol=1e-12) and torch.all(back[:, 3] == 0.5)


def test_persistence_and_errors():
    n = Normalization.fit(np.random.rand(10, 7), np.random.rand(10, 9))
    again = Normalization.from_dict(n.to_dict())
    assert again == n
    with pytest.raises(ValueError, match="action: non-finite values in rows \\[2\\]"):
        MinMaxNormalizer.fit(np.array([[0.0], [1.0], [np.nan]]), "action")
    with pytest.raises(ValueError, match="expected last dimension 7"):
        n.action.normalize(torch.zeros(2, 6))
    with pytest.raises(ValueError, match="proprio: input contains NaN"):
        n.proprio.normalize(torch.full((1, 9), float("nan")))
    with pytest.raises(ValueError, match=r"action normalisation has 7 dims, the model expects 8 \(for data with 7-D actions: --set policy.action_dim=7\)"):
        n.check_dims(8, 9)
