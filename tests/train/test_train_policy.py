"""Policy training, loading, closed-loop `act` and offline evaluation, with and without motion latents."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import geomola
from geomola.eval.offline import evaluate_offline, evaluation_samples, plot_trajectories
from geomola.eval.policy_api import Policy
from geomola.runs import codes as rc
from geomola.runs.config import load_config
from geomola.runs.latent_run import load_run
from geomola.train import policy as tp
from tests.fixtures.tiny_models import tiny_pretrain_folder

torch.set_num_threads(2)


@pytest.fixture()
def latent_folder(synthetic_dataset, tmp_path):
    """A pretraining run folder of a tiny random model (a trained one takes minutes)."""
    return tiny_pretrain_folder(geomola.open_dataset(synthetic_dataset), tmp_path / "pretrain")


def _cfg(steps: int, **model):
    values = {
        "train.steps": steps,
        "train.ckpt_every": 2,
        "train.log_every": 2,
        **{f"model.{k}": v for k, v in model.items()},
    }
    return load_config("policy/tiny", None, values)


def _frame_obs(ds, episode: int, frame: int) -> dict:
    ep = ds.episode(episode)
    obs = {name: arr for name, arr in ds.read_frames(episode, frame, ["front/rgb", "front/pointmap"]).items()}
    obs["ee_state"] = ep["ee_state"][frame]
    obs["instruction"] = ep.instructions[0]
    return obs


def test_no_latents_train_load_act_evaluate(synthetic_dataset, tmp_path):
    out = tmp_path / "policy"
    result = tp.run_train_policy(_cfg(4, no_latents=True), synthetic_dataset, out, log=lambda s: None)
    assert result["step"] == 4 and (out / "config.yaml").is_file()
    ds = geomola.open_dataset(synthetic_dataset)
    policy = Policy.load(out, device="cpu")
    b = ds.statistics.workspace_bounds
    assert policy.model.config.workspace_lo == pytest.approx(list(b.lo))  # bounds from the data, no file
    a = policy.act(_frame_obs(ds, 0, 0))
    assert a["position"].shape == (1, 1, 3) and a["rotation"].shape == (1, 1, 4) and a["gripper"].shape == (1, 1)
    assert len(policy._history) == 0  # the start frame is no keypose
    policy.act(_frame_obs(ds, 0, int(ds.episodes[0].keyposes[0])))
    assert len(policy._history) == 1
    policy.reset()
    assert len(policy._history) == 0

    samples = evaluation_samples(policy, ds, "all", show_progress=False)
    report = evaluate_offline(policy, samples, batch_size=4, show_progress=False)
    assert report.overall.n == len(samples) and set(report.per_task) == {r.task for r in ds.episodes}
    assert sum(m.n for m in report.per_task.values()) == report.overall.n
    n_keys = max(len(r.keyposes) for r in ds.episodes)  # one group per target keypose index
    assert set(report.per_keypose) <= set(range(n_keys)) and 0 in report.per_keypose
    assert sum(m.n for m in report.per_keypose.values()) == report.overall.n
    assert report.sampler == "ddim" and report.steps == 10
    data = json.loads(report.save_json(tmp_path / "eval.json").read_text())
    assert {"overall", "per_task", "per_keypose", "samples"} <= set(data)
    assert plot_trajectories(report, tmp_path / "traj.png").stat().st_size > 1000


def test_latent_policy_uses_the_frozen_codebook_and_the_same_codes(synthetic_dataset, tmp_path, latent_folder):
    out = tmp_path / "policy"
    tp.run_train_policy(_cfg(2), synthetic_dataset, out, latents=latent_folder, log=lambda s: None)
    ds = geomola.open_dataset(synthetic_dataset)
    policy = Policy.load(out, device="cpu")
    latent_run = load_run(latent_folder, device="cpu")
    torch.testing.assert_close(policy.model.latent_codebook, latent_run.model.nsvq.codebook)
    assert policy.model.config.n_latents == 4 and policy.model.config.latent_dim == 8
    # act() encodes an observation exactly as training encoded the dataset frame
    codes, _, _ = rc.assignments(latent_run, ds, [1], show_progress=False)
    for frame in (0, 5):
        got = policy.encode_codes(_frame_obs(ds, 1, frame), ds.episodes[1].instructions[0])
        np.testing.assert_array_equal(got.numpy()[0], codes[1][frame])
    assert policy.act(_frame_obs(ds, 1, 0))["position"].shape == (1, 1, 3)
    report = evaluate_offline(policy, evaluation_samples(policy, ds, "val", show_progress=False), show_progress=False)
    assert report.overall.n > 0


def test_policy_folder_loads_alone_after_a_move(synthetic_dataset, tmp_path, latent_folder):
    """The policy folder carries the frozen encoder + codebook: copied elsewhere, with the pretraining
    run deleted, it loads and acts exactly as before."""
    import shutil

    out = tmp_path / "policy"
    tp.run_train_policy(_cfg(2), synthetic_dataset, out, latents=latent_folder, log=lambda s: None)
    saved = load_config(None, out / "config.yaml")
    assert saved.options.latents == str(latent_folder.resolve())  # paths stored resolved
    assert saved.data.path == str(synthetic_dataset.resolve())
    ds = geomola.open_dataset(synthetic_dataset)
    obs = _frame_obs(ds, 1, 3)
    before = Policy.load(out, device="cpu", seed=3)
    want_codes = before.encode_codes(obs, obs["instruction"])
    want = before.act(obs)
    moved = tmp_path / "elsewhere" / "policy-copy"
    shutil.copytree(out, moved)
    shutil.rmtree(latent_folder)
    shutil.rmtree(out)
    after = Policy.load(moved, device="cpu", seed=3)
    assert after.latent_run.path == moved / "latent_run"
    np.testing.assert_array_equal(after.encode_codes(obs, obs["instruction"]).numpy(), want_codes.numpy())
    got = after.act(obs)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key])
    # resuming the moved folder needs no --latents either: it trains on with its own copy
    result = tp.run_train_policy(
        load_config(None, moved / "config.yaml").with_overrides({"train.steps": 4}),
        synthetic_dataset,
        moved,
        resume=True,
        log=lambda s: None,
    )
    assert result["step"] == 4


def test_resume_continues_the_run(synthetic_dataset, tmp_path):
    out = tmp_path / "policy"
    tp.run_train_policy(_cfg(2, no_latents=True), synthetic_dataset, out, log=lambda s: None)
    with pytest.raises(geomola.errors.ConfigError, match="already holds"):
        tp.run_train_policy(_cfg(4, no_latents=True), synthetic_dataset, out, log=lambda s: None)
    result = tp.run_train_policy(_cfg(4, no_latents=True), synthetic_dataset, out, resume=True, log=lambda s: None)
    assert result["step"] == 4


def test_latent_policy_without_latents_is_a_clear_error(synthetic_dataset, tmp_path):
    with pytest.raises(geomola.errors.ConfigError, match="--latents"):
        tp.run_train_policy(_cfg(2), synthetic_dataset, tmp_path / "p", log=lambda s: None)


@pytest.mark.parametrize(
    "model, with_latents, saved",
    [({}, True, "latents"), ({"no_latents": True}, False, "language"), ({"condition": "both"}, True, "both")],
)
def test_a_saved_run_round_trips_its_condition(synthetic_dataset, tmp_path, latent_folder, model, with_latents, saved):
    """The default with a pretraining run is "latents", with no_latents "language"; Policy.load rebuilds it."""
    out = tmp_path / "policy"
    latents = latent_folder if with_latents else None
    tp.run_train_policy(_cfg(2, **model), synthetic_dataset, out, latents=latents, log=lambda s: None)
    assert load_config(None, out / "config.yaml").model.condition == saved
    policy = Policy.load(out, device="cpu")
    assert policy.model.config.conditioning == saved
    assert hasattr(policy.model, "word_embed") == (saved != "latents")
    assert hasattr(policy.model, "latent_proj") == (saved != "language")
    obs = _frame_obs(geomola.open_dataset(synthetic_dataset), 1, 2)
    if saved == "latents":  # the policy itself reads no instruction (the frozen encoder still may)
        assert policy.model.condition_tokens(policy_batch(policy, obs))[0].shape[1] == 1 + 4
    assert policy.act(obs)["position"].shape == (1, 1, 3)


def policy_batch(policy: Policy, obs: dict) -> dict:
    """The model batch `act` builds for one observation, without an instruction."""
    from geomola.eval.policy_api import policy_inputs

    batch = policy_inputs(obs, policy.cameras, policy.model.config.image_size)
    batch["ee_state"] = torch.as_tensor(obs["ee_state"])[None]
    batch["latent_codes"] = policy.encode_codes(obs, obs["instruction"])
    return batch


@pytest.mark.parametrize(
    "model, with_latents, legacy", [({"condition": "both"}, True, "both"), ({}, False, "language")]
)
def test_run_folders_saved_before_condition_load_as_they_were(
    synthetic_dataset, tmp_path, latent_folder, model, with_latents, legacy
):
    """A config.yaml without model.condition (runs before issue 15): "both" with latents, "language" without."""
    import yaml

    out = tmp_path / "policy"
    if not with_latents:
        model = {"no_latents": True}
    tp.run_train_policy(
        _cfg(2, **model), synthetic_dataset, out, latents=latent_folder if with_latents else None, log=lambda s: None
    )
    obs = _frame_obs(geomola.open_dataset(synthetic_dataset), 1, 2)
    want = Policy.load(out, device="cpu", seed=1).act(obs)
    data = yaml.safe_load((out / "config.yaml").read_text())
    del data["model"]["condition"]
    (out / "config.yaml").write_text(yaml.safe_dump(data))
    old = Policy.load(out, device="cpu", seed=1)  # the checkpoint loads into the same parameters
    assert old.model.config.condition is None and old.model.config.conditioning == legacy
    got = old.act(obs)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key])
    # resuming it keeps the old conditioning (its checkpoint has those parameters)
    cfg = load_config(None, out / "config.yaml").with_overrides({"train.steps": 3})
    assert tp.run_train_policy(cfg, synthetic_dataset, out, resume=True, log=lambda s: None)["step"] == 3
    assert load_config(None, out / "config.yaml").model.conditioning == legacy


@pytest.mark.slow  # ~40 s on a loaded 2-core box (test_policy.py's toy-batch version is the quick one)
def test_a_latents_policy_learns_through_the_trainer(synthetic_dataset, tmp_path, latent_folder):
    """condition=latents on the real trainer and samples (codes, no instruction in the model): 100 steps
    take the fixed-noise loss on the training samples well below that of 1 step from the same start."""
    from torch.utils.data import default_collate

    from geomola.runs.samples import policy_sets

    ds = geomola.open_dataset(synthetic_dataset)
    losses = {}
    for steps in (1, 100):
        out = tmp_path / f"policy{steps}"
        values = {
            "train.steps": steps,
            "train.ckpt_every": steps,
            "optim.warmup_steps": 5,
            "model.condition": "latents",
        }
        tp.run_train_policy(
            load_config("policy/tiny", None, values), synthetic_dataset, out, latents=latent_folder, log=lambda s: None
        )
        policy = Policy.load(out, device="cpu")
        train_set, _ = policy_sets(load_config(None, out / "config.yaml"), ds, policy.latent_run, augment=False)
        batch = default_collate([train_set[i] for i in range(len(train_set))])
        del batch["instruction"]
        torch.manual_seed(0)
        with torch.no_grad():
            losses[steps] = float(policy.model.loss(batch)[0])
    assert losses[100] < 0.5 * losses[1], losses


def test_cli_train_policy_and_evaluate(synthetic_dataset, tmp_path):
    from geomola.cli.app import app

    runner = CliRunner()
    out = tmp_path / "policy"
    res = runner.invoke(
        app,
        [
            "train-policy",
            "--data",
            str(synthetic_dataset),
            "--out",
            str(out),
            "--no-latents",
            "--steps",
            "2",
            "--set",
            "model.embedding_dim=24",
            "--set",
            "model.num_heads=2",
        ],
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app,
        [
            "evaluate",
            "--policy",
            str(out),
            "--data",
            str(synthetic_dataset),
            "--episodes",
            "all",
            "--sampler",
            "ddpm",
            "--out",
            str(tmp_path / "ev"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "overall" in res.output
    data = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert data["sampler"] == "ddpm" and data["steps"] is None and data["overall"]["n"] > 0
    assert (tmp_path / "ev" / "trajectories.png").is_file()


@pytest.mark.slow
def test_tiny_policy_overfits_a_real_rlbench_demo(rlbench_converted, tmp_path):
    """Issue 5: the tiny preset overfits the real open_drawer demos; next-keypose error < 2 cm with DDIM-10."""
    # measured: 800 steps give 1.02 cm, 0.9 deg, gripper 9/9 (17 min on a loaded 2-core box, ~2 min idle)
    values = {
        "model.no_latents": True,
        "train.steps": 800,
        "train.batch_size": 8,
        "train.log_every": 100,
        "train.ckpt_every": 800,
        "data.val_episodes": 0,
        "options.augment": False,
    }
    out = tmp_path / "policy"
    tp.run_train_policy(load_config("policy/tiny", None, values), rlbench_converted, out, log=lambda s: None)
    ds = geomola.open_dataset(rlbench_converted)
    policy = Policy.load(out, device="cpu", sampler="ddim", steps=10)
    report = evaluate_offline(policy, evaluation_samples(policy, ds, "all", show_progress=False), show_progress=False)
    assert report.overall.n == sum(len(r.keyposes) for r in ds.episodes)
    assert report.overall.position_error_cm < 2.0, report.overall
    assert report.overall.rotation_error_deg < 5.0, report.overall
    assert report.overall.gripper_accuracy >= 0.85, report.overall
