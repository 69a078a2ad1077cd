"""sawam.inference.ChunkSampler on a real micro policy: the noise streams, per-sample generators, buffers,
the conditioning sequence, the sampler loop and the read-out, called directly (not through predict_chunk)."""
import contextlib

import pytest
import torch

from sawam import SAWAMPolicy
from sawam.diffusion import karras_sigmas
from sawam.inference import ChunkSampler, InferenceBuffers
from sawam.layout import tile
from sawam.observation import Observation
from tests.helpers import codec_for, micro_config, synthetic_batch


@pytest.fixture(scope="module")
def policy():
    cfg = micro_config()
    return SAWAMPolicy.build(cfg, codec=codec_for(cfg, synthetic_batch(cfg, batch=2))).eval()


@pytest.fixture(scope="module")
def inputs(policy):
    """``(pixels {slot: B,3,H,W}, proprio B,P normalised, text B,L,D)`` of a batch of 2, as predict_chunk makes them."""
    obs = Observation.from_mapping(synthetic_batch(policy.cfg, batch=2, future=False), meta=policy.metadata)
    pix = policy.input_transform.pixels(obs, device=policy.device)
    proprio = policy.input_transform.proprio(torch.as_tensor(obs.proprio))
    return pix, proprio, policy.text(list(obs.instruction), policy.device)


def _row(inputs, i):
    pix, proprio, text = inputs
    return {k: v[i:i + 1] for k, v in pix.items()}, proprio[i:i + 1], text[i:i + 1]


def _sampler(policy) -> ChunkSampler:
    return ChunkSampler(policy.layout, policy.latent_frame_shape, policy.cfg.diffusion, policy.encoder, seed=3)


def test_batched_call_with_per_sample_generators_equals_per_sample_calls(policy, inputs):
    sampler = _sampler(policy)
    gens = [torch.Generator().manual_seed(40 + i) for i in range(2)]
    with torch.inference_mode():
        both, _ = sampler.sample(policy.denoiser, *inputs, generator=gens, num_steps=4)
        for i in range(2):
            alone, _ = sampler.sample(policy.denoiser, *_row(inputs, i), generator=[torch.Generator().manual_seed(40 + i)],
                                      num_steps=4)
            assert (both[i:i + 1] - alone).abs().max() < 1e-5  # the DiT's batch-size rounding, not the noise
        other, _ = sampler.sample(policy.denoiser, *inputs, generator=[torch.Generator().manual_seed(7)] * 2,
                                  num_steps=4)
    assert not torch.allclose(both, other, atol=1e-3)
    # the noise itself is bit for bit what each sample draws alone
    noise = sampler.draw_noise(torch.empty(2, 5), generator=[torch.Generator().manual_seed(40 + i) for i in range(2)])
    for i in range(2):
        assert torch.equal(noise[i], sampler.draw_noise(torch.empty(1, 5), generator=[torch.Generator().manual_seed(40 + i)])[0])


def test_sample_and_outputs_are_what_predict_chunk_returns(policy, inputs):
    obs = synthetic_batch(policy.cfg, batch=2, future=False)
    with torch.inference_mode():
        x0, raw = policy.sampler.sample(policy.denoiser, *inputs, seed=5)
        out = policy.sampler.outputs(x0, raw, True, policy.output_transform, policy.codec)
    ref = policy.predict_chunk(obs, seed=5, return_future=True, crop=False)  # the inputs are uncropped
    assert set(out) == set(ref) == {"actions", "value", "future_rgb", "future_depth", "future_proprio"}
    assert torch.equal(out["actions"], ref["actions"]) and torch.equal(out["value"], ref["value"])
    assert all(torch.equal(out["future_depth"][c], ref["future_depth"][c]) for c in policy.cfg.policy.cameras)
    assert x0.shape == (2, *policy.latent_frame_shape[:1], len(policy.layout), *policy.latent_frame_shape[1:])
    images = [s.index for s in policy.layout.conditioning if s.is_image]
    assert raw.shape[2] == policy.layout.num_conditioning and images
    assert torch.equal(x0[:, :, images], raw[:, :, images])  # the conditioning images come back clean


