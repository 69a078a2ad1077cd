"""The protocol ``sawam demo`` and ``sawam ablate`` share: which data, which model variants, how long they
train, how they are evaluated; and the command-line options that set it. Imports nothing heavy (the CLI
registration reads it); the steps that run it are in :mod:`sawam.pipeline`.

A variant is RGB-only or RGB-D with one depth normalisation; its run directory is ``<out>/<variant_name>``
(``<out>/<variant_name>_seed<N>`` for training seed ``N`` other than 0).
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, replace
from pathlib import Path

from .config import SAWAMConfig, preset
from .sim.simulators import SIMULATORS, simulator

ASSETS = Path(__file__).parent / "assets"
TOKENIZER_ASSET = ASSETS / "tiny_wan_vae"
# per simulator: the shipped checkpoints (<variant>/{policy/, metrics.jsonl}) and what they were trained on
SHIPPED_ASSETS = {"robosuite": ASSETS / "demo_lift", "metaworld": ASSETS / "demo_metaworld"}
SHIPPED_PROTOCOLS = {"robosuite": {"task": "Lift", "image_size": 64},
                     "metaworld": {"task": "pick-place", "image_size": 64}}
CHECKPOINT_ASSET = SHIPPED_ASSETS["robosuite"]
SHIPPED_PROTOCOL = SHIPPED_PROTOCOLS["robosuite"]
# per simulator: the protocol defaults that differ from DemoConfig's (Meta-World: the pre-registered recipe of
# RESULTS.md's comparison, whose seed-0 pick-place runs are the shipped checkpoints)
SIM_DEFAULTS: dict[str, dict] = {
    "robosuite": {},
    "metaworld": {"task": "pick-place", "episodes": 40, "steps": 1000, "eval_episodes": 25,
                  "eval_seeds": (100, 101)},
}


@dataclass(frozen=True)
class DemoConfig:
    """The demo / ablation protocol (``out`` is the folder everything goes to)."""

    out: Path = Path("runs/demo")
    sim: str = "robosuite"  # the simulator of the task (sawam.sim.simulators); DemoConfig.for_sim sets its defaults
    task: str = "Lift"
    episodes: int = 50  # collected demonstrations
    cameras: tuple[str, ...] = ("wrist", "agentview")
    image_size: int = 64
    steps: int = 3000
    batch_size: int = 32
    draws: int = 2  # augmented draws per frame in the latent cache
    eval_episodes: int = 20
    eval_seed: int = 100  # evaluation episodes: episode_seed(100, i), disjoint from the collection seeds
    eval_seeds: tuple[int, ...] = ()  # several evaluation seeds (each ``eval_episodes`` episodes); () = (eval_seed,)
    collect_seed: int = 1000
    train_seed: int = 0  # the run's ``seed``: train/validation split, initialisation, augmentation and noise draws
    # the weight average's decay (train.ema_decay); None: the tiny preset's (0.999); 0: off, the recipe of every
    # Lift record and shipped Lift checkpoint made before the preset adopted it (RESULTS.md)
    ema_decay: float | None = None
    workers: int = 2
    eval_batch: int = 1  # environments in lockstep per evaluation worker (sawam.sim.lockstep)
    videos: int = 2
    horizon: int | None = None  # evaluation episode limit (None: the task's)
    baseline: bool = False
    from_scratch: bool = False  # train instead of evaluating the shipped checkpoint
    progress: bool = True

    @classmethod
    def for_sim(cls, sim: str = "robosuite", **fields) -> "DemoConfig":
        """The protocol on simulator ``sim``: its :data:`SIM_DEFAULTS`, then ``fields``."""
        if sim not in SIM_DEFAULTS:
            raise ValueError(f"no demo protocol for simulator {sim!r}; simulators: {', '.join(SIM_DEFAULTS)}")
        return replace(cls(), sim=sim, **{**SIM_DEFAULTS[sim], **fields})

    def __post_init__(self) -> None:
        simulator(self.sim).check_task(self.task)
        s = self.image_size
        try:  # the tiny preset's policy config checks the size against the VAE and patch multiples
            preset("tiny").replace(**{"policy.image_size": [s, s]})
        except ValueError as e:
            raise ValueError(f"image size {s}: {e}") from None
        if self.ema_decay is not None:  # the train config's own check
            preset("tiny").replace(**{"train.ema_decay": self.ema_decay})

    @property
    def shipped_asset(self) -> Path:
        """The folder of this simulator's shipped checkpoints (``<variant>/{policy/, metrics.jsonl}``)."""
        return SHIPPED_ASSETS[self.sim]

    @property
    def shipped_mismatch(self) -> str | None:
        """Why the shipped checkpoints cannot serve this protocol (another task or image size), else None."""
        diff = [f"{k} {getattr(self, k)!r} (shipped: {v!r})" for k, v in SHIPPED_PROTOCOLS[self.sim].items()
                if getattr(self, k) != v]
        return ", ".join(diff) or None

    @property
    def evaluation_seeds(self) -> tuple[int, ...]:
        """The evaluation seeds: ``eval_seeds`` when given, else ``(eval_seed,)``."""
        return tuple(self.eval_seeds) or (self.eval_seed,)

    def run_name(self, with_depth: bool, depth_mode: str = "log") -> str:
        """The run directory's name under ``out``: :func:`variant_name`, suffixed ``_seed<N>`` for a training seed
        other than 0 (so seed 0 keeps the demo's names)."""
        name = variant_name(with_depth, depth_mode)
        return name if self.train_seed == 0 else f"{name}_seed{self.train_seed}"

    def policy_config(self, with_depth: bool, depth_mode: str = "log") -> SAWAMConfig:
        """The one config of a variant's run: the ``tiny`` preset with the shipped tokenizer and this protocol."""
        s, sim = self.image_size, simulator(self.sim)
        return preset("tiny").replace(**{
            "tokenizer.weights": str(TOKENIZER_ASSET) if TOKENIZER_ASSET.is_dir() else None,
            "policy.action_dim": sim.action_dim, "policy.proprio_dim": sim.proprio_dim,
            "policy.cameras": list(self.cameras), "policy.image_size": [s, s], "policy.with_depth": with_depth,
            "policy.depth_mode": depth_mode, "seed": self.train_seed,
            "train.max_steps": self.steps, "train.batch_size": self.batch_size,
            "train.checkpoint_every": max(1, min(500, self.steps)), "train.val_every": max(1, min(500, self.steps)),
            **({} if self.ema_decay is None else {"train.ema_decay": self.ema_decay}),
        })


