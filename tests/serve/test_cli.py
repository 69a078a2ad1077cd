"""--dtype of sawam serve / eval / predict: the DiT's inference precision through SAWAMPolicy.for_inference."""
import torch

from sawam.cli import build_parser, main
from sawam.serve.cli import build_app
from sawam.sim.cli import _eval_policy
from sawam.sim.episode import PolicyFolder


def _serve(*flags):
    return build_app(build_parser().parse_args(["serve", "--preset", "tiny", "--device", "cpu", *flags]))


def test_serve_dtype_auto_is_fp32_on_cpu_and_bf16_when_asked():
    assert _serve().state.service.policy.inference_dtype == torch.float32
    assert _serve("--dtype", "bf16").state.service.policy.inference_dtype == torch.bfloat16


def test_predict_refuses_fp16_on_the_cpu_with_exit_2(capsys):
    assert main(["predict", "--preset", "tiny", "--device", "cpu", "--dtype", "fp16"]) == 2
    assert "fp16 needs a CUDA device" in capsys.readouterr().err


def test_eval_places_a_policy_folder_on_the_device_at_the_dtype():
    parse = lambda *f: build_parser().parse_args(["eval", "--task", "Lift", *f])
    assert _eval_policy(parse("--policy", "runs/p")) == "runs/p"  # the CPU default: as before
    assert _eval_policy(parse("--policy", "expert", "--device", "cuda")) == "expert"
    assert _eval_policy(parse("--policy", "runs/p", "--device", "cuda")) == PolicyFolder("runs/p", "cuda", "auto")
    assert _eval_policy(parse("--policy", "runs/p", "--dtype", "bf16")) == PolicyFolder("runs/p", "cpu", "bf16")
