"""--threads on every command that trains or samples: parsed, applied to torch before the work starts, and
OpenMP's passive wait policy set by the console script before torch starts (unless the user chose one)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
import typer.main
from typer.testing import CliRunner

from geomola.cli.app import app

runner = CliRunner()

# the commands that run torch models (training, sampling, encoding)
TORCH_COMMANDS = [
    "pretrain",
    "train-policy",
    "evaluate",
    "inspect-codes",
    "rollout aloha-sim",
    "demo",
    "view",
    "export webdataset",
]


def command(name: str):
    """The click command `geomola NAME`."""
    cmd = typer.main.get_command(app)
    for word in name.split():
        cmd = cmd.commands[word]
    return cmd


@pytest.fixture
def trainers(monkeypatch):
    """The thread count torch had when `pretrain` / `train-policy` would start training (trainers replaced)."""
    import geomola.train.policy as policy
    import geomola.train.pretrain as pretrain

    seen: dict[str, int] = {}

    def recorder(kind: str, result):
        def record(cfg, data, out, **kw):
            seen[kind] = torch.get_num_threads()
            return result

        return record

    monkeypatch.setattr(pretrain, "run_pretrain", recorder("pretrain", None))
    monkeypatch.setattr(policy, "run_train_policy", recorder("train-policy", {"step": 0}))
    return seen


@pytest.mark.parametrize("name", TORCH_COMMANDS)
def test_every_torch_command_takes_threads(name):
    (param,) = [p for p in command(name).params if p.name == "threads"]
    assert param.opts == ["--threads"] and param.default is None  # None: the machine-dependent default


def test_threads_reach_torch_before_training(trainers, tmp_path, torch_threads):
    torch.set_num_threads(2)
    for cmd, extra in (("pretrain", []), ("train-policy", ["--no-latents"])):
        for n in (1, 2):
            out = tmp_path / f"{cmd}-{n}"
            args = [cmd, "--data", str(tmp_path), "--out", str(out), *extra, "--threads", str(n)]
            r = runner.invoke(app, args)
            assert r.exit_code == 0, r.output
            assert trainers[cmd] == n
            assert f"torch {n} thread" in r.output  # the setting is printed


def test_without_threads_the_load_decides(trainers, tmp_path, torch_threads, machine):
    for load, expected in ((0.1, 2), (1.2, 1)):
        machine(cpus=2, load=load)
        out = tmp_path / f"run{load}"
        r = runner.invoke(app, ["pretrain", "--data", str(tmp_path), "--out", str(out), "--preset", "rlbench"])
        assert r.exit_code == 0, r.output
        assert trainers["pretrain"] == expected


def test_the_tiny_preset_takes_one_thread_unless_told_otherwise(trainers, tmp_path, torch_threads, machine):
    machine(cpus=2, load=0.0)  # quiet: two idle CPUs, yet tiny's options.max_threads is 1
    cases = (([], 1), (["--threads", "2"], 2), (["--set", "options.max_threads=2"], 2))
    for i, (extra, expected) in enumerate(cases):
        out = tmp_path / f"run{i}"
        r = runner.invoke(app, ["pretrain", "--data", str(tmp_path), "--out", str(out), "--preset", "tiny", *extra])
        assert r.exit_code == 0, r.output
        assert trainers["pretrain"] == expected
        assert f"torch {expected} thread" in r.output


def wait_policy_seen(env: dict[str, str], tmp_path) -> tuple[str, subprocess.CompletedProcess]:
    """GOMP_SPINCOUNT as OpenMP reports it at start-up when `python -m geomola.cli.app evaluate` loads torch.

    The policy folder does not exist: the command applies --threads (importing torch), then stops with
    one error line (exit 1). Skips where torch's OpenMP does not report itself (not libgomp).
    """
    env = {**env, "OMP_DISPLAY_ENV": "verbose", "COLUMNS": "200", "NO_COLOR": "1"}
    args = [sys.executable, "-m", "geomola.cli.app", "evaluate", "--policy", "nosuch", "--data", "d", "--threads", "1"]
    r = subprocess.run(args, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    spin = [line.split("=")[1].strip(" '") for line in r.stderr.splitlines() if "GOMP_SPINCOUNT" in line]
    if not spin:
        pytest.skip("torch's OpenMP runtime does not print GOMP_SPINCOUNT (not GNU OpenMP)")
    return spin[0], r


def test_the_console_script_sets_the_passive_wait_policy_before_torch_starts(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    spin, r = wait_policy_seen(env, tmp_path)
    assert spin == "0", r.stderr  # passive: no spinning (libgomp's default spins 300000 rounds)
    assert "torch 1 thread (inter-op 1), OpenMP wait passive" in r.stdout
    assert r.returncode == 1 and "no such policy run folder" in r.stderr


def test_a_wait_policy_the_user_set_is_kept(tmp_path):
    spin, r = wait_policy_seen({**os.environ, "OMP_WAIT_POLICY": "ACTIVE"}, tmp_path)
    assert int(spin) > 300_000, r.stderr  # active: spins far longer than the default
    assert "OpenMP wait active" in r.stdout


def test_importing_the_cli_does_not_start_torch():
    """The passive policy can only be set before torch is imported: no command module may import it at load."""
    code = "import sys, geomola.cli.app; print('torch' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stderr
