"""`geomola demo DIR --quick` end to end through the CLI: every stage's output exists and is listed."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from geomola.cli.app import app
from tests.sim.conftest import gl_ok  # noqa: F401 - the headless-GL skip fixture

pytest.importorskip("mujoco", reason="mujoco is not installed (pip install 'geomola[sim]')")
pytest.importorskip("gym_aloha", reason="gym-aloha is not installed (pip install 'geomola[sim]')")

runner = CliRunner()

EXPECTED = {  # stage -> files its output folder must hold
    "record": ["calibration.json", "instructions.json", "episode_0.hdf5"],
    "convert": ["manifest.json"],
    "pretrain": ["config.yaml", "vae/metrics.json", "latents/eval.json"],
    "policy": ["config.yaml"],
    "inspect": ["report.json", "code_usage.png"],
    "evaluate": ["evaluation.json", "trajectories.png"],
    "rollout": ["rollout.json", "episode_000_seed100000.mp4"],
}


@pytest.mark.slow
@pytest.mark.sim
def test_demo_quick_runs_every_stage(tmp_path, gl_ok):  # noqa: F811 - the fixture imported above
    out = tmp_path / "demo"
    r = runner.invoke(app, ["demo", str(out), "--quick"])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["quick"] is True
    stages = {s["name"]: s for s in summary["stages"]}
    assert list(stages) == list(EXPECTED)
    for name, files in EXPECTED.items():
        folder = out / stages[name]["output"].split(str(out) + "/")[-1]
        for f in files:
            assert (folder / f).is_file(), f"{name}: {folder / f} missing"
        assert stages[name]["figure"] and f"done {name} in" in r.output  # progress lines, unwrapped
        assert stages[name]["figure"] in r.output
    assert f"summary: {out / 'summary.json'}" in r.output
    assert any((out / "policy").rglob("*.safetensors"))
    rollout = json.loads((out / "rollout" / "rollout.json").read_text())
    assert rollout["episodes"] == 1 and sum(rollout["stages"].values()) == 1
    # the trained policy through the rollout command: table, JSON and a GIF
    report = tmp_path / "r.json"
    r = runner.invoke(
        app,
        [
            "rollout",
            "aloha-sim",
            "--policy",
            str(out / "policy"),
            "--episodes",
            "1",
            "--max-steps",
            "30",
            "--json",
            str(report),
            "--video",
            str(tmp_path / "v"),
            "--video-format",
            "gif",
        ],
    )
    assert r.exit_code == 0, r.output
    assert f"report: {report}" in r.output
    d = json.loads(report.read_text())
    assert d["episodes"] == 1 and d["per_episode"][0]["steps"] == 30 and d["per_episode"][0]["seed"] == 100_000
    assert len(list((tmp_path / "v").glob("*.gif"))) == 1
    # a second run into the same folder is refused without --overwrite, and replaces it with it
    r = runner.invoke(app, ["demo", str(out), "--quick"])
    assert r.exit_code != 0 and "--overwrite" in str(r.exception or r.output)


def test_demo_refuses_a_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    r = runner.invoke(app, ["demo", str(tmp_path), "--quick"])
    assert r.exit_code != 0
    assert "not a demo folder" in str(r.exception)
    assert (tmp_path / "notes.txt").read_text() == "mine"
