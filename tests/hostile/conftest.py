"""Fixtures of the hostile-input suite: a small converted dataset and a webdataset export of it to tamper with."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

import geomola


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory) -> Path:
    """A valid two-camera converted dataset (3 episodes of 8 frames, 16x16, 2 shards), written once per session."""
    from tests.fixtures.synthetic import write_synthetic_dataset

    return write_synthetic_dataset(tmp_path_factory.mktemp("hostile") / "ds", n_episodes=3, length=8,
                                   cameras=("front", "wrist"), size=(16, 16))


@pytest.fixture
def dataset_copy(small_dataset, tmp_path) -> Path:
    """A private copy of `small_dataset` a test may corrupt."""
    return Path(shutil.copytree(small_dataset, tmp_path / "ds"))


@pytest.fixture(scope="session")
def small_export(small_dataset, tmp_path_factory) -> Path:
    """The frame-window sampler of `small_dataset` exported as train (episodes 0, 1) and val (2), 4 samples a shard."""
    pytest.importorskip("webdataset")
    from geomola.data.wds_codec import encode_sample
    from geomola.data.wds_export import entry_bytes, export_training_samples
    from geomola.data.windows import FrameWindowDataset

    ds = geomola.open_dataset(small_dataset)
    train = FrameWindowDataset(ds, episodes=[0, 1], window=2, cameras=["front"])
    val = FrameWindowDataset(ds, episodes=[2], window=2, cameras=["front"])
    out = tmp_path_factory.mktemp("hostile") / "wds"
    export_training_samples(ds, out, "pretrain", {"train": train, "val": val},
                            4 * entry_bytes(encode_sample(train[0])) + 2 * 10240)
    return out


@pytest.fixture
def export_copy(small_export, tmp_path) -> Path:
    """A private copy of `small_export` a test may tamper with."""
    return Path(shutil.copytree(small_export, tmp_path / "wds"))
