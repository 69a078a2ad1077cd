"""FSDP (``train.strategy=fsdp``) on CPU with 2 gloo processes under torchrun, on a tiny LeRobot v3 dataset the
test writes: 2 processes train like 1 process with the same global batch, sharded checkpoints resume exactly
after SIGKILL and load in a single process, and the bf16 mixed-precision policy keeps float32 master weights.

The run comparisons use ``train.fsdp_param_dtype=float32``: bf16 compute differs from a float32 single process
by bf16 rounding, which no float tolerance covers. bf16 on CPU/gloo is checked by its own test.
"""
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as tdist
import torch.multiprocessing as mp

from sawam import preset
from sawam.formats.lerobot import LeRobotWriter
from sawam.io import read_json, read_safetensors, write_json
from sawam.models import fast_dit
from sawam.models.backbone import dit_forward
from sawam.policy import SAWAMPolicy
from sawam.train import checkpoint as ckpt
from sawam.train import fsdp
from sawam.train.distributed import DistInfo, Parallel
from sawam.train.loop import TRAINER_STATE
from tests.formats.rgbd_episodes import make_episodes
from tests.helpers import MICRO, codec_for, micro_config, synthetic_batch

REPO = Path(__file__).resolve().parents[2]
STEPS = 4
SETS = [f"{k}={list(v) if isinstance(v, tuple) else v}".replace("(", "[").replace(")", "]") for k, v in MICRO.items()]
SETS += ["train.batch_size=4", "train.warmup_steps=2", "train.decay_until=10", "train.checkpoint_every=2",
         "train.val_every=2", "train.val_batches=1", "train.log_every=1", "train.num_workers=0",
         "train.val_fraction=0.25", "train.lr=0.001", "train.grad_accum=2"]
FSDP = ["train.strategy=fsdp", "train.fsdp_param_dtype=float32", "train.grad_checkpointing=true"]


