"""Scaling: one training step and one chunk as views, image size and action horizon grow (tiny-width DiT).

    .venv/bin/python benchmarks/bench_scaling.py [--repeats 5] [--threads 1]

Sweeps, each from the tiny preset (2 RGB-D views, 64x64, horizon 16; DiT 4 x 128): views 1, 2, 3; image
size 32, 64, 96, 128; action horizon 8, 16, 32. Tokens per sample = slots x (h/2) x (w/2) with slots =
5 + 4 x views (RGB + depth per view, now and in the future) and h = image/8: they grow with views x 2 and
with the square of the image size, not with the horizon (the chunk is tiled into one latent frame).

Measured per configuration (round-robin, medians): a training step from cached latents (``compute_loss``
+ backward + AdamW, batch ``--train-batch``), a chunk (``predict_chunk``, B=1, 5 steps) and one DiT
forward (B=1); the attention kernels alone (scaled_dot_product_attention with the DiT's self- and cross-
attention shapes, every layer) give the measured attention share of the forward; the FLOP model gives the
attention share of FLOPs. Extra DiT-only points at larger images (``--dit-only-sizes``) locate where
attention passes half of the forward. Writes the table into BENCHMARKS.md and a plot into
benchmarks/results/scaling.png.
"""
from __future__ import annotations

import argparse
import sys

import common  # noqa: F401
import torch
import torch.nn.functional as F
from common import (
    RESULTS,
    build_policy,
    command_line,
    latent_batch,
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

from sawam import preset
from sawam.perf import dit_forward_flops, interleaved, median, policy_dit_flops


def config(views: int = 2, size: int = 64, horizon: int = 16):
    cams = ("wrist", "agentview", "side")[:views]
    return preset("tiny").replace(**{"policy.cameras": cams, "policy.image_size": (size, size),
                                     "policy.action_horizon": horizon, "policy.n_exec": min(8, horizon)})


def attention_cases(cfg, device="cpu") -> dict:
    """The attention kernels of one DiT forward at B=1: per layer one self- and one cross-attention."""
    d = cfg.dit
    L = policy_dit_flops(cfg).tokens
    g = torch.Generator().manual_seed(0)
    q = torch.randn(1, d.num_heads, L, d.head_dim, generator=g)
    kt = torch.randn(1, d.num_heads, cfg.text.max_tokens, d.head_dim, generator=g)

    @torch.inference_mode()
    def run():
        for _ in range(d.num_layers):
            F.scaled_dot_product_attention(q, q, q)
            F.scaled_dot_product_attention(q, kt, kt)
    return run


def measure(cfg, args, full: bool = True) -> dict:
    obs = synthetic_obs(cfg, 1)
    policy = build_policy(cfg, obs)
    lay = policy.layout
    c, h, w = policy.latent_frame_shape
    x = torch.randn(1, c, len(lay), h, w, generator=torch.Generator().manual_seed(0))
    text = policy.text(obs["instruction"], "cpu")
    cond_frames = ~lay.target_frames()
    sigma = torch.full((1,), 10.0)
    batch = latent_batch(policy, args.train_batch)
    opt = torch.optim.AdamW(policy.denoiser.parameters(), lr=1e-5)

    @torch.inference_mode()
    def forward():
        policy.denoiser(x, sigma, x, cond_frames, text)

    def train():
        policy.denoiser.train()
        loss, _ = policy.compute_loss(batch, generator=torch.Generator().manual_seed(0))
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)

    cases = {"forward": forward, "attention": attention_cases(cfg)}
    if full:
        cases.update(chunk=lambda: policy.predict_chunk(obs, seed=0), train=train)
    med = {k: median(v) for k, v in interleaved(cases, args.repeats, warmup=1).items()}
    f = policy_dit_flops(cfg)
    return {"views": len(cfg.policy.cameras), "size": cfg.policy.image_size[0], "horizon": cfg.policy.action_horizon,
            "slots": len(lay), "tokens": f.tokens, "gflop_forward": f.total / 1e9, "attn_flop_share": f.attention_share,
            "attn_time_share": med["attention"] / med["forward"], "median_s": med}


def crossover_tokens(dit, text_tokens: int) -> int:
    """Smallest token count at which attention is half of the forward's FLOPs: one latent frame of L tokens
    (the fused forward's AdaLN-LoRA runs per frame, so the frame count barely moves it)."""
    lo, hi = 1, 1 << 20
    share = lambda L: dit_forward_flops(dit, 1, (2, 2 * L), text_tokens).attention_share  # noqa: E731  L tokens
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if share(mid) < 0.5 else (lo, mid)
    return lo


