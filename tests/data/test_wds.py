"""Webdataset export and input: exact samples, atomic/resumable shards, rank/worker splits, equal counts."""

from __future__ import annotations

import hashlib
import json
from collections import Counter

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import geomola
from geomola.data.keypose_samples import KeyposeSampleDataset
from geomola.data.wds_codec import compact, decode_sample, encode_sample
from geomola.data.wds_export import entry_bytes, export_split, export_training_samples, parse_bytes, read_index
from geomola.data.wds_input import ShardSamples, Unit, deal
from geomola.data.wds_meta import ExportedDataset, open_training_data
from geomola.data.wds_shards import is_webdataset_path
from geomola.data.windows import FrameWindowDataset
from geomola.errors import ConfigError, InputError

pytest.importorskip("webdataset")  # the optional `wds` extra

torch.set_num_threads(1)


def fingerprint(item: dict) -> str:
    """A hash of every key, dtype, shape and byte of a sample (equal hashes = identical samples)."""
    h = hashlib.sha256()
    for key, value in item.items():
        h.update(key.encode())
        if isinstance(value, torch.Tensor):
            arr = value.numpy()
            h.update(f"T{arr.dtype}{arr.shape}".encode() + np.ascontiguousarray(arr).tobytes())
        elif isinstance(value, np.ndarray):
            h.update(f"N{value.dtype}{value.shape}".encode() + np.ascontiguousarray(value).tobytes())
        else:
            h.update(f"{type(value).__name__}:{value!r}".encode())
    return h.hexdigest()


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from tests.fixtures.synthetic import write_synthetic_dataset

    root = write_synthetic_dataset(
        tmp_path_factory.mktemp("wds") / "ds", n_episodes=4, length=10, cameras=("front", "wrist"), size=(16, 16)
    )
    return geomola.open_dataset(root)


@pytest.fixture(scope="module")
def windows(ds):
    return FrameWindowDataset(ds, window=2, cameras=["front", "wrist"])


@pytest.fixture(scope="module")
def keyposes(ds):
    return KeyposeSampleDataset(ds, mode="trajectory", horizon=5)


def small_shards(dataset, n_per_shard: int) -> int:
    """A shard size in bytes that fits `n_per_shard` samples of `dataset`."""
    return n_per_shard * entry_bytes(encode_sample(dataset[0])) + 2 * 10240  # + the tar trailer


@pytest.fixture(scope="module")
def exported(ds, windows, tmp_path_factory):
    """The windows sampler exported as train (all but episode 3) and val (episode 3), 7 samples a shard."""
    train = FrameWindowDataset(ds, episodes=[0, 1, 2], window=2, cameras=["front", "wrist"])
    val = FrameWindowDataset(ds, episodes=[3], window=2, cameras=["front", "wrist"])
    out = tmp_path_factory.mktemp("wds") / "export"
    index = export_training_samples(ds, out, "pretrain", {"train": train, "val": val}, small_shards(windows, 7))
    return out, index, train, val


# --- units --------------------------------------------------------------------------------------


def test_parse_bytes_known_values():
    assert parse_bytes("1GB") == 10**9
    assert parse_bytes("200MB") == 200 * 10**6
    assert parse_bytes("512MiB") == 2**29
    assert parse_bytes("1.5kb") == 1500
    assert parse_bytes("4096") == 4096
    for bad in ("", "GB", "12 parsecs", "-1MB", "0"):
        with pytest.raises(ConfigError):
            parse_bytes(bad)