def _env():
    return {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1",
            "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO)])}  # this checkout's sawam first


def _train(dataset, run, procs=1, *extra, steps=STEPS, resume=False):
    where = ["--resume", str(run)] if resume else ["--output-dir", str(run)]
    sets = [a for kv in [*SETS, f"train.max_steps={steps}", *(FSDP if procs > 1 else [])] for a in ("--set", kv)]
    head = [sys.executable] if procs == 1 else [sys.executable, "-m", "torch.distributed.run", "--standalone",
                                                "--nproc-per-node", str(procs)]
    return [*head, "-m", "sawam.cli", "train", "--preset", "tiny", "--data", str(dataset), *where, "--quiet",
            *sets, *extra]


def _run(cmd):
    out = subprocess.run(cmd, env=_env(), cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-4000:]
    return out.stdout


def _step_dir(run, step):
    return ckpt.checkpoint_dir(run, step)


def _grad_norms(run):
    rows = [json.loads(line) for line in (Path(run) / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["grad_norm"] for r in rows if "grad_norm" in r}


def _sharded_model(run, step):
    state = fsdp.read_sharded(_step_dir(run, step))
    return {k[len("model."):]: v for k, v in state.items() if k.startswith("model.")}


def _policy(run):
    return SAWAMPolicy.from_pretrained(Path(run) / "policy").denoiser.state_dict()


def _worst(a, b):
    assert a.keys() == b.keys()
    return max(((a[k] - b[k]).abs().max() / b[k].abs().max().clamp_min(1e-12)).item() for k in a)


def _children(pid: int) -> list[int]:
    """Process ids whose parent is ``pid`` (from /proc: torchrun starts its workers in their own sessions)."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # exited meanwhile
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILL the torchrun agent, then its workers (as a node failure would); waits for the agent."""
    workers = _children(proc.pid)
    for pid in [proc.pid, *workers]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()
    for pid in workers:  # orphaned workers are reaped by init; wait until they are gone
        while Path(f"/proc/{pid}").exists() and "zombie" not in _state(pid):
            time.sleep(0.01)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().split("State:", 1)[1].split("\n", 1)[0].lower()
    except (OSError, IndexError):
        return "gone"


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """1 process; 2-process FSDP; 2-process FSDP killed after its step-2 checkpoint, then resumed to step 4. The tiny
    preset's weight average is on, so the resumes carry it in the sharded optimizer state too."""
    root = tmp_path_factory.mktemp("fsdp")
    data = root / "lift"
    with LeRobotWriter(data, fps=20, rgb_storage="image") as w:
        for ep in make_episodes(4, steps=12, size=32):
            w.add_episode(ep)
    one, two, killed = root / "one", root / "two", root / "killed"
    _run(_train(data, one))
    _run(_train(data, two, 2))
    proc = subprocess.Popen(_train(data, killed, 2, steps=50), env=_env(), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    marker = _step_dir(killed, 2) / "trainer.json"
    try:
        deadline = time.time() + 600
        while not marker.exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
    finally:
        _kill_tree(proc)
    assert marker.exists(), "the 2-process run died before its first checkpoint"
    resumed = _run(_train(data, killed, 2, steps=STEPS, resume=True))  # the killed run was to go to 50
    return {"data": data, "one": one, "two": two, "killed": killed, "resumed": resumed}


def test_two_process_fsdp_matches_one_process(runs):
    one, two = runs["one"], runs["two"]
    manifest = ckpt.verify_checkpoint(_step_dir(two, STEPS), TRAINER_STATE)
    assert manifest["sharded"] == {"world": 2}
    shards = sorted(n for n in manifest["files"] if n.endswith(".safetensors"))
    assert len(shards) == 2 and not (_step_dir(two, STEPS) / "model.safetensors").exists()
    for step in (2, STEPS):
        a = read_safetensors(_step_dir(one, step) / "model.safetensors")
        assert _worst(_sharded_model(two, step), a) < 1e-5
    g1, g2 = _grad_norms(one), _grad_norms(two)
    assert sorted(g1) == sorted(g2) == list(range(1, STEPS + 1))
    assert all(abs(g2[s] - g1[s]) <= 1e-5 * g1[s] for s in g1), (g1, g2)
    exported = SAWAMPolicy.from_pretrained(two / "policy").denoiser.state_dict()
    average = {k[len("optim."):-len(".ema")]: v for k, v in fsdp.read_sharded(_step_dir(two, STEPS)).items()
               if k.startswith("optim.") and k.endswith(".ema")}  # the tiny preset's weight average
    full = _sharded_model(two, STEPS)
    assert average.keys() == full.keys()
    assert all(torch.equal(exported[k], average[k]) for k in full)  # policy/ holds the gathered average


def test_the_weights_average_under_fsdp_equals_one_process(tmp_path):
    """train.ema_decay with 2 FSDP processes: the average kept sharded in the optimizer state, gathered into the
    exported policy and into the sharded checkpoint, equals the one-process run's (checkpoints keep raw weights)."""
    ema, data = ["--set", "train.ema_decay=0.5"], tmp_path / "lift"
    with LeRobotWriter(data, fps=20, rgb_storage="image") as w:
        for ep in make_episodes(4, steps=12, size=32):
            w.add_episode(ep)
    one, two = tmp_path / "one", tmp_path / "two"
    _run(_train(data, one, 1, *ema, steps=2))
    _run(_train(data, two, 2, *ema, steps=2))
    a = SAWAMPolicy.from_pretrained(one / "policy").denoiser.state_dict()
    b = SAWAMPolicy.from_pretrained(two / "policy").denoiser.state_dict()
    assert _worst(b, a) < 1e-5
    raw = _sharded_model(two, 2)
    assert _worst(raw, read_safetensors(_step_dir(one, 2) / "model.safetensors")) < 1e-5
    assert any(not torch.allclose(b[k], raw[k], atol=1e-7) for k in raw)  # the policy is not the raw weights
    state = fsdp.read_sharded(_step_dir(two, 2))
    assert any(k.endswith("ema") for k in state), sorted(state)[:8]  # the average rides in the optimizer shards


def test_fsdp_sigkill_then_resume_continues_exactly(runs):
    assert "resumed" in runs["resumed"]
    a, b = fsdp.read_sharded(_step_dir(runs["two"], STEPS)), fsdp.read_sharded(_step_dir(runs["killed"], STEPS))
    assert a.keys() == b.keys() and any(k.startswith("optim.") for k in a)
    assert all(torch.equal(a[k], b[k]) for k in a)  # weights and AdamW state, bit for bit


def test_one_process_resumes_from_a_sharded_checkpoint(runs, tmp_path):
    """Steps 1-2 under 2-process FSDP, steps 3-4 in one process = 4 steps in one process (float tolerance)."""
    run = tmp_path / "continued"
    shutil.copytree(runs["two"], run)
    shutil.rmtree(_step_dir(run, STEPS))
    out = _run(_train(runs["data"], run, 1, resume=True))
    assert "resumed" in out and "at step 2" in out
    a = read_safetensors(_step_dir(run, STEPS) / "model.safetensors")  # one process writes a full checkpoint
    b = read_safetensors(_step_dir(runs["one"], STEPS) / "model.safetensors")
    assert _worst(a, b) < 1e-5
    assert _worst(_policy(run), _policy(runs["one"])) < 1e-5  # the weight average came along, gathered


def test_fsdp_resumes_a_one_process_checkpoint(runs, tmp_path):
    """The other way round: a full checkpoint (optimizer state keyed by parameter index) resumed by 2-process
    FSDP, steps 3-4 sharded = 4 steps in one process (float tolerance)."""
    run = tmp_path / "sharded_later"
    shutil.copytree(runs["one"], run)
    shutil.rmtree(_step_dir(run, STEPS))
    out = _run(_train(runs["data"], run, 2, resume=True))
    assert "resumed" in out and "at step 2" in out
    assert ckpt.verify_checkpoint(_step_dir(run, STEPS))["sharded"] == {"world": 2}
    b = read_safetensors(_step_dir(runs["one"], STEPS) / "model.safetensors")
    assert _worst(_sharded_model(run, STEPS), b) < 1e-5
    assert _worst(_policy(run), _policy(runs["one"])) < 1e-5  # the weight average came along, sharded


def test_a_corrupt_shard_is_refused_and_the_previous_checkpoint_used(runs, tmp_path):
    run = tmp_path / "corrupt"
    shutil.copytree(runs["two"], run)
    shard = sorted(_step_dir(run, STEPS).glob("*.safetensors"))[1]
    raw = bytearray(shard.read_bytes())
    raw[-1] ^= 0xFF
    shard.write_bytes(bytes(raw))
    point = ckpt.find_resume_point(run, TRAINER_STATE)
    assert point.step == 2 and len(point.refused) == 1 and "checksum mismatch" in point.refused[0].reason
    assert shard.name in point.refused[0].reason


def _micro_policy(cfg):
    torch.manual_seed(0)
    return SAWAMPolicy.build(cfg, codec=codec_for(cfg, synthetic_batch(cfg)))


def _micro_trainable():
    denoiser = _micro_policy(micro_config()).denoiser
    return denoiser, torch.optim.AdamW(denoiser.parameters(), lr=1e-3)


def test_a_single_process_loads_a_sharded_checkpoint_and_refuses_a_mismatch(runs, tmp_path):
    path, manifest = ckpt.find_resume_point(runs["two"], TRAINER_STATE).found
    denoiser, opt = _micro_trainable()
    state = fsdp.load_sharded(path, manifest, denoiser, opt)
    assert state["step"] == STEPS
    saved = fsdp.read_sharded(path)
    assert all(torch.equal(v, saved[f"model.{k}"]) for k, v in denoiser.state_dict().items())
    moments = [s["exp_avg_sq"] for s in opt.state_dict()["state"].values()]
    assert len(moments) == len(list(denoiser.parameters())) and all(m.abs().sum() > 0 for m in moments)
    assert opt.param_groups[0]["lr"] == pytest.approx(read_json(path / "trainer.json")["optimizer"]
                                                      ["param_groups"][0]["lr"])

    other = micro_config(**{"dit.num_layers": 3})
    wider = _micro_policy(other).denoiser
    with pytest.raises(ckpt.CheckpointError, match="missing from the checkpoint.*transformer_blocks.2"):
        fsdp.load_sharded(path, manifest, wider, torch.optim.AdamW(wider.parameters()))

    stray = tmp_path / "stray"
    shutil.copytree(path, stray)
    shutil.copy(stray / sorted(n for n in manifest["files"] if n.endswith(".safetensors"))[0],
                stray / "shard-00003-model-00001-of-00001.safetensors")
    with pytest.raises(ckpt.CheckpointError, match="shard-00003.*differ from trainer.json"):
        fsdp.load_sharded(stray, manifest, *_micro_trainable())


def test_sharded_save_and_load_round_trip_in_one_process(tmp_path):
    """The layout without a process group: verifies, restores weights and AdamW state bit for bit, and a second
    save of the same step moves the first aside instead of overwriting it."""
    denoiser, opt = _micro_trainable()
    for _ in range(2):  # some AdamW state to save
        sum(p.pow(2).mean() for p in denoiser.parameters()).backward()
        opt.step()
        opt.zero_grad()
    state = {"step": 5, "scheduler": {"last_epoch": 5}, "rng": [ckpt.rng_state()]}
    path = fsdp.save_sharded(tmp_path, 5, denoiser, opt, state)
    manifest = ckpt.verify_checkpoint(path, TRAINER_STATE)
    assert manifest["sharded"] == {"world": 1} and list(manifest["files"]) == [
        "shard-00001-model-00001-of-00001.safetensors"]
    fresh, fresh_opt = _micro_trainable()
    assert fsdp.load_sharded(path, manifest, fresh, fresh_opt)["step"] == 5
    a, b = denoiser.state_dict(), fresh.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    sa, sb = opt.state_dict()["state"], fresh_opt.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[i][n], sb[i][n]) for i in sa for n in sa[i])
    assert fresh_opt.param_groups[0]["betas"] == opt.param_groups[0]["betas"]
    fsdp.save_sharded(tmp_path, 5, denoiser, opt, state)
    assert (tmp_path / ckpt.ASIDE / path.name / "trainer.json").is_file()


# ---------------------------------------------------------------------------------------------- bf16
def _dit_inputs(dit):
    """``x B,C,T,h,w``, ``timestep B,T``, ``cond_mask B,1,T,h,w``, ``text B,L,D`` for ``dit`` (B=1)."""
    c = dit.config
    d_text = c.crossattn_proj_in_channels if c.use_crossattn_projection else c.text_embed_dim
    return torch.randn(1, c.in_channels - 1, 2, 4, 4), torch.rand(1, 2), torch.zeros(1, 1, 2, 4, 4), \
        torch.randn(1, 3, d_text)


def _bf16_worker(rank: int, world: int, store: str, out: str) -> None:
    torch.set_num_threads(1)
    tdist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=world)
    try:
        cfg = micro_config()
        policy = _micro_policy(cfg)
        batch = synthetic_batch(cfg, batch=2, seed=rank)
        seeds = [10 * rank, 10 * rank + 1]
        ref_loss, _ = policy.compute_loss(batch, sample_seeds=seeds)  # float32, unsharded, this rank's half
        ref_loss.backward()
        ref_grad = policy.denoiser.dit.proj_out.weight.grad.clone()
        policy.zero_grad(set_to_none=True)
        tdist.all_reduce(ref_grad)
        ref_grad /= world

        par = Parallel(DistInfo(rank, world), "fsdp", "bfloat16", "float32")
        model = par.wrap(policy)
        seen = {}

        block_part = fast_dit._block  # what each block's FSDP method runs, inside its all-gather

        def recording_block(block, *args):
            seen["block_weight"] = str(block.ff.net[0].proj.weight.dtype)
            return block_part(block, *args)

        fast_dit._block = recording_block
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
        with torch.no_grad():
            seen["dit_out"] = str(dit_forward(model.dit, *_dit_inputs(model.dit)).dtype)  # the DiT's own output
        loss, _ = policy.compute_loss(batch, sample_seeds=seeds, denoiser=model)
        loss.backward()
        w = model.dit.proj_out.weight
        grad = w.grad.full_tensor()
        opt.step()
        exp_avg = opt.state[w]["exp_avg"]
        res = {"loss": loss.item(), "ref_loss": ref_loss.item(), "loss_dtype": str(loss.dtype), **seen,
               "param_dtype": str(w.dtype), "local_rows": w.to_local().shape[0], "rows": w.shape[0],
               "grad_dtype": str(w.grad.dtype), "exp_avg_dtype": str(exp_avg.dtype),
               "grad_cos": torch.nn.functional.cosine_similarity(grad.flatten(), ref_grad.flatten(), dim=0).item(),
               "grad_rel": ((grad - ref_grad).norm() / ref_grad.norm()).item()}
        write_json(Path(out) / f"rank{rank}.json", res)
    finally:
        tdist.destroy_process_group()


