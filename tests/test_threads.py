"""Thread choice: explicit beats environment beats the free cores; bad values are refused by name."""
import os

import pytest
import torch

from sawam import threads
from sawam.cli import main


@pytest.fixture
def clean_env(monkeypatch):
    monkeypatch.delenv(threads.ENV, raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    return monkeypatch


def test_free_cores_subtract_the_load(clean_env):
    clean_env.setattr(os, "cpu_count", lambda: 8)
    clean_env.setattr(os, "getloadavg", lambda: (2.6, 0.0, 0.0))
    assert threads.free_cores() == 5
    assert threads.choose_threads() == (5, "free cores")
    clean_env.setattr(os, "getloadavg", lambda: (11.0, 0.0, 0.0))  # overloaded: one thread, never zero
    assert threads.choose_threads() == (1, "free cores")


def test_explicit_then_sawam_threads_then_omp(clean_env):
    clean_env.setenv("OMP_NUM_THREADS", "3")
    assert threads.choose_threads() == (3, "OMP_NUM_THREADS")
    clean_env.setenv(threads.ENV, "2")
    assert threads.choose_threads() == (2, threads.ENV)
    assert threads.choose_threads(4) == (4, "--threads")


@pytest.mark.parametrize("bad", ["0", "-1", "two"])
def test_bad_counts_are_refused_by_name(clean_env, bad):
    clean_env.setenv(threads.ENV, bad)
    with pytest.raises(ValueError, match=f"{threads.ENV} must be a positive integer, got '{bad}'"):
        threads.choose_threads()


def test_the_cli_sets_and_prints_the_count(clean_env, capsys):
    before = torch.get_num_threads()
    try:
        assert main(["--threads", "1", "predict", "--set", "dit.num_layers=1"]) == 0
        assert torch.get_num_threads() == 1
        assert "sawam: 1 torch thread (--threads)" in capsys.readouterr().err
        assert main(["--threads", "0", "predict"]) == 2
        assert "--threads must be a positive integer, got 0" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)
