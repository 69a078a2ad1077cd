"""Shared pieces of the LIBERO harness scripts in this folder: :mod:`sawam.sim.libero`, imported normally.

The scripts run in the LIBERO environment (robosuite 1.4, mujoco 2.3.7), never in sawam's. That environment has
sawam installed without its dependencies, so ``import sawam`` (lazy) and the modules used here -- the RGB-D
renderer :mod:`sawam.sim.render` and the policy client :mod:`sawam.client` -- load no torch::

    pip install --no-deps -e /path/to/sawam           # the package alone: no torch, diffusers, robosuite 1.5
    pip install "numpy>=1.26" "msgpack>=1.0" "httpx>=0.27"   # the `client` extra's packages (pyproject.toml)

(an extra cannot remove the core dependencies, so ``pip install sawam[client]`` would still bring torch);
scripts/libero/setup_env.sh does both.

Protocol (LIBERO / Cosmos-Policy): 10 tasks x 50 trials per suite from the benchmark's initial states,
seeds 195/196/197, 10 no-op warm-up steps before the policy acts, and a step budget per suite.
"""
from __future__ import annotations

from sawam.sim import render
from sawam.sim.libero import *  # noqa: F403 -- this module's names are the package module's
from sawam.sim.libero import __all__ as _names

__all__ = [*_names, "load_render_module", "policy_client_class"]


def load_render_module():
    """:mod:`sawam.sim.render` (numpy + mujoco only)."""
    return render


def policy_client_class():
    """:class:`sawam.client.PolicyClient` (numpy + httpx + msgpack only)."""
    from sawam.client import PolicyClient

    return PolicyClient