def test_the_noise_stream_restarts_and_seeded_draws_leave_it_alone(policy):
    sampler = _sampler(policy)  # default seed 3
    first = torch.randn(4, generator=sampler.noise_stream())
    second = torch.randn(4, generator=sampler.noise_stream())
    assert not torch.equal(first, second)  # the stream advanced
    sampler.restart()
    assert torch.equal(torch.randn(4, generator=sampler.noise_stream()), first)
    torch.randn(4, generator=sampler.noise_stream(11))  # a seeded draw: a fresh generator
    assert torch.equal(torch.randn(4, generator=sampler.noise_stream()), second)
    assert torch.equal(torch.randn(4, generator=sampler.noise_generator()), first)  # the default seed's draw
    sampler.restart(9)
    assert torch.equal(torch.randn(4, generator=sampler.noise_stream()), torch.randn(4, generator=sampler.noise_generator(9)))
    with pytest.raises(ValueError, match="seed or generator, not both"):
        sampler.draw_noise(torch.empty(2, 3), seed=1, generator=torch.Generator())
    with pytest.raises(ValueError, match="one torch.Generator or 2 of them"):
        sampler.draw_noise(torch.empty(2, 3), generator=[torch.Generator()])


def test_conditioning_is_the_packed_prefix_in_a_reused_buffer(policy, inputs):
    sampler = _sampler(policy)
    pix, proprio, _ = inputs
    with torch.inference_mode():
        cond, raw = sampler.conditioning(pix, proprio)
        again, _ = sampler.conditioning(pix, proprio)
        n = policy.layout.num_conditioning
        packed = policy.pack_sequence(policy.encoder.encode_sequence(pix, n), {"proprio": proprio})
    assert again.data_ptr() == cond.data_ptr()  # one buffer per batch size
    assert (cond - packed).abs().max() < 1e-5  # channels-last VAE input on CPU: rounding only
    assert torch.equal(cond[:, :, policy.layout.index("proprio")], tile(proprio, policy.latent_frame_shape))
    assert cond[:, :, n:].abs().max() == 0.0  # the denoised slots are zero
    assert raw.shape == (2, policy.latent_frame_shape[0], n, *policy.latent_frame_shape[1:])


def test_buffers_are_built_per_device_kept_and_cleared(policy):
    sampler = _sampler(policy)
    assert not sampler.has_buffers
    bufs = sampler.buffers(torch.device("cpu"))
    assert sampler.has_buffers and sampler.buffers(torch.device("cpu")) is bufs
    sigmas, per = bufs.schedule(5, 3)
    d = policy.cfg.diffusion
    assert torch.equal(sigmas, karras_sigmas(5, d.sigma_min, d.sigma_max, d.rho))
    assert bufs.schedule(5, 3)[1] is per and all(v.shape == (3,) and (v == s).all() for s, v in per.items())
    assert torch.equal(bufs.cond_frames, ~policy.layout.target_frames())
    first = bufs.cond(1)
    for b in range(2, InferenceBuffers.MAX_ENTRIES + 2):  # one entry per batch size, the oldest dropped
        bufs.cond(b)
    assert bufs.cond(1) is not first and bufs.cond(1).shape[0] == 1
    sampler.clear()
    assert not sampler.has_buffers and sampler.buffers(torch.device("cpu")) is not bufs


def test_inference_dtype_sets_the_autocast(policy):
    sampler = _sampler(policy)
    assert sampler.dtype == torch.float32 and isinstance(sampler.autocast(torch.device("cpu")), contextlib.nullcontext)
    sampler.set_dtype(torch.bfloat16)
    ctx = sampler.autocast(torch.device("cpu"))
    assert isinstance(ctx, torch.autocast) and ctx.fast_dtype == torch.bfloat16
    sampler.set_dtype(None)
    assert sampler.dtype == torch.float32
    with pytest.raises(ValueError, match="inference dtype must be float32, bfloat16 or float16"):
        sampler.set_dtype(torch.int8)


def test_decoding_future_depth_without_a_codec_names_the_slots(policy, inputs):
    with torch.inference_mode():
        x0, raw = policy.sampler.sample(policy.denoiser, *inputs, seed=0, num_steps=2)
        with pytest.raises(ValueError, match=r"future depth slots \['future_depth/.*need a depth codec"):
            policy.sampler.decode_future(x0, raw, policy.output_transform, None)
        out = policy.sampler.outputs(x0, raw, False, policy.output_transform, None)  # no future: no codec needed
    assert set(out) == {"actions", "value"} and out["actions"].shape == (2, 8, 7)
