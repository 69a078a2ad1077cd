"""predict_chunk: the fast path against the straightforward path (Cosmos-Policy's default), one run.

    .venv/bin/python benchmarks/bench_inference.py [--preset tiny] [--threads 1] [--repeats 21] [--compile]

Cases, timed round-robin on the same policy, observation and seed (medians; ratios from this run, also
as the median of the per-round ratios, which pairs measurements taken under the same load):

* straightforward, Cosmos default: every call encodes the whole slot sequence (future image slots =
  copies of the current images, vector slots = black images) with contiguous VAE input and decodes the
  future RGB-D (``sawam.perf._straightforward_predict_chunk``);
* straightforward, same VAE layout: the same with the VAE input layout of the fast path (isolates what
  is computed from how the kernels run), with and without the future decoding;
* fast: ``policy.predict_chunk`` (prefix only, cached constants, no decoding), also with
  ``return_future``, with contiguous VAE input (the channels-last contribution), with diffusers' own DiT
  forward (``denoiser.reference_dit``: the DiT before sawam's fused forward), with bf16 autocast, and with
  ``--compile`` compiled (``policy.compile()``: the denoiser; with ``tokenizer=True`` also the VAE). Compile
  time: the first call from an empty inductor cache (this process) and from the persistent cache a first
  run left (a fresh process, ``--compile-probe``).

Every path runs sawam's fused DiT forward unless stated: the straightforward paths do the same DiT work as
the fast path, so their ratio is what the fast path computes differently.

Both tokenizer modes: ``independent`` (the preset's) and ``sequence`` (Cosmos-Policy's causal clip).
Then, instrumented (forward hooks and a timer around the DiT forward, separate repeats): the share of
predict_chunk wall time spent in the DiT forward, the denoiser's preconditioning around it, the sampler's
arithmetic between steps, the VAE encoder and decoder, and the rest. Actions are checked for equality (fp32)
or reported as the max deviation (bf16, other layouts, compiled).
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import common  # noqa: F401  (sys.path, offline env)
import torch
from common import (
    build_policy,
    command_line,
    machine,
    machine_line,
    ms,
    parse_ints,
    set_threads,
    synthetic_obs,
    table,
    update_markdown,
    write_json,
)

import sawam.models.denoiser as denoiser_module
import sawam.policy as policy_module
from sawam import preset
from sawam.compiling import ENV as COMPILE_CACHE_ENV
from sawam.perf import ModuleTimer, _straightforward_predict_chunk, interleaved, median

REF = "straightforward, Cosmos default (full encode + decode)"
REF_SAME = "straightforward, same VAE layout (full encode + decode)"


def cases_for(policy, obs, mode: str, args) -> dict:
    def fast(**kw):
        return lambda: policy.predict_chunk(obs, seed=0, **kw)

    def with_attr(fn, name, value, obj=policy):
        def run():
            old = getattr(obj, name)
            setattr(obj, name, value)
            try:
                return fn()
            finally:
                setattr(obj, name, old)
        return run

    c = {}
    if mode == "independent":
        c[REF] = lambda: _straightforward_predict_chunk(policy, obs, seed=0, channels_last=False)
    c[REF_SAME] = lambda: _straightforward_predict_chunk(policy, obs, seed=0)
    c["straightforward, same VAE layout, no decode"] = lambda: _straightforward_predict_chunk(
        policy, obs, seed=0, return_future=False)
    c["fast + future decode"] = fast(return_future=True)
    c["fast"] = fast()
    if mode == "independent":
        c["fast, contiguous VAE input"] = with_attr(fast(), "channels_last", False, obj=policy.encoder)
        c["fast, diffusers' DiT forward"] = with_attr(fast(), "reference_dit", True, policy.denoiser)
    if not args.no_bf16:
        c["fast, bf16 autocast (DiT)"] = with_attr(fast(), "_inference_dtype", torch.bfloat16)
    return c


def dit_forward_case(policy, obs):
    """One denoiser call at the chunk's shapes (what a denoising step costs), for share-of-wall-time estimates."""
    lay = policy.layout
    c, h, w = policy.latent_frame_shape
    b = next(iter(obs["rgb"].values())).shape[0]
    x = torch.randn(b, c, len(lay), h, w, generator=torch.Generator().manual_seed(0))
    text = policy.text(obs["instruction"], policy.device)
    sigma, cond_frames = torch.full((b,), 10.0), ~lay.target_frames()

    @torch.inference_mode()
    def run():
        return policy.denoiser(x, sigma, x, cond_frames, text)
    return run


COMPILED = {"fast, compiled denoiser": False, "fast, compiled denoiser + VAE": True}