# the variants of ``sawam ablate`` (paper Table I b): name -> depth normalisation (None: RGB only)
ABLATION_VARIANTS: dict[str, str | None] = {"rgb_only": None, "linear": "linear", "inverse": "inverse", "log": "log"}


def variant_name(with_depth: bool, depth_mode: str = "log") -> str:
    """Run-directory name of a model variant: ``sawam`` (log codec, the paper's), ``sawam_<mode>``, ``rgb_only``."""
    if not with_depth:
        return "rgb_only"
    return "sawam" if depth_mode == "log" else f"sawam_{depth_mode}"


PROTOCOL_FIELDS = ("task", "episodes", "collect_seed", "image_size", "steps", "batch_size", "draws", "eval_episodes",
                   "eval_seed", "workers", "eval_batch", "ema_decay")


DEFAULT = " (default: %(default)s)"  # appended to a flag's help: argparse fills in the default


def add_protocol_arguments(p, steps: int | None = None) -> None:
    """The data / training / evaluation protocol options shared by ``sawam demo`` and ``sawam ablate``."""
    d = DemoConfig()
    p.add_argument("--sim", choices=tuple(SIMULATORS), default=d.sim,
                   help="the simulator (sawam.sim.simulators); metaworld changes the defaults marked 'metaworld:'"
                        + DEFAULT)
    p.add_argument("--task", help=_sim_default("task", "the task collected, trained on and evaluated"))
    p.add_argument("--episodes", type=positive_int, help=_sim_default("episodes", "scripted demonstrations to collect"))
    p.add_argument("--collect-seed", type=int, help=_sim_default("collect_seed", "run seed of the collected "
                                                                                 "demonstrations"))
    p.add_argument("--image-size", type=int, default=d.image_size,
                   help="pixels per side of every camera, collected and trained (a multiple of 16: 64, 96, 128)"
                        + DEFAULT)
    p.add_argument("--steps", type=positive_int, default=steps,
                   help=_sim_default("steps", "training steps of each policy trained (sawam demo: only with "
                                              "--from-scratch)", steps))
    p.add_argument("--batch-size", type=positive_int, default=d.batch_size, help="training batch size" + DEFAULT)
    p.add_argument("--draws", type=positive_int, default=d.draws,
                   help="augmented draws per frame in the latent cache" + DEFAULT)
    p.add_argument("--ema-decay", type=decay,
                   help=f"decay of the weight average each training exports (default: the tiny preset's, "
                        f"{preset('tiny').train.ema_decay}; 0: off, as the Lift records and shipped Lift checkpoints "
                        f"made before the preset adopted it)")
    p.add_argument("--eval-episodes", type=positive_int,
                   help=_sim_default("eval_episodes", "closed-loop evaluation episodes per evaluation seed"))
    p.add_argument("--eval-seed", type=int, help=f"evaluation run seed, disjoint from --collect-seed's episodes "
                                                 f"(default: {d.eval_seed}; metaworld: --eval-seeds 100,101)")
    p.add_argument("--eval-seeds", type=seed_list,
                   help="comma list of evaluation seeds, --eval-episodes each (overrides --eval-seed; "
                        "metaworld: 100,101)")
    p.add_argument("--workers", type=positive_int, default=d.workers, help="evaluation worker processes" + DEFAULT)
    p.add_argument("--eval-batch", type=positive_int, default=d.eval_batch,
                   help="environments per evaluation worker stepped in lockstep, chunks predicted as one batch"
                        + DEFAULT)
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def positive_int(text: str) -> int:
    """A whole number >= 1 (an ``argparse`` type)."""
    return _int_at_least(text, 1)