def test_fsdp_bf16_mixed_precision_on_cpu_gloo(tmp_path):
    """bf16 parameters and compute, float32 gradient reduction, master weights and AdamW state, float32 DiT output;
    the loss and the averaged gradient are the float32 ones to bf16 precision."""
    mp.spawn(_bf16_worker, args=(2, str(tmp_path / "store"), str(tmp_path)), nprocs=2, join=True)
    for rank in range(2):
        r = read_json(tmp_path / f"rank{rank}.json")
        assert r["block_weight"] == "torch.bfloat16" and r["dit_out"] == "torch.float32", r
        assert r["loss_dtype"] == r["param_dtype"] == r["grad_dtype"] == r["exp_avg_dtype"] == "torch.float32", r
        assert r["local_rows"] * 2 == r["rows"]
        gap = abs(r["loss"] - r["ref_loss"]) / abs(r["ref_loss"])
        assert 1e-6 < gap < 5e-3, r  # bf16 rounding happened, and only that (measured: 1e-4 to 2e-4)
        assert r["grad_cos"] > 0.999 and r["grad_rel"] < 3e-2, r  # measured: 0.99999, 5e-3


# ---------------------------------------------------------------------------------------------- config
def test_paper_presets_train_with_fsdp_bf16_and_activation_checkpointing():
    for name in ("libero", "robocasa", "ur5-keystep"):
        t = preset(name).train
        assert (t.strategy, t.grad_checkpointing, t.fsdp_param_dtype, t.fsdp_reduce_dtype) == \
            ("fsdp", True, "bfloat16", "float32"), name
    assert preset("tiny").train.strategy == "ddp"
    with pytest.raises(ValueError, match=re.escape("train.fsdp_param_dtype: expected one of 'bfloat16', 'float32', got 'float16'")):
        preset("tiny").replace(**{"train.fsdp_param_dtype": "float16"})
    with pytest.raises(ValueError, match="train.fsdp_reduce_dtype"):
        preset("tiny").replace(**{"train.fsdp_reduce_dtype": "fp32"})
