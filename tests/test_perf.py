"""The inference fast path against the straightforward reference, its caches, and the FLOP model."""
import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from sawam import SAWAMPolicy
from sawam.perf import (
    ModuleTimer,
    _straightforward_predict_chunk,
    count_flops,
    dit_forward_flops,
    interleaved,
    matmul_peak,
    median,
    policy_dit_flops,
)
from tests.helpers import assert_matches_to_scale, codec_for, micro_config, synthetic_batch


def _policy(**overrides):
    cfg = micro_config(**overrides)
    batch = synthetic_batch(cfg, batch=2)
    return SAWAMPolicy.build(cfg, codec=codec_for(cfg, batch) if cfg.policy.with_depth else None), batch


@pytest.fixture(scope="module")
def policy_and_batch():
    return _policy()


def _subset(batch, n):
    return {k: ({c: x[:n] for c, x in v.items()} if isinstance(v, dict) else v if isinstance(v, str) else v[:n])
            for k, v in batch.items()}


def _assert_same_chunk(fast, ref, cameras):
    """The fast path's outputs against the reference's, to float rounding: the VAE encodes another number of
    images on each path (the prefix's vs the whole sequence's), and the math libraries may round a batched
    convolution differently by batch size and CPU. A wrong slot, noise draw or schedule gives errors of the
    order of the outputs themselves; decoded RGB may then differ by one grey level."""
    for key in ("actions", "value", "future_proprio"):
        assert_matches_to_scale(fast[key], ref[key], rel=1e-4, what=key)
    for cam in cameras:
        assert (fast["future_rgb"][cam].int() - ref["future_rgb"][cam].int()).abs().max() <= 1, cam
        assert_matches_to_scale(fast["future_depth"][cam], ref["future_depth"][cam], rel=1e-4, what=cam)


@pytest.mark.parametrize("mode", ["independent", "sequence"])
def test_fast_path_equals_the_straightforward_path_to_rounding(mode):
    """Encoding only the conditioning prefix (and caching the blank latent, the schedule, the text) changes
    only rounding: the same actions, value and future frames as encoding the whole sequence
    (:func:`_assert_same_chunk`); the fast path itself, repeated without decoding, is the same chunk exactly."""
    pol, batch = _policy(**{"tokenizer.mode": mode})
    obs = {k: v for k, v in batch.items() if not k.startswith("future") and k not in ("actions", "value")}
    for b in (2, 1):
        o = _subset(obs, b)
        fast = pol.predict_chunk(o, seed=7, return_future=True)
        ref = _straightforward_predict_chunk(pol, o, seed=7, return_future=True)
        _assert_same_chunk(fast, ref, pol.cfg.policy.cameras)
        assert torch.equal(pol.predict_chunk(o, seed=7)["actions"], fast["actions"])  # no decoding: same chunk


def test_contiguous_vae_input_agrees_to_rounding(policy_and_batch):
    """The channels-last VAE input (CPU default) only changes rounding, against a contiguous-input reference.

    With contiguous input oneDNN may pick batch-size-dependent kernels (the fast path encodes 4 images, the
    straightforward path 13), so the contiguous fast path agrees with the reference to rounding, not bit for bit.
    """
    pol, batch = policy_and_batch
    fast = pol.predict_chunk(batch, seed=1)["actions"]
    ref = _straightforward_predict_chunk(pol, batch, seed=1, return_future=False, channels_last=False)["actions"]
    assert (fast - ref).abs().max() < 1e-4
    pol.encoder.channels_last = False
    try:
        contiguous = pol.predict_chunk(batch, seed=1)["actions"]
        assert (contiguous - ref).abs().max() < 1e-5
        assert not torch.equal(contiguous, torch.zeros_like(contiguous))
    finally:
        pol.encoder.channels_last = None


def test_inference_cache_is_rebuilt_on_moves_and_never_saved(policy_and_batch, tmp_path):
    pol, batch = policy_and_batch
    keys = set(pol.state_dict())
    a = pol.predict_chunk(batch, seed=0)["actions"]
    assert pol.sampler.has_buffers and set(pol.state_dict()) == keys
    pol.to("cpu")
    assert not pol.sampler.has_buffers
    assert torch.equal(pol.predict_chunk(batch, seed=0)["actions"], a)
    pol.load_state_dict(pol.state_dict())
    assert not pol.sampler.has_buffers
    # batch sizes and instructions each get their own entries; results never leak between them
    one = pol.predict_chunk(_subset(batch, 1), seed=0)["actions"]
    assert torch.equal(pol.predict_chunk(batch, seed=0)["actions"], a)
    assert_matches_to_scale(one, _straightforward_predict_chunk(pol, _subset(batch, 1), seed=0, return_future=False)
                            ["actions"], rel=1e-4)  # another code path: equal to rounding (_assert_same_chunk)
    other = dict(batch, instruction=["open the drawer", "open the drawer"])
    b = pol.predict_chunk(other, seed=0)["actions"]
    assert not torch.equal(a, b)
    assert_matches_to_scale(b, _straightforward_predict_chunk(pol, other, seed=0, return_future=False)["actions"],
                            rel=1e-4)
    path = pol.save_pretrained(tmp_path / "pol")
    assert torch.equal(SAWAMPolicy.from_pretrained(path).predict_chunk(batch, seed=0)["actions"], a)