def compiled_cases(policy, obs, args) -> tuple[dict, dict, dict, dict]:
    """Compiled copies (compiling is in place, so the eager policy stays eager): chunk cases, their DiT-step
    components, first-call seconds here (an empty inductor cache unless ``--warm-compile-cache``) and in a fresh
    process on the cache this one filled (``--compile-probe``)."""
    out, comp, secs, warm = {}, {}, {}, {}
    if not args.warm_compile_cache:  # first-call times as a new machine sees them: an empty cache
        os.environ[COMPILE_CACHE_ENV] = tempfile.mkdtemp(prefix="sawam-inductor-")
    for label, tok in COMPILED.items():
        pol = copy.deepcopy(policy).compile(tokenizer=tok)
        t0 = time.perf_counter()
        pol.predict_chunk(obs, seed=0)
        secs[label] = time.perf_counter() - t0
        warm[label] = _warm_compile(args, tok)
        out[label] = (lambda p: (lambda: p.predict_chunk(obs, seed=0)))(pol)
        step = dit_forward_case(pol, obs)
        step()
        comp[label] = step
    return out, comp, secs, warm


def _warm_compile(args, tokenizer: bool) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--compile-probe", "--preset", args.preset, "--batch",
           str(args.batch), "--threads", args.threads.split(",")[0]] + (["--probe-tokenizer"] if tokenizer else [])
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout  # inherits the cache env
    return json.loads(out.strip().splitlines()[-1])


def probe_compile(args) -> int:
    """The fresh process of the warm-cache measurement: the same policy and observation, compiled; seconds of
    the first (compiling) call and of a second one, as JSON."""
    set_threads(parse_ints(args.threads)[0])
    cfg = preset(args.preset)
    obs = synthetic_obs(cfg, args.batch)
    policy = build_policy(cfg, obs).compile(tokenizer=args.probe_tokenizer)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        policy.predict_chunk(obs, seed=0)
        times.append(time.perf_counter() - t0)
    print(json.dumps({"first_call_s": times[0], "second_call_s": times[1]}))
    return 0


def speedup(times: dict, med: dict, base: str, k: str) -> str:
    """Ratio of the medians, and in brackets the median of the per-round ratios."""
    paired = median(a / b for a, b in zip(times[base], times[k]))
    return f"{med[base] / med[k]:.2f}x ({paired:.2f}x)"


@contextlib.contextmanager
def _timed(targets: dict[str, tuple[object, str]], seconds: dict[str, float]):
    """Accumulate the wall time of module-level functions ``owner.name`` into ``seconds[label]`` (outermost)."""
    saved = [(owner, name, getattr(owner, name)) for owner, name in targets.values()]
    for label, (owner, name, fn) in zip(targets, saved):
        @functools.wraps(fn)
        def timed(*a, _fn=fn, _label=label, **k):
            t0 = time.perf_counter()
            try:
                return _fn(*a, **k)
            finally:
                seconds[_label] += time.perf_counter() - t0
        setattr(owner, name, timed)
    try:
        yield
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)


def breakdown(policy, obs, repeats: int, **kw) -> dict[str, float]:
    """Median shares of predict_chunk wall time (eager policy): the DiT forward, the denoiser's preconditioning
    around it, the sampler's arithmetic between the steps, the VAE encoder and decoder, and the rest."""
    mods = {"denoiser": policy.denoiser, "vae_encoder": policy.tokenizer.vae.encoder,
            "vae_decoder": policy.tokenizer.vae.decoder}
    funcs = {"dit_forward": (denoiser_module, "dit_forward"), "sampler": (policy_module, "sample_2ab")}
    parts = ("dit", "preconditioning", "sampler_arithmetic", "vae_encoder", "vae_decoder", "other")
    shares: dict[str, list[float]] = {k: [] for k in parts}
    walls = []
    seconds = dict.fromkeys(funcs, 0.0)
    with ModuleTimer(mods) as timer, _timed(funcs, seconds):
        policy.predict_chunk(obs, seed=0, **kw)
        for _ in range(repeats):
            timer.reset()
            seconds.update(dict.fromkeys(funcs, 0.0))
            t0 = time.perf_counter()
            policy.predict_chunk(obs, seed=0, **kw)
            wall = time.perf_counter() - t0
            walls.append(wall)
            t = {**timer.seconds, **seconds}
            got = {"dit": t["dit_forward"], "preconditioning": t["denoiser"] - t["dit_forward"],
                   "sampler_arithmetic": t["sampler"] - t["denoiser"], "vae_encoder": t["vae_encoder"],
                   "vae_decoder": t["vae_decoder"]}
            got["other"] = wall - t["sampler"] - t["vae_encoder"] - t["vae_decoder"]
            for k in parts:
                shares[k].append(got[k] / wall)
    return {**{k: median(v) for k, v in shares.items()}, "wall_s": median(walls)}


