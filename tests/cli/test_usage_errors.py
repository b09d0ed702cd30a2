"""Usage mistakes through the real console script: click's usage line, one error line, exit 2, never a traceback.

Each case runs the installed `geomola` script (and `python -m geomola.cli.app`) in a subprocess, so the test
sees exactly what a user sees, whichever click typer ships with.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import typer.main

from geomola.cli import options
from geomola.cli.app import app

SCRIPT = Path(sys.executable).with_name("geomola")
ENTRY_POINTS = [[str(SCRIPT)], [sys.executable, "-m", "geomola.cli.app"]]


def leaf_commands() -> list[tuple[list[str], object]]:
    """Every runnable command as (words after `geomola`, click command), walked from the Typer app."""
    found = []

    def walk(command: object, words: list[str]) -> None:
        children = getattr(command, "commands", None)
        if children:
            for name, child in children.items():
                walk(child, [*words, name])
        else:
            found.append((words, command))

    walk(typer.main.get_command(app), [])
    return found


COMMANDS = {" ".join(words): command for words, command in leaf_commands()}
GROUPS = sorted({words[0] for words, _ in leaf_commands() if len(words) > 1})

# One wrong value per command (a malformed number, a value outside a closed set, a malformed size); the
# other arguments are filled so that only the wrong value is the mistake.
BAD_VALUES = {
    "info": ["info", "d", "--json=maybe"],
    "validate": ["validate", "d", "e"],
    "preview": ["preview", "d", "--episode", "first"],
    "pretrain": ["pretrain", "--data", "d", "--out", "r", "--preset", "huge"],
    "train-policy": ["train-policy", "--data", "d", "--out", "r", "--backbone", "vit"],
    "evaluate": ["evaluate", "--policy", "p", "--data", "d", "--sampler", "euler"],
    "inspect-codes": ["inspect-codes", "--data", "d", "--latents", "l", "--episodes", "test"],
    "demo": ["demo", "--seed", "zero"],
    "convert rlbench": ["convert", "rlbench", "r", "o", "--image-size", "12y"],
    "convert calvin": ["convert", "calvin", "r", "o", "--segments", "all"],
    "convert aloha": ["convert", "aloha", "r", "o", "--on-error", "ignore"],
    "record aloha-sim": ["record", "aloha-sim", "o", "--size", "big"],
    "rollout aloha-sim": ["rollout", "aloha-sim", "--policy", "p", "--video-format", "avi"],
    "export webdataset": ["export", "webdataset", "d", "w", "--for", "everything"],
    "export lerobot": ["export", "lerobot", "d", "w", "--video", "mpeg2"],
    "export 3dda": ["export", "3dda", "d", "w"],  # d does not exist
    "convert lerobot": ["convert", "lerobot", "r", "o", "--depth-scale", "deep"],
    "convert 3dda": ["convert", "3dda", "r", "o", "--jobs", "many"],
    "export ply": ["export", "ply", "d", "--frame", "last"],
    "export glb": ["export", "glb", "d", "--max-points", "0"],
    "view": ["view", "d", "--every", "0"],
    "plot": ["plot", "r", "--log", "wandb"],
}
# --threads below 1, on every command that has it (the other arguments filled as above)
BAD_THREADS = {
    "pretrain": ["pretrain", "--data", "d", "--out", "r", "--threads", "0"],
    "train-policy": ["train-policy", "--data", "d", "--out", "r", "--threads", "-1"],
    "evaluate": ["evaluate", "--policy", "p", "--data", "d", "--threads", "0"],
    "inspect-codes": ["inspect-codes", "--data", "d", "--latents", "l", "--threads", "0"],
    "demo": ["demo", "--threads", "-2"],
    "rollout aloha-sim": ["rollout", "aloha-sim", "--policy", "p", "--threads", "0"],
    "export webdataset": ["export", "webdataset", "d", "w", "--for", "policy", "--threads", "0"],
    "view": ["view", "d", "--threads", "0"],
}

# Options that parse one by one but contradict each other (or lack what they need): (arguments, words of the error)
POLICY = ["train-policy", "--data", "d", "--out", "r"]
CONTRADICTIONS = {
    "no-latents vs condition latents": ([*POLICY, "--no-latents", "--condition", "latents"], "contradicts"),
    "no-latents vs condition both": ([*POLICY, "--no-latents", "--condition", "both"], "contradicts"),
    "condition both without a run": ([*POLICY, "--condition", "both"], "--condition both needs --latents"),
    "condition latents without a run": ([*POLICY, "--condition", "latents"], "--condition latents needs --latents"),
    "default latents without a run": (POLICY, "--condition latents needs --latents"),
    "condition language with a run": ([*POLICY, "--condition", "language", "--latents", "l"], "unused"),
    "no-latents with a run": ([*POLICY, "--no-latents", "--latents", "l"], "unused"),
}


def run(entry: list[str], args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    """Run the CLI in TMP_PATH (so a mistake that slipped through writes nothing elsewhere)."""
    env = {**os.environ, "COLUMNS": "120", "NO_COLOR": "1"}
    return subprocess.run([*entry, *args], cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)


def assert_usage_mistake(result: subprocess.CompletedProcess, args: list[str]) -> None:
    """Exit 2, a usage line, exactly one error line, no traceback."""
    output = result.stdout + result.stderr
    assert "Traceback" not in output, f"geomola {' '.join(args)} printed a traceback:\n{output}"
    assert result.returncode == 2, f"geomola {' '.join(args)} exited {result.returncode}:\n{output}"
    lines = [line for line in output.splitlines() if line.strip()]
    assert lines[0].startswith("Usage: "), output
    errors = [line for line in lines if line.startswith("Error: ")]
    assert len(errors) == 1, output


def test_the_console_script_is_installed():
    assert SCRIPT.exists() or shutil.which("geomola"), "pip install -e . installs the geomola console script"


def test_every_command_has_a_bad_value_case():
    assert sorted(BAD_VALUES) == sorted(COMMANDS)


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_unknown_option(name, tmp_path):
    args = [*name.split(), "--no-such-option"]
    result = run(ENTRY_POINTS[0], args, tmp_path)
    assert_usage_mistake(result, args)
    assert "--no-such-option" in result.stderr


def test_every_command_with_threads_has_a_bad_threads_case():
    assert sorted(BAD_THREADS) == sorted(n for n, c in COMMANDS.items() if any(p.name == "threads" for p in c.params))


@pytest.mark.parametrize(
    "args", [*BAD_VALUES.values(), *BAD_THREADS.values()], ids=[*BAD_VALUES, *(f"{n} --threads" for n in BAD_THREADS)]
)
def test_bad_value(args, tmp_path):
    assert_usage_mistake(run(ENTRY_POINTS[0], args, tmp_path), args)
    assert not any(tmp_path.iterdir()), "a refused command wrote nothing"


@pytest.mark.parametrize(
    "name", sorted(name for name, command in COMMANDS.items() if any(p.required for p in command.params))
)
def test_missing_required_parameter(name, tmp_path):
    args = name.split()
    result = run(ENTRY_POINTS[0], args, tmp_path)
    assert_usage_mistake(result, args)
    assert "Missing" in result.stderr


@pytest.mark.parametrize("args, words", CONTRADICTIONS.values(), ids=list(CONTRADICTIONS))
def test_contradicting_options(args, words, tmp_path):
    result = run(ENTRY_POINTS[0], args, tmp_path)
    assert_usage_mistake(result, args)
    assert words in result.stderr
    assert not any(tmp_path.iterdir()), "a refused command wrote nothing"


def test_pretrain_without_data_is_a_usage_mistake(tmp_path):
    assert_usage_mistake(run(ENTRY_POINTS[0], ["pretrain"], tmp_path), ["pretrain"])


@pytest.mark.parametrize("group", ["", *GROUPS])
@pytest.mark.parametrize("entry", ENTRY_POINTS, ids=["script", "python-m"])
def test_unknown_command(entry, group, tmp_path):
    args = [*group.split(), "nosuch"]
    result = run(entry, args, tmp_path)
    assert_usage_mistake(result, args)
    assert "No such command 'nosuch'" in result.stderr


@pytest.mark.parametrize("entry", ENTRY_POINTS, ids=["script", "python-m"])
def test_help_exits_zero(entry, tmp_path):
    result = run(entry, ["--help"], tmp_path)
    assert result.returncode == 0 and "convert" in result.stdout and "Traceback" not in result.stderr


def test_closed_sets_match_the_library():
    from geomola.models import policy_presets, pretrain_presets
    from geomola.sim.aloha_env import TASKS

    assert set(typing.get_args(options.PresetName)) == set(policy_presets.PRESETS) == set(pretrain_presets.PRESETS)
    assert set(typing.get_args(options.SimTask)) == set(TASKS)
