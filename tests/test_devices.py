"""sawam.devices: the device-aware finite check, the inference dtype policy of --dtype, TF32 and autocast-off."""
import pytest
import torch

from sawam.config import INFERENCE_DTYPE_CHOICES
from sawam.devices import DTYPE_NAMES, check_finite, enable_tf32, has_values, inference_dtype, no_autocast


def test_finite_check_names_the_field_on_cpu_and_is_skipped_on_meta():
    check_finite(torch.ones(3), "proprio")
    with pytest.raises(ValueError, match="proprio: contains NaN or inf"):
        check_finite(torch.tensor([1.0, float("inf")]), "proprio")
    assert not has_values(torch.empty(3, device="meta")) and has_values(torch.empty(3))
    check_finite(torch.empty(3, device="meta"), "proprio")  # shapes only: nothing to read


def test_auto_is_bf16_on_cuda_and_fp32_on_cpu():
    assert tuple(DTYPE_NAMES) == INFERENCE_DTYPE_CHOICES[1:]
    assert inference_dtype("auto", "cuda") == inference_dtype("auto", torch.device("cuda", 3)) == torch.bfloat16
    assert inference_dtype("auto", "cpu") == torch.float32
    assert inference_dtype("bf16", "cpu") == torch.bfloat16 and inference_dtype("fp16", "cuda:0") == torch.float16
    with pytest.raises(ValueError, match="fp16 needs a CUDA device"):
        inference_dtype("fp16", "cpu")
    with pytest.raises(ValueError, match="--dtype: expected one of"):
        inference_dtype("float8", "cuda")


def test_tf32_is_left_alone_off_cuda_and_autocast_is_turned_off():
    before = torch.get_float32_matmul_precision()
    assert enable_tf32("cpu") is False and torch.get_float32_matmul_precision() == before
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with no_autocast("cpu"):
            assert not torch.is_autocast_enabled("cpu")
        assert torch.is_autocast_enabled("cpu")
    with no_autocast("meta"):  # no autocast on meta: nothing to turn off
        pass


def test_one_tokenizer_precision_per_device_whatever_the_callers_autocast():
    """bfloat16 on CUDA, float32 elsewhere (the rule is a function of the device type: no GPU needed to check
    it); the context it gives overrides a caller's autocast either way (checked with CPU autocast)."""
    import torch

    from sawam.devices import encode_autocast, encode_dtype

    assert (encode_dtype("cuda:3"), encode_dtype("cpu"), encode_dtype("meta")) == ("bfloat16", "float32", "float32")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with encode_autocast("cpu"):
            assert not torch.is_autocast_enabled("cpu")
            assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32
    with encode_autocast("cpu", "bfloat16"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
    with encode_autocast("meta"):  # nothing to turn off on meta
        pass
    with pytest.raises(ValueError, match=r"encode dtype must be one of \['float32', 'bfloat16'\], got 'fp16'"):
        encode_autocast("cpu", "fp16")
