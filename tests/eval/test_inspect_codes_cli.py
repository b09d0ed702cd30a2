"""inspect-codes end to end: the driver on a tiny model over the synthetic dataset, and the CLI on a pretrain run."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch

from geomola.data.dataset import open_dataset
from geomola.data.sampling import split_episodes
from geomola.eval import inspect_codes as ic
from geomola.runs import codes as rc
from geomola.runs import latent_run as rl
from geomola.schemas.generate import load_schema
from tests.fixtures.tiny_models import tiny_latent_model as tiny_model

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    from tests.fixtures.synthetic import write_synthetic_dataset

    root = tmp_path_factory.mktemp("inspect")
    return write_synthetic_dataset(root / "ds", n_episodes=4, length=10)


@pytest.fixture()
def run(dataset, tmp_path) -> rl.LoadedRun:
    ds = open_dataset(dataset)
    (tmp_path / "run").mkdir()
    return rl.LoadedRun(tmp_path / "run", step=7, model=tiny_model(ds), val_episodes=0.25, val_seed=3)


def test_window1_encoding_equals_the_models_own_window_batch(dataset, run):
    """The widened current-frame batch gives the same codes as a real window-w batch of the same frames."""
    from geomola.data.windows import FrameWindowDataset, collate_windows

    ds = open_dataset(dataset)
    codes = rc.encode_frames(run, ds, [1], show_progress=False)[1]
    windows = FrameWindowDataset(ds, episodes=[1], window=run.window, cameras=["front"], image_size=(16, 16))
    batch = collate_windows([windows[i] for i in range(len(windows))])
    batch["instruction"] = [ds.episodes[1].instructions[0]] * len(windows)
    np.testing.assert_array_equal(codes, run.model.encode_codes(batch).numpy())
    assert codes.shape == (10, 4) and codes.min() >= 0 and codes.max() < 8
    # the encoder reads the current frame only: a run's stride and future window do not change the
    # codes, so the policy's window-1 codes are those of the pretraining windows whatever their frames
    for stride, future in ((3, "stride"), (2, "keypose")):
        other = FrameWindowDataset(
            ds, [1], window=run.window, cameras=["front"], image_size=(16, 16), stride=stride, future=future
        )
        batch = collate_windows([other[i] for i in range(len(other))])
        assert not torch.equal(batch["rgb_past"][:, 0], windows[0]["rgb_past"][0].expand_as(batch["rgb_past"][:, 0]))
        batch["instruction"] = [ds.episodes[1].instructions[0]] * len(other)
        np.testing.assert_array_equal(codes, run.model.encode_codes(batch).numpy())


def test_assignments_are_cached_and_read_back(dataset, run):
    ds = open_dataset(dataset)
    first, path, encoded = rc.assignments(run, ds, [0, 2], show_progress=False)
    assert encoded == 20 and path.parent == run.path / "inspect" and path.exists()
    again, path2, encoded2 = rc.assignments(run, ds, [0, 2], show_progress=False)
    assert path2 == path and encoded2 == 0
    for e in (0, 2):
        np.testing.assert_array_equal(first[e], again[e])
    _, _, encoded3 = rc.assignments(run, ds, [0, 1, 2], show_progress=False)  # only episode 1 is new
    assert encoded3 == 10
    other = rl.LoadedRun(run.path, step=8, model=run.model)
    assert rc.cache_path(other, ds) != path  # another checkpoint step, another file


def test_future_ends_known_answers():
    keys = [3, 8, 9]  # the synthetic fixture's keyposes at length 10
    ends, real = ic.future_ends(10, keys, 2, 1, "keypose")
    assert ends.tolist() == [3, 3, 3, 8, 8, 8, 8, 8, 9, 9] and real.tolist() == [True] * 9 + [False]
    ends, real = ic.future_ends(10, keys, 2, 3, "stride")
    assert ends.tolist() == [6, 7, 8, 9, 9, 9, 9, 9, 9, 9] and real.tolist() == [True] * 4 + [False] * 6


def test_keypose_run_reports_motion_to_the_next_keypose(dataset, run, tmp_path):
    ds = open_dataset(dataset)
    motion, horizon = ic.frame_motions(ds, [0, 1], run.window, 1, "keypose")
    assert horizon == 2  # spans 3, 2, 1, 5, 4, 3, 2, 1, 1 frames: mean 2.4
    pose = np.asarray(ds.episode(1)["ee_pose"], np.float64)
    ends = [3, 3, 3, 8, 8, 8, 8, 8, 9, 9]
    np.testing.assert_allclose(motion.translation[10:], pose[ends, :, :3] - pose[:, :, :3])
    assert motion.complete.sum() == 18
    keyed = rl.LoadedRun(run.path, step=7, model=run.model, future="keypose")
    res = ic.inspect_codes(dataset, keyed, "all", json_path=tmp_path / "k.json", show_progress=False)
    doc = json.loads((tmp_path / "k.json").read_text())
    jsonschema.validate(doc, load_schema("inspect_report.schema.json"))
    assert doc["motion"]["future"] == "keypose" and doc["motion"]["frames"] == 4 * 9
    assert res.report.motion.horizon == 2


def test_val_split_is_the_pretraining_split():
    train, val = split_episodes(20, 0.25, 3)
    assert ic.select_episodes(20, "val", 0.25, 3) == val
    assert ic.select_episodes(20, "train", 0.25, 3) == train
    assert ic.select_episodes(20, "all", 0.25, 3) == list(range(20))


def test_parse_tuple_checks_length_and_range():
    assert ic.parse_tuple("[1, 1, 5, 7]", 4, 8) == [1, 1, 5, 7]
    with pytest.raises(Exception, match="4 codes"):
        ic.parse_tuple("1,2,3", 4, 8)
    with pytest.raises(Exception, match="0..7"):
        ic.parse_tuple("1,2,3,9", 4, 8)


def test_pick_scenes_spreads_over_episodes_then_frames():
    from geomola.eval.transfer import pick_scenes

    assert pick_scenes([10, 10, 10, 10, 10], 3, 1) == [(0, 1), (2, 1), (4, 1)]
    assert pick_scenes([10, 7], 4, 1) == [(0, 1), (1, 1), (0, 9), (1, 6)]


def test_displacement_of_a_lowered_patch():
    from geomola.eval.transfer import displacement

    ref = np.zeros((4, 4, 3))
    pred = ref.copy()
    pred[:2, :2, 2] -= 0.03  # 4 of 16 pixels move down 3 cm
    pred += 0.001  # VAE-like noise below the threshold
    valid = np.ones((4, 4), bool)
    valid[3, 3] = False
    frac, mean, moving = displacement(pred, ref, valid, 0.01)
    assert frac == pytest.approx(4 / 15) and len(moving) == 4
    np.testing.assert_allclose(mean, [0.001, 0.001, -0.029])


def _check_png(path: Path) -> tuple[int, int]:
    """The file is a PNG matplotlib can read; its (height, width)."""
    from matplotlib.image import imread

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 0
    return img.shape[:2]


def test_inspect_report_validates_and_plots_are_pngs(dataset, run, tmp_path):
    res = ic.inspect_codes(
        dataset,
        run,
        "all",
        json_path=tmp_path / "r.json",
        plots_dir=tmp_path / "plots",
        transfer="1,2,3,4",
        scenes=3,
        show_progress=False,
    )
    doc = json.loads((tmp_path / "r.json").read_text())
    jsonschema.validate(doc, load_schema("inspect_report.schema.json"))
    assert doc["codebook"]["num_frames"] == 40 and len(doc["codebook"]["positions"]) == 4
    assert sum(doc["codebook"]["positions"][0]["counts"]) == 40
    assert doc["tasks"]["names"] == ["lift_box", "push_box"]
    assert len(doc["transfer"]["scenes"]) == 3 and doc["transfer"]["codes"] == [1, 2, 3, 4]
    names = sorted(Path(p).name for p in doc["plots"])
    assert names == ["code_motion.png", "code_usage.png", "task_codes.png", "transfer-1-2-3-4.png"]
    for p in doc["plots"]:
        _check_png(Path(p))
    # the report's code-to-motion rows agree with the episodes' own end-effector motion
    ds = open_dataset(dataset)
    motion, horizon = ic.frame_motions(ds, range(4), run.window)
    assert horizon == run.window and doc["motion"]["horizon"] == horizon and doc["motion"]["future"] == "stride"
    row = res.motion_positions[0].codes[0]
    mask = (res.codes[:, 0] == row.codes[0]) & motion.complete  # frames whose horizon stays in the episode
    assert doc["motion"]["frames"] == 4 * (10 - run.window) and row.count == mask.sum()
    np.testing.assert_allclose(row.translation_mean[0], motion.translation[mask, 0].mean(0), atol=1e-9)
    assert res.encoded_now == 40
    per_ep, _, _ = rc.assignments(run, ds, range(4), show_progress=False)
    for scene in doc["transfer"]["scenes"]:  # the scenes' own codes are the cached ones
        assert scene["encoded_codes"] == per_ep[scene["episode"]][scene["frame"]].tolist()
    again = ic.inspect_codes(dataset, run, "val", show_progress=False)
    assert again.encoded_now == 0 and again.report.episode_indices == split_episodes(4, 0.25, 3)[1]


def tiny_pretrain_run(data: Path, out: Path, image: int = 32, steps: int = 4) -> Path:
    """A `tiny`-preset pretraining run cut to a few steps per stage (the pretraining module's own API)."""
    from geomola.runs.config import load_config
    from geomola.train.pretrain import run_pretrain

    cfg = load_config(
        "pretrain/tiny",
        None,
        {
            "vae_train.steps": steps,
            "train.steps": steps,
            "vae_train.batch_size": 4,
            "train.batch_size": 4,
            "vae_train.log_every": steps,
            "train.log_every": steps,
            "model.image_size": [image, image],
            "options.rgb_vae_steps": steps,
            "options.calib_frames": 16,
            "options.eval_windows": 2,
            "options.eval_batch": 2,
            "options.eval_steps": 2,
            "data.val_episodes": 0.25,
            "data.val_seed": 5,
        },
    )
    run_pretrain(cfg, data, out, log=lambda _: None)
    return out


def _cli_end_to_end(data: Path, run_dir: Path, tmp_path: Path, scenes: int) -> dict:
    """Run inspect-codes from the CLI with every output; check the JSON, the plots and the read-back."""
    from typer.testing import CliRunner

    from geomola.cli.app import app

    report, plots = tmp_path / "r.json", tmp_path / "plots"
    out = CliRunner().invoke(
        app,
        [
            "inspect-codes",
            "--data",
            str(data),
            "--latents",
            str(run_dir),
            "--json",
            str(report),
            "--plots",
            str(plots),
            "--transfer",
            "0,1,2,3",
            "--scenes",
            str(scenes),
        ],
    )
    assert out.exit_code == 0, out.output
    assert "code usage per position" in out.output and "task information" in out.output
    assert "probe: the next-keypose displacement and gripper change from each input" in out.output
    doc = json.loads(report.read_text())
    jsonschema.validate(doc, load_schema("inspect_report.schema.json"))
    assert len(doc["plots"]) == 4
    for p in doc["plots"]:
        _check_png(Path(p))
    assert len(doc["transfer"]["scenes"]) == scenes
    again = CliRunner().invoke(
        app, ["inspect-codes", "--data", str(data), "--latents", str(run_dir), "--episodes", "val", "--no-probe"]
    )
    assert again.exit_code == 0 and "read back" in again.output, again.output
    assert "probe:" not in again.output and "probe skipped" not in again.output
    return doc


@pytest.mark.slow
def test_cli_on_a_tiny_pretrain_run(dataset, tmp_path):
    """`geomola inspect-codes` on a run `run_pretrain` trained (tiny, a few steps) on the synthetic dataset."""
    run_dir = tiny_pretrain_run(dataset, tmp_path / "run")
    doc = _cli_end_to_end(dataset, run_dir, tmp_path, scenes=3)
    assert doc["run"]["checkpoint_step"] == 4 and doc["run"]["num_codes"] == 64
    # the pretraining config's split (val 0.25, seed 5) is the one --episodes val uses
    loaded = rl.load_run(run_dir)
    assert (loaded.val_episodes, loaded.val_seed) == (0.25, 5)


@pytest.mark.slow
def test_cli_on_the_real_rlbench_sample(rlbench_converted, tmp_path):
    """The same on the tiny pretrain run of the real RLBench open_drawer sample."""
    run_dir = tiny_pretrain_run(rlbench_converted, tmp_path / "run", image=64)
    doc = _cli_end_to_end(rlbench_converted, run_dir, tmp_path, scenes=2)
    assert (
        doc["dataset"]["source"] == "rlbench"
        and doc["codebook"]["num_frames"] == open_dataset(rlbench_converted).num_frames
    )


def test_cli_bad_run_folder_is_a_clear_error(dataset, tmp_path):
    from typer.testing import CliRunner

    from geomola.cli.app import app

    out = CliRunner().invoke(app, ["inspect-codes", "--data", str(dataset), "--latents", str(tmp_path / "nope")])
    assert out.exit_code != 0
    assert "nope" in str(out.exception) or "nope" in out.output


def test_probe_section_is_reported_printed_and_skipped_when_too_few_episodes(dataset, run, tmp_path):
    from geomola.cli.console import console
    from geomola.cli.inspect_codes import print_report

    res = ic.inspect_codes(dataset, run, "all", json_path=tmp_path / "p.json", show_progress=False)
    doc = json.loads((tmp_path / "p.json").read_text())
    jsonschema.validate(doc, load_schema("inspect_report.schema.json"))
    probe = doc["probe"]
    # keyposes 3, 8, 9 of 10 frames: frames 0..8 observe the next keypose, in each of the 4 episodes
    assert (probe["status"], probe["samples"], probe["episodes"], probe["folds"]) == ("ok", 36, 4, 4)
    assert [i["input"] for i in probe["inputs"]] == ["codes", "observation", "codes+observation", "chance"]
    assert sum(probe["gripper_classes"].values()) == 36 * probe["arms"]
    by = {i["input"]: i for i in probe["inputs"]}
    assert by["codes"]["features"] == run.positions * run.num_codes and by["chance"]["features"] == 0
    assert by["chance"]["displacement_r2"] <= 0.02
    # the codes row is the probe of the inspected frames' own codes (frames 0..8 of each episode)
    from geomola.eval import code_probe as cp
    from geomola.eval.probe_samples import code_features

    ds = open_dataset(dataset)
    pose = [np.asarray(ds.episode(e)["ee_state"], np.float64) for e in range(4)]
    targets = [3, 3, 3, 8, 8, 8, 8, 8, 9]
    disp = np.concatenate([p[targets, :, :3] - p[:9, :, :3] for p in pose])
    grip = np.concatenate([cp.gripper_change_classes(p[:9, :, 7], p[targets, :, 7]) for p in pose])
    own = res.codes.reshape(4, 10, -1)[:, :9].reshape(36, -1)
    (codes, chance), _ = cp.probe({"codes": code_features(own, run.num_codes)}, disp, grip, np.repeat(range(4), 9))
    assert by["codes"]["displacement_r2"] == pytest.approx(codes.displacement_r2)
    assert by["codes"]["gripper_accuracy"] == pytest.approx(codes.gripper_accuracy)
    assert by["chance"]["displacement_median_cm"] == pytest.approx(chance.displacement_median_cm)
    with console.capture() as cap:
        print_report(res.report)
    assert (
        "probe: the next-keypose displacement and gripper change from each input (36 samples, 4 episodes, 4 folds"
        in cap.get()
    )
    assert ic.inspect_codes(dataset, run, "all", show_progress=False, probe=False).report.probe is None
    val = ic.inspect_codes(dataset, run, "val", show_progress=False).report.probe  # one val episode
    assert val.status == "skipped" and "at least 2 episodes" in val.message and val.inputs == []
    with console.capture() as cap:
        print_report(ic.inspect_codes(dataset, run, "val", show_progress=False).report)
    assert "probe skipped: the probe needs keypose samples in at least 2 episodes" in cap.get()
