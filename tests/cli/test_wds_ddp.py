"""`geomola export webdataset` end to end, and DDP training from the export under torchrun."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

import geomola
from geomola.cli.app import app
from geomola.data.wds_codec import encode_sample
from geomola.data.wds_export import entry_bytes, export_training_samples
from geomola.errors import ConfigError
from tests.fixtures.synthetic import write_synthetic_dataset

pytest.importorskip("webdataset")  # the optional `wds` extra

runner = CliRunner()


def test_export_webdataset_cli_writes_resumes_and_refuses_other_options(tmp_path):
    ds = write_synthetic_dataset(tmp_path / "ds", n_episodes=3, length=8)
    wds = tmp_path / "wds"
    args = ["export", "webdataset", str(ds), str(wds), "--for", "pretrain", "--preset", "tiny", "--shard-size", "400KB"]
    r = runner.invoke(app, args)
    assert r.exit_code == 0, r.output
    index = json.loads((wds / "index.json").read_text())
    assert index["kind"] == "pretrain" and index["options"]["sampler"]["window"] == 2
    sampler = index["options"]["sampler"]
    assert sampler["pointmap_input"] == "range" and sampler["range_box"][0] < sampler["range_box"][1]  # tiny's
    train = index["splits"]["train"]
    assert train["samples"] == 16 and len(train["shards"]) > 1  # 2 of 3 episodes x 8 frames; 1 held out
    assert "train: 16 samples" in r.output and "val: 8 samples" in r.output
    stamp = {p.name: p.stat().st_mtime_ns for p in wds.glob("*.tar")}
    r = runner.invoke(app, args)  # complete: nothing rewritten
    assert r.exit_code == 0 and stamp == {p.name: p.stat().st_mtime_ns for p in wds.glob("*.tar")}
    r = runner.invoke(app, args[:-1] + ["1MB"])
    assert r.exit_code != 0 and isinstance(r.exception, ConfigError) and "other options" in str(r.exception)
    r = runner.invoke(app, args[:-1] + ["lots"])
    assert r.exit_code != 0 and "expected a number" in str(r.exception)


def test_a_range_run_from_an_export_without_its_range_box_is_refused_by_name(tmp_path):
    from geomola.data.wds_meta import open_export
    from geomola.runs.config import load_config
    from geomola.runs.samples import fill_pretrain_from_dataset

    ds = write_synthetic_dataset(tmp_path / "ds", n_episodes=3, length=8)
    wds = tmp_path / "wds"
    args = ["export", "webdataset", str(ds), str(wds), "--for", "pretrain", "--preset", "tiny"]
    assert runner.invoke(app, args).exit_code == 0
    cfg = load_config("pretrain/tiny")
    filled = fill_pretrain_from_dataset(cfg, open_export(str(wds))).latent_config()
    assert (filled.range_lo, filled.range_hi) == tuple(
        json.loads((wds / "index.json").read_text())["options"]["sampler"]["range_box"]
    )
    index = json.loads((wds / "index.json").read_text())
    del index["options"]["sampler"]["range_box"]  # as an export made before the range input
    (wds / "index.json").write_text(json.dumps(index))
    with pytest.raises(ConfigError, match=r"exported without rays and a range box.*pointmap_input=xyz"):
        fill_pretrain_from_dataset(cfg, open_export(str(wds)))


# --- DDP from an export under torchrun (2 gloo processes) ---------------------------------------

TORCHRUN = Path(sys.executable).with_name("torchrun")
needs_torchrun = pytest.mark.skipif(not TORCHRUN.exists(), reason="torchrun not installed next to python")

TRAINER_JOB = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import torch
    from geomola.data.wds_input import ShardSamples
    from geomola.train import Trainer, cleanup, rank, world_size
    from geomola.runs.config import RunConfig, TrainConfig

    torch.set_num_threads(1)
    wds, out, steps = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3])
    stream = ShardSamples(wds, batch_size=2, shuffle_buffer=4)
    model = torch.nn.Linear(8, 1)
    seen = []

    def loss_fn(batch, step):
        print(f"STEP {step}", file=sys.stderr, flush=True)
        seen.extend(zip(batch["episode"].tolist(), batch["frame"].tolist()))
        return (model(batch["ee_state_past"].mean(dim=(1, 2))) ** 2).mean(), {}

    cfg = RunConfig(kind="wdsddp", train=TrainConfig(batch_size=4, steps=steps, log_every=1, ckpt_every=100))
    result = Trainer(model, loss_fn, stream, cfg, out / "run").fit()
    torch.save({"steps": result.step, "seen": seen, "per_epoch": stream.steps_per_epoch}, out / f"rank{rank()}.pt")
    cleanup()
    """
)


def _env() -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
    }
    repo = str(Path(__file__).resolve().parents[2])
    env.update(OMP_NUM_THREADS="1", GOPEN_VERBOSE="1", PYTHONPATH=repo + os.pathsep + env.get("PYTHONPATH", ""))
    return env