def test_codec_round_trip_is_bit_exact_and_compacts_only_losslessly():
    u8 = np.random.default_rng(0).integers(0, 256, (2, 3, 4, 4), dtype=np.uint8)
    half = np.random.default_rng(1).normal(size=(3, 5)).astype(np.float16).astype(np.float32)
    half[0, 0] = np.nan
    item = {
        "rgb": torch.from_numpy(u8).float() / 255.0,
        "rgb_sym": torch.from_numpy(u8.astype(np.float32) / 127.5 - 1.0),
        "pm": torch.from_numpy(half),
        "pose": torch.tensor([0.1234567, -2.0, 1e-9]),
        "mask": torch.tensor([True, False]),
        "counts": np.arange(4, dtype=np.int64),
        "instruction": "push the box",
        "episode": 3,
        "weight": 0.5,
    }
    assert compact(item["rgb"].numpy())[0] == "u8_unit"
    assert compact(item["rgb_sym"].numpy())[0] == "u8_sym"
    assert compact(item["pm"].numpy())[0] == "f16"
    assert compact(item["pose"].numpy())[0] == "raw"
    members = encode_sample(item)
    assert set(members) == {"rgb.npy", "rgb_sym.npy", "pm.npy", "pose.npy", "mask.npy", "counts.npy", "meta.json"}
    assert len(members["rgb.npy"]) == 128 + item["rgb"].numel()  # npy header + one byte per value
    back = decode_sample(members)
    assert list(back) == list(item)
    assert fingerprint(back) == fingerprint(item)
    assert isinstance(back["counts"], np.ndarray) and isinstance(back["rgb"], torch.Tensor)
    with pytest.raises(ValueError, match="tar member name"):
        encode_sample({"front.rgb": torch.zeros(1)})
    with pytest.raises(TypeError, match="cannot store"):
        encode_sample({"x": object()})


# --- export: exact samples ------------------------------------------------------------------------


def test_one_epoch_of_shards_equals_the_random_access_sampler(exported):
    out, index, train, val = exported
    assert index["splits"]["train"]["samples"] == len(train) == 30
    assert [s["samples"] for s in index["splits"]["train"]["shards"]] == [7, 7, 7, 7, 2]
    assert all(json.loads((out / n).read_text()) for n in ("manifest.json", "statistics.json", "episodes.json"))
    expected = Counter(fingerprint(train[i]) for i in range(len(train)))
    for buffer in (0, 16):  # stream order and through the shuffle buffer
        got = list(ShardSamples(str(out), resample=False, shuffle_buffer=buffer))
        assert Counter(fingerprint(x) for x in got) == expected
    first = next(iter(ShardSamples(str(out), resample=False, shuffle_buffer=0)))
    same = next(train[i] for i in range(len(train)) if train.locate(i) == (first["episode"], first["frame"]))
    assert list(first) == list(same)  # same keys in the same order, same types
    assert [type(v) for v in first.values()] == [type(v) for v in same.values()]
    assert fingerprint(first) == fingerprint(same)  # same dtypes, shapes and bytes
    val_got = list(ShardSamples(str(out), "val", resample=False, shuffle_buffer=0))
    assert Counter(fingerprint(x) for x in val_got) == Counter(fingerprint(val[i]) for i in range(len(val)))


def test_policy_samples_round_trip(keyposes, tmp_path):
    out = tmp_path / "kp"
    info = export_split(keyposes, out, "train", small_shards(keyposes, 3), options={"kind": "policy"})
    assert len(keyposes) == 12 and [s["samples"] for s in info["shards"]] == [3, 3, 3, 3]
    pattern = f"{out}/train-{{000000..000003}}.tar"  # no index.json beside: the epoch length is unknown
    with pytest.raises(ConfigError, match="samples_per_epoch"):
        ShardSamples(pattern)
    got = Counter(fingerprint(x) for x in ShardSamples(pattern, resample=False, shuffle_buffer=0))
    assert got == Counter(fingerprint(keyposes[i]) for i in range(len(keyposes)))


# --- export: atomic and resumable -----------------------------------------------------------------


