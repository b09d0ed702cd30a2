"""The default thread count leaves busy CPUs to other jobs, and `set_threads` applies a count to torch."""

from __future__ import annotations

import os

import pytest
import torch

from geomola.runs import threads

# fixtures `machine` (a pretended CPU count, affinity and load) and `torch_threads` are in tests/conftest.py


@pytest.mark.parametrize(
    ("cpus", "load", "expected"),
    [
        (2, 0.0, 2),  # a quiet 2-core machine: both
        (2, 0.3, 2),  # a little noise does not count
        (2, 0.8, 1),  # one other job: one CPU left
        (2, 1.9, 1),  # both busy: still one
        (2, 6.0, 1),  # overloaded: never below one
        (16, 5.2, 11),
    ],
)
def test_the_default_leaves_the_cpus_the_load_average_shows_busy(machine, cpus, load, expected):
    machine(cpus, load)
    assert threads.default_threads() == expected


def test_the_default_stays_within_the_affinity_mask(machine):
    machine(cpus=8, load=0.0, affinity=3)
    assert threads.default_threads() == 3
    machine(cpus=8, load=6.0, affinity=4)  # 2 idle CPUs on the machine, 4 allowed here
    assert threads.default_threads() == 2


def test_the_ranks_torchrun_started_share_the_cpus(machine):
    machine(cpus=8, load=0.0, ranks=4)
    assert threads.default_threads() == 2
    machine(cpus=2, load=0.0, ranks=4)
    assert threads.default_threads() == 1


def test_omp_num_threads_set_by_the_user_wins(machine, monkeypatch):
    machine(cpus=2, load=1.9)
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert threads.default_threads() == 3
    monkeypatch.setenv("OMP_NUM_THREADS", "zero")  # malformed: ignored, the load decides
    assert threads.default_threads() == 1


def test_without_a_load_average_the_affinity_decides(machine, monkeypatch):
    machine(cpus=4, load=0.0)

    def no_load():
        raise OSError("no load average")

    monkeypatch.setattr(os, "getloadavg", no_load)
    assert threads.load_average() is None
    assert threads.default_threads() == 4


def test_set_threads_applies_the_count_and_describes_it(torch_threads, monkeypatch):
    monkeypatch.setenv("OMP_WAIT_POLICY", "Passive")
    setting = threads.set_threads(1)
    assert torch.get_num_threads() == 1 and setting.threads == 1
    assert setting.wait_policy == "passive"
    assert setting.describe().startswith("torch 1 thread (inter-op ")
    assert "OpenMP wait passive" in setting.describe()
    monkeypatch.delenv("OMP_WAIT_POLICY")
    assert threads.set_threads(2).threads == torch.get_num_threads() == 2
    assert threads.wait_policy() == "default"


def test_set_threads_without_a_count_uses_the_default(torch_threads, machine):
    machine(cpus=2, load=1.0)
    assert threads.set_threads(None).threads == torch.get_num_threads() == 1


@pytest.mark.parametrize("bad", [0, -2])
def test_set_threads_refuses_less_than_one(torch_threads, bad):
    with pytest.raises(ValueError, match="at least 1"):
        threads.set_threads(bad)


def test_a_runs_max_threads_caps_the_default_but_not_the_users_choice(torch_threads, machine, monkeypatch):
    machine(cpus=2, load=0.0)  # quiet: two idle CPUs
    assert threads.default_threads(most=1) == 1
    assert threads.default_threads(most=4) == 2  # a cap above what is idle changes nothing
    assert threads.set_threads(None, most=1).threads == torch.get_num_threads() == 1
    assert threads.set_threads(2, most=1).threads == 2  # --threads overrides the cap
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert threads.default_threads(most=1) == 2  # so does OMP_NUM_THREADS


def test_the_tiny_pretraining_preset_runs_on_one_thread():
    from geomola.runs.config import load_config

    # its VAE steps ran no faster on two threads and its latent-model steps slower (benchmarks/RESULTS.md)
    assert load_config("pretrain/tiny", None, {}).options.max_threads == 1
    assert load_config("pretrain/rlbench", None, {}).options.max_threads is None
