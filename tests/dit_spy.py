"""A spy on what the Denoiser hands the DiT: wraps the real ``dit_forward`` (it still runs) and records its
inputs and raw output. Forward hooks on ``denoiser.dit`` do not see sawam's fused forward (it does not go
through the module's ``__call__``), so tests observe the DiT at this function instead."""
import sawam.models.denoiser as denoiser_module


def spy_dit_forward(monkeypatch) -> list[dict]:
    """Patch ``sawam.models.denoiser.dit_forward``; returns the list each call appends
    ``{"x", "timestep", "cond_mask", "text", "reference", "out"}`` to."""
    calls: list[dict] = []
    real = denoiser_module.dit_forward

    def spy(model, x, timestep, cond_mask, text, **kw):
        out = real(model, x, timestep, cond_mask, text, **kw)
        calls.append({"x": x, "timestep": timestep, "cond_mask": cond_mask, "text": text,
                      "reference": kw.get("reference", False), "out": out})
        return out

    monkeypatch.setattr(denoiser_module, "dit_forward", spy)
    return calls