def test_bf16_inference_is_close_and_switches_back(policy_and_batch):
    pol, batch = policy_and_batch
    span = 2.0  # identity normalisation: actions live in [-1, 1]
    ref = pol.predict_chunk(batch, seed=2)["actions"]
    assert pol.set_inference_dtype(torch.bfloat16) is pol and pol.inference_dtype == torch.bfloat16
    try:
        low = pol.predict_chunk(batch, seed=2)["actions"]
        also = _straightforward_predict_chunk(pol, batch, seed=2, return_future=False)["actions"]
    finally:
        pol.set_inference_dtype(None)
    assert low.dtype == torch.float32 and (low - also).abs().max() < 0.02 * span  # bf16 rounding, two VAE batches
    assert 0 < (low - ref).abs().max() < 0.1 * span
    assert torch.equal(pol.predict_chunk(batch, seed=2)["actions"], ref)
    with pytest.raises(ValueError, match="inference dtype"):
        pol.set_inference_dtype(torch.int8)


def test_module_timer_counts_every_dit_call(policy_and_batch):
    pol, batch = policy_and_batch
    with ModuleTimer({"dit": pol.denoiser, "vae_encoder": pol.tokenizer.vae.encoder}) as t:
        pol.predict_chunk(batch, seed=0, num_steps=3)
    assert t.calls["dit"] == 3 and t.calls["vae_encoder"] == 1 and t.seconds["dit"] > 0


@pytest.mark.parametrize("overrides", [{}, {"policy.with_depth": False, "dit.text_in_dim": None,
                                           "dit.text_embed_dim": 384}])
def test_flop_model_matches_the_flop_counter(overrides):
    """Linear layers + attention from the config = what FlopCounterMode counts, for a forward and for a
    forward + backward (where the inputs' own gradients are not computed)."""
    pol, _ = _policy(**overrides)
    cfg, lay = pol.cfg, pol.layout
    b, (h, w) = 2, cfg.latent_hw
    g = torch.Generator().manual_seed(0)
    x = torch.randn(b, 16, len(lay), h, w, generator=g)
    text = torch.randn(b, cfg.text.max_tokens, cfg.text.dim, generator=g)
    cond_frames = ~lay.target_frames()
    model = policy_dit_flops(cfg, b)
    with sdpa_kernel(SDPBackend.MATH):  # the CPU flash kernel is not in the counter's table
        with torch.no_grad():
            counted, _ = count_flops(pol.denoiser, x, torch.full((b,), 3.0), x, cond_frames, text)
        trained, _ = count_flops(lambda: pol.denoiser(x, torch.full((b,), 3.0), x, cond_frames, text).sum().backward())
    pol.denoiser.zero_grad(set_to_none=True)
    assert abs(model.total - counted) / counted < 0.01, (model.total, counted)
    assert abs(model.training_step - trained) / trained < 0.01, (model.training_step, trained)
    assert model.tokens == len(lay) * (h // 2) * (w // 2)


def test_attention_share_grows_with_tokens():
    from sawam import preset

    dit = preset("tiny").dit
    shares = [dit_forward_flops(dit, 13, (s, s), 32).attention_share for s in (4, 8, 16, 32)]
    assert shares == sorted(shares) and shares[0] < 0.1 and shares[-1] > 0.5
    two = dit_forward_flops(dit, 13, (8, 8), 32, batch=2)
    assert two.total == 2 * dit_forward_flops(dit, 13, (8, 8), 32).total


def test_timing_helpers():
    calls = []
    times = interleaved({"a": lambda: calls.append("a"), "b": lambda: calls.append("b")}, repeats=3, warmup=1)
    assert calls == ["a", "b", "a", "b", "b", "a", "a", "b"]  # warm-up, then the order rotates
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3} and median([3.0, 1.0, 2.0]) == 2.0
    assert matmul_peak(n=128, repeats=2, warmup=1) > 1e6