def breakdown_line(shares: dict, shares_future: dict, repeats: int) -> str:
    def pct(d, keys):
        return ", ".join(f"{label} {d[k]:.1%}" for k, label in keys)
    keys = [("dit", "DiT forward"), ("preconditioning", "denoiser preconditioning"),
            ("sampler_arithmetic", "sampler arithmetic between steps"), ("vae_encoder", "VAE encoder"),
            ("other", "other (pixels, crop, conditioning assembly, text, outputs)")]
    return (f"Where the time goes (fast path, eager, hooks and timers, median over {repeats}): "
            f"{pct(shares, keys)} of {ms(shares['wall_s'])} ms; with future decoding: "
            f"{pct(shares_future, keys[:4] + [('vae_decoder', 'VAE decoder'), keys[4]])}.")


def compare_threads(policy, obs, counts: list[int], repeats: int) -> tuple[dict, str]:
    """Fast and straightforward paths at several thread counts, all in one round-robin (the thread count is
    set inside each case), so the thread ratios come from one run under the same load."""
    def at(n, fn):
        def run():
            torch.set_num_threads(n)
            return fn()
        return run

    cases = {}
    for n in counts:
        cases[f"fast, {n} thread(s)"] = at(n, lambda: policy.predict_chunk(obs, seed=0))
        cases[f"straightforward (Cosmos default), {n} thread(s)"] = at(
            n, lambda: _straightforward_predict_chunk(policy, obs, seed=0, channels_last=False))
    times = interleaved(cases, repeats, warmup=1)
    med = {k: median(v) for k, v in times.items()}
    rows = []
    for n in counts:
        f, r = med[f"fast, {n} thread(s)"], med[f"straightforward (Cosmos default), {n} thread(s)"]
        f1 = med[f"fast, {counts[0]} thread(s)"]
        rows.append([n, ms(f), ms(r), f"{r / f:.2f}x", f"{f1 / f:.2f}x"])
    text = table(["threads", "fast ms", "straightforward (Cosmos default) ms", "speed-up",
                  f"fast: {counts[0]}-thread time / this"], rows)
    return {"median_s": med, "all_s": times}, text


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--threads", default="1", help="comma-separated torch thread counts, e.g. 1,2")
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--repeats-sequence", type=int, default=7, help="repeats in sequence mode (slow VAE)")
    ap.add_argument("--modes", default="independent,sequence")
    ap.add_argument("--compile", action="store_true",
                    help="also time torch.compile'd copies, independent mode (minutes to compile)")
    ap.add_argument("--warm-compile-cache", action="store_true",
                    help="with --compile: keep sawam's persistent cache (default: a fresh one, cold compile)")
    ap.add_argument("--compile-probe", action="store_true", help=argparse.SUPPRESS)  # the warm-cache subprocess
    ap.add_argument("--probe-tokenizer", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--no-bf16", action="store_true")
    ap.add_argument("--compare-threads", default=None,
                    help="e.g. 1,2: only time fast vs straightforward at these thread counts, in one round-robin")
    ap.add_argument("--no-write", action="store_true", help="do not update BENCHMARKS.md / benchmarks/results")
    args = ap.parse_args()
    if args.compile_probe:
        return probe_compile(args)

    base = preset(args.preset)
    if args.compare_threads:
        counts = parse_ints(args.compare_threads)
        set_threads(counts[0])
        info = machine()
        obs = synthetic_obs(base, args.batch)
        policy = build_policy(base, obs)
        res, text = compare_threads(policy, obs, counts, args.repeats)
        body = "\n\n".join([f"Command: `{command_line()}`", f"Machine: {machine_line(info)}.",
                             f"Tokenizer mode `{base.tokenizer.mode}`, batch {args.batch}; medians over {args.repeats} "
                             "round-robin repeats, every thread count in the same round-robin.", text])
        print(body)
        if not args.no_write:
            write_json("inference-threads", {"machine": info, "command": command_line(), **res})
            update_markdown("inference-threads", body)
        return 0
    results, sections = {"machine": None, "command": command_line(), "runs": []}, []
    for threads in parse_ints(args.threads):
        set_threads(threads)
        info = machine()
        results["machine"] = info
        for mode in [m for m in args.modes.split(",") if m]:
            cfg = base.replace(**{"tokenizer.mode": mode}) if mode != base.tokenizer.mode else base
            obs = synthetic_obs(cfg, args.batch)
            policy = build_policy(cfg, obs)
            cases = cases_for(policy, obs, mode, args)
            compile_s, warm_s, steps = {}, {}, {"fast": dit_forward_case(policy, obs)}
            if args.compile and mode == "independent":  # (the causal clip's chunked VAE recompiles per chunk)
                extra, comp, compile_s, warm_s = compiled_cases(policy, obs, args)
                cases.update(extra)
                steps.update(comp)
            repeats = args.repeats if mode == "independent" else args.repeats_sequence
            print(f"[{mode}, {threads} thread(s)] timing {len(cases)} cases x {repeats} ...", file=sys.stderr)
            times = interleaved({**cases, **{f"step: {k}": v for k, v in steps.items()}}, repeats, warmup=1)
            med = {k: median(v) for k, v in times.items()}
            n_steps = cfg.diffusion.num_steps
            step_share = {k: n_steps * med.pop(f"step: {k}") / med[k] for k in steps}
            # correctness, same seed
            fast = policy.predict_chunk(obs, seed=0)["actions"]
            ref_same = _straightforward_predict_chunk(policy, obs, seed=0)["actions"]
            checks = {"fast == straightforward (same VAE layout), fp32": bool(torch.equal(fast, ref_same))}
            if mode == "independent":
                ref = _straightforward_predict_chunk(policy, obs, seed=0, channels_last=False)["actions"]
                checks["max |fast - Cosmos default|"] = float((fast - ref).abs().max())
            if not args.no_bf16:
                policy.set_inference_dtype(torch.bfloat16)
                low = policy.predict_chunk(obs, seed=0)["actions"]
                checks["bf16 == straightforward bf16"] = bool(torch.equal(
                    low, _straightforward_predict_chunk(policy, obs, seed=0)["actions"]))
                policy.set_inference_dtype(None)
                checks["max |bf16 - fp32| (actions in [-1,1])"] = float((low - fast).abs().max())
            for label in compile_s:
                checks[f"max |{label} - eager|"] = float((cases[label]()["actions"] - fast).abs().max())
            shares = breakdown(policy, obs, repeats)
            shares_future = breakdown(policy, obs, max(3, repeats // 2), return_future=True)
            ref_key = REF if mode == "independent" else REF_SAME
            run = {"mode": mode, "threads": threads, "median_s": med, "all_s": times, "checks": checks,
                   "dit_share": shares, "dit_share_future": shares_future, "compile_s": compile_s,
                   "compile_warm_probe": warm_s,
                   "dit_share_from_step_timing": step_share,
                   "slots": len(policy.layout), "conditioning_slots": policy.layout.num_conditioning}
            results["runs"].append(run)
            rows = [(k, ms(v), speedup(times, med, ref_key, k), speedup(times, med, REF_SAME, k)) for k, v in med.items()]
            run["speedup_paired"] = {k: median(a / b for a, b in zip(times[ref_key], times[k])) for k in med}
            lines = [f"**tokenizer mode `{mode}`, {threads} thread(s)**: {len(policy.layout)} slots, "
                     f"{policy.layout.num_conditioning} conditioning; batch {args.batch}; "
                     f"{cfg.diffusion.num_steps} denoising steps; medians over {repeats} round-robin repeats.", "",
                     table(["case", "median ms", f"speed-up vs {'Cosmos default' if mode == 'independent' else 'straightforward'}"
                            " (paired)", "speed-up vs same layout (paired)"], rows), "",
                     "Speed-ups: ratio of the medians, and in brackets the median over rounds of the ratio within a "
                     "round (cases of one round run back to back, so this pairs them under the same load).", ""]
            lines.append(breakdown_line(shares, shares_future, repeats) + f" Cross-check without hooks, {n_steps} x "
                         "a denoising step (the denoiser at the chunk's shapes) timed alone in the same round-robin / "
                         "chunk: " + ", ".join(f"{k} {v:.1%}" for k, v in step_share.items()) + ".")
            lines.append("Checks: " + "; ".join(f"{k}: {v:.2e}" if isinstance(v, float) else f"{k}: {v}"
                                                for k, v in checks.items()) + ".")
            if compile_s:
                lines.append("Compile time, first call of `policy.compile()`d copies (" + (
                    "sawam's persistent cache as found" if args.warm_compile_cache else "an empty inductor cache")
                    + "; the denoiser + VAE copy reuses the denoiser's kernels) / the same in a fresh process on "
                    "the cache this run filled (what every later run on this machine pays): " + ", ".join(
                        f"{k} {v:.0f} s / {warm_s[k]['first_call_s']:.1f} s" for k, v in compile_s.items()) + ".")
            sections.append("\n".join(lines))
            print("\n".join(lines) + "\n")

    body = "\n\n".join([f"Command: `{results['command']}`", f"Machine: {machine_line(results['machine'])}.",
                        *sections])
    if not args.no_write:
        key = "inference" + ("-compile" if args.compile else "") + (
            "" if args.threads == "1" else "-t" + args.threads.replace(",", "-"))
        write_json(key, results)
        update_markdown(key, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
