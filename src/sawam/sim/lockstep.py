"""Lockstep evaluation: several environments of one process share one policy, and the chunks they need are
predicted in one batched ``predict_chunk`` call.

Each environment slot plays episodes one after another (an :class:`~sawam.sim.episode.EpisodeRunner` per slot);
whenever some episodes ask for a chunk, their observations (each an :class:`~sawam.observation.Observation`,
checked once when it was rendered) are concatenated by :meth:`Observation.concat` without a second check and
predicted together, each with its own noise generator seeded as the one-episode path seeds the policy
(``policy.noise_generator(episode seed)``, what ``reset(seed=episode seed)`` restarts). A slot whose episode
ends takes the next job at once (continuous batching).

What this guarantees against :meth:`EpisodeRunner.run` (tests/sim/test_lockstep.py): the same episodes, in the
same order, with the same episode seeds, resets, perturbations and per-episode noise (each sample draws exactly
what it draws alone); per sample, the batched chunk equals the one-episode chunk for the same observation up to
float rounding only, since a batched DiT forward may round differently from batch 1 (the CPU's kernels choose
by batch shape). One such difference can change a later observation, so success and length are usually the
same but the trajectories may diverge. A policy whose math is per sample by construction (no reduction across
the batch, as the tests' float64 ``Noisy`` policy) gives bit-identical records.

Needs a :class:`~sawam.protocols.Policy` that is :class:`~sawam.protocols.Seedable` (per-sample noise
generators for ``predict_chunk(generator=[...])``: :class:`~sawam.policy.SAWAMPolicy`).
"""
from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from ..batch import FUTURE_DEPTH, FUTURE_PROPRIO, FUTURE_RGB, take_sample
from ..observation import Observation
from ..protocols import Policy, Seedable
from .episode import ChunkRequest, EpisodeRunner

Job = tuple  # (run seed, episode index, perturbation or None)
_FUTURE_KEYS = (FUTURE_RGB, FUTURE_DEPTH, FUTURE_PROPRIO)


def batchable(policy: Any) -> bool:
    """Whether ``policy`` can predict a batch of independent episodes: a :class:`~sawam.protocols.Policy` that
    is :class:`~sawam.protocols.Seedable` (per-sample noise generators)."""
    return isinstance(policy, Policy) and isinstance(policy, Seedable)


@dataclass
class _Running:
    position: int
    steps: Any  # the episode generator
    request: ChunkRequest
    generator: Any  # the episode's torch.Generator


def play_lockstep(runners: Sequence[EpisodeRunner], jobs: Iterator[tuple[int, Job]],
                  on_record: Callable[[int, dict], None]) -> None:
    """Play ``jobs`` (``(position, (seed, index, perturb))``, taken as slots free up) on the environments of
    ``runners`` (which share one policy), calling ``on_record(position, record)`` as each episode ends."""
    jobs, policy = iter(jobs), runners[0].policy
    if any(r.policy is not policy for r in runners):
        raise ValueError("play_lockstep: the runners must share one policy object")
    if not batchable(policy):
        raise ValueError(f"lockstep evaluation needs a policy whose predict_chunk takes per-sample noise generators "
                         f"(a sawam.protocols.Seedable: noise_generator(seed), as a sawam policy folder's); "
                         f"{type(policy).__name__} has none: evaluate it with batch 1")
    running: dict[int, _Running] = {}

    def start(slot: int) -> None:
        for position, job in jobs:
            steps = runners[slot].episode(*job)
            try:
                request = next(steps)
            except StopIteration as done:  # an episode that never asked for a chunk
                on_record(position, done.value)
                continue
            running[slot] = _Running(position, steps, request, policy.noise_generator(request.episode_seed))
            return

    for slot in range(len(runners)):
        start(slot)
    while running:
        slots = sorted(running)
        requests = [running[s].request for s in slots]
        future = any(r.return_future for r in requests)
        out = policy.predict_chunk(Observation.concat([r.obs for r in requests]), return_future=future,
                                   generator=[running[s].generator for s in slots])
        for k, slot in enumerate(slots):
            job = running[slot]
            mine = take_sample(out, k)
            if future and not job.request.return_future:
                mine = {key: v for key, v in mine.items() if key not in _FUTURE_KEYS}
            try:
                job.request = job.steps.send(mine)
            except StopIteration as done:
                del running[slot]
                on_record(job.position, done.value)
                start(slot)


__all__ = ["batchable", "play_lockstep"]