def torchrun(args: list[str], logs: Path, timeout: int = 300) -> dict[int, str]:
    """Run `torchrun --nproc_per_node 2 ARGS` and assert a clean exit; returns each rank's stderr."""
    cmd = [str(TORCHRUN), "--standalone", "--nproc_per_node", "2", "--log-dir", str(logs), "--redirects", "3", *args]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=timeout)
    err = {r: "".join(p.read_text() for p in logs.rglob(f"{r}/stderr.log")) for r in (0, 1)}
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:] + err[0][-2000:] + err[1][-2000:]
    return err


def opened(stderr: str, before: str | None = None) -> set[str]:
    """The shard files webdataset opened (GOPEN_VERBOSE lines), all or those before the line `before`."""
    text = stderr.split(before + "\n")[0] if before else stderr
    return set(re.findall(r"GOPEN (\S+\.tar)", text))


@pytest.fixture(scope="module")
def pretrain_export(tmp_path_factory):
    """A tiny pretrain export with 5 uneven shards (7, 7, 7, 7, 2 windows)."""
    from geomola.data.windows import FrameWindowDataset

    root = tmp_path_factory.mktemp("wdsddp")
    ds = geomola.open_dataset(write_synthetic_dataset(root / "ds", n_episodes=3, length=10))
    windows = FrameWindowDataset(ds, window=2, cameras=["front"])
    export_training_samples(
        ds, root / "wds", "pretrain", {"train": windows}, 7 * entry_bytes(encode_sample(windows[0])) + 2 * 10240
    )
    return root / "wds"


@pytest.mark.slow
@needs_torchrun
def test_two_ranks_train_from_different_shards_with_equal_steps(pretrain_export, tmp_path):
    import torch

    script = tmp_path / "job.py"
    script.write_text(TRAINER_JOB)
    err = torchrun([str(script), str(pretrain_export), str(tmp_path), "20"], tmp_path / "logs")
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in (0, 1))
    assert r0["steps"] == r1["steps"] == 20  # 30 windows / (2 ranks x 2) -> 8 steps an epoch: 2.5 epochs
    assert r0["per_epoch"] == r1["per_epoch"] == 8
    assert len(r0["seen"]) == len(r1["seen"]) == 40
    assert not set(r0["seen"][:16]) & set(r1["seen"][:16])  # epoch 0: the ranks' samples are disjoint
    epoch0 = [opened(err[r], before="STEP 8") for r in (0, 1)]  # epoch 1 starts after step 8
    assert epoch0[0] and epoch0[1] and not epoch0[0] & epoch0[1]  # ... and so are their shards
    assert opened(err[0]) | opened(err[1]) == {str(p) for p in pretrain_export.glob("train-*.tar")}


def _train_policy_reads_webdataset() -> bool:
    """Whether geomola.train.policy has been wired to `--data WDS` (issue 8's integration)."""
    import inspect as pyinspect

    import geomola.train.policy as policy

    return "is_webdataset_path" in pyinspect.getsource(policy)


@pytest.mark.slow
@needs_torchrun
def test_torchrun_train_policy_from_an_export(tmp_path):
    if not _train_policy_reads_webdataset():
        pytest.skip("geomola.train.policy does not read webdataset exports yet (see issue 8's report for the change)")
    ds = write_synthetic_dataset(tmp_path / "ds", n_episodes=7, length=12)  # 3 keypose samples an episode
    wds = tmp_path / "wds"
    from geomola.runs.config import load_config
    from geomola.runs.sample_spec import export_policy_sets

    cfg = load_config("policy/tiny", None, {"model.no_latents": True})
    train, _, _ = export_policy_sets(cfg, geomola.open_dataset(ds))
    per_shard = 4 * entry_bytes(encode_sample(train[0])) + 2 * 10240
    r = runner.invoke(
        app,
        [
            "export",
            "webdataset",
            str(ds),
            str(wds),
            "--for",
            "policy",
            "--preset",
            "tiny",
            "--no-latents",
            "--shard-size",
            str(per_shard),
        ],
    )
    assert r.exit_code == 0, r.output
    index = json.loads((wds / "index.json").read_text())
    counts = [s["samples"] for s in index["splits"]["train"]["shards"]]
    assert counts == [4, 4, 4, 4, 2]  # 6 training episodes x 3; uneven: the ranks get 3 and 2 shards
    run = tmp_path / "run"
    # tiny: global batch 4 = 2 a rank; ceil(18 / 4) = 5 steps an epoch; 5 steps = exactly epoch 0
    err = torchrun(
        [
            "-m",
            "geomola.cli.app",
            "train-policy",
            "--data",
            str(wds),
            "--out",
            str(run),
            "--no-latents",
            "--preset",
            "tiny",
            "--steps",
            "5",
            "--set",
            "train.log_every=1",
        ],
        tmp_path / "logs",
    )
    train_opened = [{p for p in opened(err[rank]) if "/train-" in p} for rank in (0, 1)]
    assert train_opened[0] and train_opened[1] and not train_opened[0] & train_opened[1]
    assert train_opened[0] | train_opened[1] == {str(p) for p in wds.glob("train-*.tar")}
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in records if r["split"] == "train"]
    assert steps == [1, 2, 3, 4, 5]  # every step all-gathers the ranks' metrics: equal step counts or a hang
    assert any(r["split"] == "val" for r in records)
    assert (run / "checkpoints" / "latest").exists()