def plot(rows, extra, path):
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    for ax, (key, label) in zip(axes[:3], (("views", "views (RGB-D)"), ("size", "image size (px)"),
                                           ("horizon", "action horizon"))):
        sel = sorted([r for r in rows if r["sweep"] == key], key=lambda r: r[key])
        xs = [r[key] for r in sel]
        for what, style in (("train", "o-"), ("chunk", "s-"), ("forward", "^-")):
            ax.plot(xs, [r["median_s"][what] * 1e3 for r in sel], style, label={"train": "train step",
                    "chunk": "chunk (5 steps)", "forward": "DiT forward"}[what])
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
        ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel(label)
        ax.set_ylabel("ms (median)")
        ax.set_xticks(xs)
        ax.set_title(f"{label}: tokens " + ", ".join(str(r["tokens"]) for r in sel), fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    ax = axes[3]
    pts = sorted(rows + extra, key=lambda r: r["tokens"])
    seen, toks, fl, tm = set(), [], [], []
    for r in pts:
        if r["tokens"] in seen:
            continue
        seen.add(r["tokens"])
        toks.append(r["tokens"]), fl.append(r["attn_flop_share"] * 100), tm.append(r["attn_time_share"] * 100)
    ax.plot(toks, fl, "o-", label="attention share of FLOPs")
    ax.plot(toks, tm, "s--", label="attention share of forward time")
    ax.axhline(50, color="grey", lw=0.8)
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(matplotlib.ticker.ScalarFormatter())
    ax.set_xlabel("tokens per sample")
    ax.set_ylabel("%")
    ax.set_title("where attention dominates", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--train-batch", type=int, default=4)
    ap.add_argument("--views", default="1,2,3")
    ap.add_argument("--sizes", default="32,64,96,128")
    ap.add_argument("--horizons", default="8,16,32")
    ap.add_argument("--dit-only-sizes", default="160,192,256,320", help="2 views, DiT forward + attention only")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args()
    set_threads(args.threads)
    info = machine()

    plan = [("views", dict(views=v)) for v in parse_ints(args.views)]
    plan += [("size", dict(size=s)) for s in parse_ints(args.sizes)]
    plan += [("horizon", dict(horizon=h)) for h in parse_ints(args.horizons)]
    done, rows = {}, []
    for sweep, kw in plan:
        key = (kw.get("views", 2), kw.get("size", 64), kw.get("horizon", 16))
        if key not in done:
            print(f"  views {key[0]}, {key[1]}px, horizon {key[2]} ...", file=sys.stderr)
            done[key] = measure(config(*key), args)
        rows.append({**done[key], "sweep": sweep})
    extra = [measure(config(2, s), args, full=False) for s in parse_ints(args.dit_only_sizes)]
    dit = preset("tiny").dit
    cross = crossover_tokens(dit, preset("tiny").text.max_tokens)
    paper = preset("robocasa")
    cross_2b = crossover_tokens(paper.dit, paper.text.max_tokens)
    paper_flops = policy_dit_flops(paper)
    by_tokens = sorted({r["tokens"]: r for r in rows + extra}.values(), key=lambda r: r["tokens"])
    above = [i for i, r in enumerate(by_tokens) if r["attn_time_share"] >= 0.5]
    measured_cross = by_tokens[above[0]]["tokens"] if above else None
    if above and above[0] > 0:
        lo, hi = by_tokens[above[0] - 1], by_tokens[above[0]]
        crossing = (f"between {lo['tokens']:,} tokens ({lo['attn_time_share']:.0%}) and {hi['tokens']:,} tokens "
                    f"({hi['attn_time_share']:.0%})")
    else:
        crossing = f"{measured_cross:,} tokens" if above else "none of the measured sizes"

    RESULTS.mkdir(parents=True, exist_ok=True)
    png = RESULTS / "scaling.png"
    plot(rows, extra, png)
    tab = []
    for r in rows:
        m = r["median_s"]
        tab.append([r["sweep"], r["views"], r["size"], r["horizon"], r["slots"], r["tokens"], f"{r['gflop_forward']:.2f}",
                    f"{r['attn_flop_share']:.0%}", f"{r['attn_time_share']:.0%}", ms(m["forward"]), ms(m["chunk"]),
                    ms(m["train"])])
    for r in extra:
        m = r["median_s"]
        tab.append(["DiT only", r["views"], r["size"], "-", r["slots"], r["tokens"], f"{r['gflop_forward']:.2f}",
                    f"{r['attn_flop_share']:.0%}", f"{r['attn_time_share']:.0%}", ms(m["forward"]), "-", "-"])
    body = "\n\n".join([
        f"Command: `{command_line()}`",
        f"Machine: {machine_line(info)}; {args.threads} torch thread(s). Medians over {args.repeats} round-robin "
        f"repeats; train step at batch {args.train_batch} from cached latents, chunk and forward at batch 1.",
        table(["sweep", "views", "image", "horizon", "slots", "tokens", "GFLOP / fwd", "attn FLOPs", "attn time",
               "DiT fwd ms", "chunk ms", "train step ms"], tab),
        f"Plot: `benchmarks/results/scaling.png`. Attention (the L^2 part: scores and weighted sums) passes half "
        f"of the DiT's FLOPs at {cross:,} tokens per sample for this 128-wide DiT (FLOP model: 4 L^2 d + 4 L Lt d "
        f"of attention against ~28 L d^2 + 4 Lt dt d of linear work per block, AdaLN-LoRA per latent frame, so "
        f"the crossover grows with the width: {cross_2b:,} tokens for the 2B DiT, d = 2048, whose RoboCasa layout "
        f"has {paper_flops.tokens:,} tokens and "
        f"{paper_flops.attention_share:.0%} attention FLOPs). Measured (the attention kernels timed alone against "
        f"the whole forward), attention passes half of the forward time {crossing}: later than in FLOPs, because "
        f"the fused attention kernel runs closer to the peak than the many small linear and elementwise ops.",
    ])
    print(body)
    if not args.no_write:
        write_json("scaling", {"machine": info, "command": command_line(), "rows": rows, "extra": extra,
                               "crossover_tokens_flops": cross, "crossover_tokens_time": measured_cross})
        update_markdown("scaling", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