def count(text: str) -> int:
    """A whole number >= 0 (an ``argparse`` type)."""
    return _int_at_least(text, 0)


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {low}, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected a whole number >= {low}, got {text!r}")
    return value


def fraction(text: str) -> float:
    """A number strictly between 0 and 1 (an ``argparse`` type)."""
    return _number_where(text, lambda v: 0.0 < v < 1.0, "a number strictly between 0 and 1")


def decay(text: str) -> float:
    """A number in [0, 1): an exponential moving average's decay, 0 for off (an ``argparse`` type)."""
    return _number_where(text, lambda v: 0.0 <= v < 1.0, "a decay in [0, 1) (0: off)")


def _number_where(text: str, ok, expected: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not ok(value):  # nan fails every comparison
        raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}")
    return value


def name_list(text: str) -> tuple[str, ...]:
    """``"a,b"`` -> ``("a", "b")``: one or more non-empty comma-separated names (an ``argparse`` type)."""
    items = tuple(s.strip() for s in str(text).split(","))
    if not all(items):
        raise argparse.ArgumentTypeError(f"expected a comma list of names (e.g. a,b), got {text!r}")
    return items


def image_size(text: str) -> tuple[int, int]:
    """``"96x128"`` (or ``"96,128"``) -> ``(96, 128)``, ``"64"`` -> ``(64, 64)``: positive pixels, height first
    (an ``argparse`` type)."""
    parts = text.lower().replace(",", "x").split("x")
    try:
        size = tuple(int(p) for p in parts) * (2 if len(parts) == 1 else 1)
    except ValueError:
        size = ()
    if len(size) != 2 or min(size) < 1:
        raise argparse.ArgumentTypeError(f"expected N or HxW positive pixels (e.g. 64 or 96x128), got {text!r}")
    return size


def seed_list(text: str) -> tuple[int, ...]:
    """A list of seeds (an ``argparse`` type): ``100`` -> seed 100; ``0,1,2`` -> those; ``0-2`` -> 0, 1, 2 (an inclusive range);
    ``0-2,10`` -> 0, 1, 2, 10. Seeds are distinct non-negative integers."""
    seeds: list[int] = []
    try:
        for part in (p.strip() for p in str(text).split(",")):
            if not part:
                continue
            lo, sep, hi = part.partition("-")
            first, last = (int(lo), int(hi)) if sep else (int(part), int(part))
            if first < 0 or last < first:
                raise ValueError
            seeds += range(first, last + 1)
    except ValueError:
        seeds = []
    if not seeds or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct non-negative seeds as S, S,S,... or FIRST-LAST "
                                         f"(e.g. 100, 0,1,2 or 0-2), got {text!r}")
    return tuple(seeds)


def _sim_default(field: str, text: str, given=None) -> str:
    """Help text naming the default of ``field`` (``given``, else DemoConfig's), and Meta-World's when it differs."""
    default = getattr(DemoConfig(), field) if given is None else given
    other = SIM_DEFAULTS["metaworld"].get(field) if given is None else None
    return f"{text} (default: {default}" + (f"; metaworld: {other})" if other is not None else ")")


def protocol_config(a, **kw) -> DemoConfig:
    """A :class:`DemoConfig` from :func:`add_protocol_arguments`' options (plus ``kw``): the simulator's defaults
    (:meth:`DemoConfig.for_sim`), then every option given."""
    given = {f: getattr(a, f) for f in PROTOCOL_FIELDS if getattr(a, f, None) is not None}
    if getattr(a, "eval_seeds", None):
        given["eval_seeds"] = tuple(a.eval_seeds)
    elif "eval_seed" in given:  # one seed named: it replaces the simulator's default seeds
        given["eval_seeds"] = (given["eval_seed"],)
    return DemoConfig.for_sim(getattr(a, "sim", "robosuite"), out=Path(a.out), progress=not a.quiet, **given, **kw)


__all__ = ["ABLATION_VARIANTS", "CHECKPOINT_ASSET", "DEFAULT", "PROTOCOL_FIELDS", "SHIPPED_ASSETS", "SHIPPED_PROTOCOL",
           "SHIPPED_PROTOCOLS", "SIM_DEFAULTS", "TOKENIZER_ASSET", "name_list",
           "DemoConfig", "add_protocol_arguments", "count", "decay", "positive_int", "protocol_config", "seed_list",
           "variant_name"]