class Flaky(torch.utils.data.Dataset):
    """A dataset whose item `fail_at` raises (until `fail_at` is cleared): an interrupted export."""

    def __init__(self, inner, fail_at=None):
        self.inner, self.fail_at, self.reads = inner, fail_at, []

    def __len__(self):
        return len(self.inner)

    def __getitem__(self, i):
        if i == self.fail_at:
            raise RuntimeError("disk vanished")
        self.reads.append(i)
        return self.inner[i]


def test_export_is_atomic_and_resumes_only_missing_shards(keyposes, tmp_path):
    out, size = tmp_path / "wds", small_shards(keyposes, 2)
    order = np.random.default_rng(0).permutation(len(keyposes))
    flaky = Flaky(keyposes, fail_at=int(order[5]))  # in the third shard
    with pytest.raises(RuntimeError, match="disk vanished"):
        export_split(flaky, out, "train", size, options={"v": 1})
    tars = sorted(p.name for p in out.glob("*.tar"))
    assert tars == ["train-000000.tar", "train-000001.tar"]  # complete shards only, never a partial one
    assert not (out / "index.json").exists()
    first_bytes = (out / "train-000000.tar").read_bytes()
    with pytest.raises(ConfigError, match="other options"):
        export_split(keyposes, out, "train", size, options={"v": 2})
    flaky.fail_at, flaky.reads = None, []
    info = export_split(flaky, out, "train", size, options={"v": 1})
    assert sorted(flaky.reads) == sorted(int(i) for i in order[4:])  # shards 0 and 1 were not rewritten
    assert (out / "train-000000.tar").read_bytes() == first_bytes
    assert not list(out.glob(".*.tmp"))
    assert sum(s["samples"] for s in info["shards"]) == len(keyposes)


def test_finished_export_refuses_other_options(ds, keyposes, tmp_path):
    out = tmp_path / "wds"
    export_training_samples(ds, out, "policy", {"train": keyposes}, small_shards(keyposes, 4), options={"preset": "a"})
    assert read_index(out)["kind"] == "policy"
    export_training_samples(ds, out, "policy", {"train": keyposes}, small_shards(keyposes, 4), options={"preset": "a"})
    with pytest.raises(ConfigError, match="other options"):
        export_training_samples(
            ds, out, "policy", {"train": keyposes}, small_shards(keyposes, 4), options={"preset": "b"}
        )


# --- splitting and equal counts ---------------------------------------------------------------------


def test_deal_is_disjoint_and_covering_also_with_more_readers_than_units():
    units = [Unit(f"s{i}", c) for i, c in enumerate([5, 3, 4])]
    for n in (1, 2, 3, 4, 7):
        taken = Counter()
        for k in range(n):
            for u in deal(units, n, k):
                taken.update((u.url, p) for p in range(u.offset, u.count, u.every))
        assert taken == Counter((u.url, p) for u in units for p in range(u.count)), n


@pytest.mark.parametrize("world,workers", [(1, 3), (2, 2), (3, 1), (4, 2)])
def test_rank_and_worker_readers_are_disjoint_and_cover_one_epoch(exported, world, workers):
    out, _, train, _ = exported
    keys = Counter()
    per_rank = []
    for rank in range(world):
        stream = ShardSamples(str(out), resample=False, shuffle_buffer=0, rank=rank, world_size=world)
        mine = [(x["episode"], x["frame"]) for w in range(workers) for x in stream.iter_reader(w, workers)]
        assert len(mine) == len(stream)
        per_rank.append({u.url for w in range(workers) for u in stream.reader_units(0, w, workers)})
        keys.update(mine)
    assert keys == Counter(train.locate(i) for i in range(len(train)))
    if world <= 5:  # 5 shards: every rank reads its own
        assert all(not (a & b) for i, a in enumerate(per_rank) for b in per_rank[i + 1 :])


