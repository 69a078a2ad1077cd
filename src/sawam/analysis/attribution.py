"""Which inputs move a policy's actions: swap one input for another episode's and predict again.

The policy drives ``N`` closed-loop episodes of one seed; at each step of ``steps`` the observation
is recorded. At every recorded step ``t`` and for every input ``k`` (``rgb/<camera>``,
``depth/<camera>``, ``proprio``) the observation of episode ``i`` gets input ``k`` from episode
``i + 1`` (mod N, same ``t``) and the chunk is predicted again with the same sampler seed:

    effect_k = mean over (i, t), over the first n_exec steps and the action dims of |a(o_i with k of o_j) - a(o_i)|
    spread   = mean |a(o_j) - a(o_i)|                     (how much the predictions differ between episodes)
    floor    = mean |a(o_i; seed') - a(o_i; seed)|        (the sampler's own noise: another seed, same input)

in the env's action units. An input whose effect is close to the floor is ignored; one whose effect
equals the spread decides the prediction alone. Inputs do not add up (they interact), so the shares
of the spread are read one by one, not summed.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..batch import to_numpy
from ..protocols import SimulatorAware, check_policy
from ..sim.evaluate import episode_seed

Obs = dict[str, Any]


@dataclass
class Attribution:
    """``effect[k]``, ``spread``, ``floor``: mean absolute action differences (env units), over all
    recorded (episode, step) pairs; ``per_dim[k]`` the same per action dimension; ``per_step[k][t]``
    per recorded step."""

    inputs: list[str]
    steps: list[int]
    episodes: int
    effect: dict[str, float]
    spread: float
    floor: float
    per_dim: dict[str, list[float]] = field(default_factory=dict)
    per_step: dict[str, dict[int, float]] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"inputs": self.inputs, "steps": self.steps, "episodes": self.episodes, "effect": self.effect,
                "spread": self.spread, "floor": self.floor, "per_dim": self.per_dim,
                "per_step": {k: {str(t): v for t, v in d.items()} for k, d in self.per_step.items()}}


def input_names(obs: Obs) -> list[str]:
    """``rgb/<camera>``, ``depth/<camera>`` (when present) and ``proprio`` of a policy observation."""
    names = [f"rgb/{c}" for c in obs["rgb"]] + [f"depth/{c}" for c in obs.get("depth") or {}]
    return names + ["proprio"]


def swap(obs: Obs, other: Obs, name: str) -> Obs:
    """``obs`` with input ``name`` (see :func:`input_names`) taken from ``other``; nothing is copied in place."""
    out = {**obs, "rgb": dict(obs["rgb"]), "depth": dict(obs.get("depth") or {})}
    kind, _, cam = name.partition("/")
    if kind == "proprio":
        out["proprio"] = other["proprio"]
    elif kind in ("rgb", "depth") and cam in obs.get(kind, {}) and cam in other.get(kind, {}):
        out[kind][cam] = other[kind][cam]
    else:
        raise KeyError(f"input {name!r} is not in both observations (inputs: {input_names(obs)})")
    return out


def _require_chunks(policy) -> None:
    check_policy(policy, "attribution (it compares predicted chunks)")


def _chunk(policy, obs: Obs, n_exec: int) -> np.ndarray:
    return to_numpy(policy.predict_chunk(obs)["actions"]).astype(np.float64)[0, :n_exec]


def predict(policy, obs: Obs, seed: int, n_exec: int) -> np.ndarray:
    """The first ``n_exec`` actions ``n_exec,D`` of the chunk predicted for ``obs`` with sampler seed ``seed``."""
    policy.reset(seed=seed)
    return _chunk(policy, obs, n_exec)


def record_observations(policy, env, seed: int, episodes: int, steps: Sequence[int], n_exec: int) -> list[dict[int, Obs]]:
    """Per episode, ``{t: observation}`` at each step of ``steps`` of the policy's own rollout: the
    episodes of ``sawam eval --seeds seed,`` played the same way (reset once, chunks of ``n_exec``);
    the rollout goes on after a success."""
    _require_chunks(policy)
    if not steps or min(steps) < 0:
        raise ValueError(f"steps must be non-negative, got {list(steps)}")
    out = []
    for i in range(episodes):
        s = episode_seed(seed, i)
        env.reset(seed=s)
        policy.reset(seed=s)
        if isinstance(policy, SimulatorAware):
            policy.attach(env)
        seen, queue = {}, []
        for t in range(max(steps) + 1):
            obs = env.observe().policy_obs(env.instruction) if t in steps or not queue else None
            if t in steps:
                seen[t] = obs
            if not queue:
                queue = list(_chunk(policy, obs, n_exec))
            env.step(queue.pop(0))
        out.append(seen)
    return out


def attribute(policy, observations: Sequence[dict[int, Obs]], n_exec: int, seed: int = 0) -> Attribution:
    """Effects of swapping each input between consecutive episodes (see the module docstring).

    ``observations``: per episode ``{t: obs}`` with the same steps (:func:`record_observations`).
    """
    _require_chunks(policy)
    n = len(observations)
    if n < 2:
        raise ValueError(f"attribution swaps inputs between episodes: need 2 or more, got {n}")
    steps = sorted(observations[0])
    if any(sorted(o) != steps for o in observations):
        raise ValueError("every episode must hold observations at the same steps")
    names = input_names(observations[0][steps[0]])
    diffs: dict[str, list[tuple[int, np.ndarray]]] = {k: [] for k in [*names, "spread", "floor"]}
    for t in steps:
        base = [predict(policy, ep[t], seed, n_exec) for ep in observations]
        for i, ep in enumerate(observations):
            j = (i + 1) % n
            diffs["spread"].append((t, np.abs(base[j] - base[i])))
            diffs["floor"].append((t, np.abs(predict(policy, ep[t], seed + 1, n_exec) - base[i])))
            for k in names:
                diffs[k].append((t, np.abs(predict(policy, swap(ep[t], observations[j][t], k), seed, n_exec) - base[i])))

    def mean(key: str) -> float:
        return float(np.mean([d.mean() for _, d in diffs[key]]))

    return Attribution(
        inputs=names, steps=steps, episodes=n, effect={k: mean(k) for k in names}, spread=mean("spread"),
        floor=mean("floor"),
        per_dim={k: np.mean([d.mean(axis=0) for _, d in diffs[k]], axis=0).tolist() for k in diffs},
        per_step={k: {t: float(np.mean([d.mean() for s, d in diffs[k] if s == t])) for t in steps} for k in diffs})


def markdown_table(res: Attribution) -> str:
    """One row per input: its effect, as a share of the between-episode spread, per recorded step."""
    head = "| input | effect | share of spread | " + " | ".join(f"t={t}" for t in res.steps) + " |\n"
    head += "|---|---|---|" + "---|" * len(res.steps) + "\n"
    rows, values = [], {**res.effect, "spread": res.spread, "floor": res.floor}
    for k, val in values.items():
        share = f"{val / res.spread:.0%}" if res.spread > 0 else "-"
        label = {"spread": "*between episodes (spread)*", "floor": "*sampler noise (floor)*"}.get(k, f"`{k}`")
        rows.append(f"| {label} | {val:.4f} | {share} | " + " | ".join(f"{res.per_step[k][t]:.4f}" for t in res.steps)
                    + " |")
    return head + "\n".join(rows) + "\n"