@pytest.mark.parametrize("world,workers,batch", [(2, 1, 4), (3, 2, 2), (4, 3, 3)])
def test_resampled_epochs_give_every_rank_the_same_whole_batches(exported, world, workers, batch):
    out, _, train, _ = exported
    for epoch in (0, 1):
        counts = []
        for rank in range(world):
            stream = ShardSamples(str(out), batch_size=batch, shuffle_buffer=8, rank=rank, world_size=world)
            stream.set_epoch(epoch)
            per_worker = [len(list(stream.iter_reader(w, workers))) for w in range(workers)]
            assert all(n % batch == 0 for n in per_worker)
            counts.append(sum(per_worker))
        steps = -(-len(train) // (world * batch))
        assert counts == [steps * batch] * world


def test_dataloader_with_two_workers_resumes_mid_epoch(exported):
    out, _, train, _ = exported
    stream = ShardSamples(str(out), batch_size=4, shuffle_buffer=8, seed=3)
    loader = DataLoader(stream, batch_size=4, num_workers=2, persistent_workers=True)
    stream.set_epoch(1)
    full = [b["frame"].tolist() + b["episode"].tolist() for b in loader]
    assert len(full) == stream.steps_per_epoch == 8
    state = stream.sampler.state_dict(consumed=3 * 4)
    again = ShardSamples(str(out), batch_size=4, shuffle_buffer=8, seed=3)
    again.sampler.load_state_dict(state)
    assert again.sampler.epoch == 1
    rest = [b["frame"].tolist() + b["episode"].tolist() for b in DataLoader(again, batch_size=4, num_workers=2)]
    assert rest == full[3:]
    stream.set_epoch(2)  # persistent workers see the new epoch through shared memory
    assert [b["frame"].tolist() + b["episode"].tolist() for b in loader] != full


# --- paths and opening ------------------------------------------------------------------------------


def test_is_webdataset_path_and_open_training_data(exported, ds):
    out, _, train, _ = exported
    assert is_webdataset_path(str(out))
    assert is_webdataset_path(f"{out}/train-{{000000..000004}}.tar")
    assert is_webdataset_path("pipe:aws s3 cp s3://bucket/train-000000.tar -")
    assert is_webdataset_path("https://host/wds/train-000001.tar")
    assert not is_webdataset_path(str(ds.path))
    data = open_training_data(str(out), "pretrain", batch_size=2)
    assert data.webdataset and isinstance(data.dataset, ExportedDataset)
    assert data.dataset.statistics == ds.statistics and data.dataset.camera_names == ds.camera_names
    assert [e.task for e in data.dataset.episodes] == [e.task for e in ds.episodes]
    assert len(data.train) == len(train) and len(data.val) == 10
    with pytest.raises(ConfigError, match="exported for 'pretrain'"):
        open_training_data(str(out), "policy")
    store = open_training_data(str(ds.path), "pretrain", build_store_sets=lambda d: (train, None))
    assert not store.webdataset and store.train is train
    with pytest.raises(InputError, match="index.json is missing"):
        ShardSamples(str(ds.path))


def test_trainer_over_shards_resumes_mid_epoch_like_an_uninterrupted_run(exported, tmp_path):
    from geomola.runs.config import RunConfig, TrainConfig
    from geomola.train import Trainer, read_metrics

    out, _, _, _ = exported

    def run(folder: str, steps: int, resume: bool = False) -> list[float]:
        torch.manual_seed(0)
        model = torch.nn.Linear(8, 1)

        def loss_fn(batch, step):
            x = batch["ee_state_past"].mean(dim=(1, 2)) + 0.01 * batch["frame"].float()[:, None]
            return (model(x) ** 2).mean(), {}

        cfg = RunConfig(
            kind="wdstest",
            optim={"lr": 0.05},
            train=TrainConfig(batch_size=4, steps=steps, log_every=1, ckpt_every=100),
        )
        stream = ShardSamples(str(out), batch_size=4, shuffle_buffer=8)
        result = Trainer(model, loss_fn, stream, cfg, tmp_path / folder, resume=resume).fit()
        assert result.step == steps
        return [r["loss"] for r in read_metrics(tmp_path / folder) if r["split"] == "train"]

    whole = run("whole", 11)  # 8 steps per epoch: crosses into the second epoch
    run("parts", 5)
    assert run("parts", 11, resume=True) == whole


def test_pipe_urls_read_like_object_storage(exported):
    out, _, train, val = exported
    pattern = f"pipe:cat {out}/train-{{000000..000004}}.tar"  # how `aws s3 cp ... -` streams are given
    stream = ShardSamples(pattern, resample=False, shuffle_buffer=0)
    assert stream.source.total == len(train)  # index.json found beside, through the same pipe
    assert Counter(fingerprint(x) for x in stream) == Counter(fingerprint(train[i]) for i in range(len(train)))
    meta = open_training_data(pattern, "pretrain", batch_size=2)
    assert meta.dataset.camera_names == ["front", "wrist"] and len(meta.val) == len(val)


def test_parallel_export_writes_the_same_bytes(keyposes, tmp_path):
    size = small_shards(keyposes, 4)
    export_split(keyposes, tmp_path / "one", "train", size)
    export_split(keyposes, tmp_path / "two", "train", size, workers=2)
    names = sorted(p.name for p in (tmp_path / "one").glob("*.tar"))
    assert names == sorted(p.name for p in (tmp_path / "two").glob("*.tar")) and len(names) == 3
    assert all((tmp_path / "one" / n).read_bytes() == (tmp_path / "two" / n).read_bytes() for n in names)


def test_augmented_policy_samples_from_shards_equal_the_samplers(ds, tmp_path):
    from geomola.data.wds_augment import KeyposeAugment

    plain = KeyposeSampleDataset(ds, mode="keypose", image_size=16)
    augmented = KeyposeSampleDataset(ds, mode="keypose", image_size=16, augment=True, scale_range=(0.6, 1.4), seed=5)
    export_split(plain, tmp_path / "kp", "train", small_shards(plain, 5))
    instructions = {i: rec.instructions for i, rec in enumerate(ds.episodes)}
    stream = ShardSamples(
        str(tmp_path / "kp" / "train-{000000..000002}.tar"),
        resample=False,
        shuffle_buffer=4,
        transform=KeyposeAugment(instructions, seed=5, scale_range=(0.6, 1.4)),
    )
    for epoch in (0, 1):
        augmented.set_epoch(epoch)
        stream.set_epoch(epoch)
        want = Counter(fingerprint(augmented[i]) for i in range(len(augmented)))
        assert Counter(fingerprint(x) for x in stream) == want
    assert want != Counter(fingerprint(plain[i]) for i in range(len(plain)))  # it did augment


def test_check_spec_names_each_difference():
    from geomola.runs.sample_spec import check_spec

    index = {"options": {"sampler": {"window": 2, "image_size": [64, 64], "latents": "ab12"}}}
    check_spec(index, {"window": 2, "image_size": [64, 64], "latents": "ab12", "new_key": 1}, "wds")
    with pytest.raises(ConfigError, match=r"window: export 2 vs run 3.*latents: export 'ab12' vs run None"):
        check_spec(index, {"window": 3, "image_size": [64, 64], "latents": None}, "wds")


def test_resumed_offset_is_used_once_then_epochs_start_from_the_beginning(exported):
    out, _, _, _ = exported
    stream = ShardSamples(str(out), batch_size=2)
    stream.sampler.load_state_dict({"epoch": 1, "offset": 6})
    stream.set_epoch(1)
    assert (stream.sampler.epoch, stream.sampler.start) == (1, 6)  # the resumed run continues mid-epoch
    stream.set_epoch(1)
    assert stream.sampler.start == 0  # ... and a later Trainer over the same stream starts epoch 1 afresh
    with pytest.raises(ValueError, match="world_size"):
        stream.sampler.load_state_dict({"epoch": 0, "offset": 0, "world_size": 2})
