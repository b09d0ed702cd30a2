"""3D Diffuser Actor: .dat episodes written and read back, the restricted unpickler, checkpoints as backbone weights."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from numcodecs import blosc

import geomola
from geomola.data.dda_export import blosc_compress, export_3dda, keyframes
from geomola.errors import ConfigError, InputError
from geomola.geometry.camera_fit import fit_pinhole
from geomola.models.backbones import load_clip_rn50
from geomola.pipelines.dda import DDASource, read_dat
from geomola.pipelines.driver import ConvertOptions, convert
from tests.fixtures.synthetic import write_synthetic_dataset

OPTS = ConvertOptions(show_progress=False)


@pytest.fixture(scope="module")
def ours(tmp_path_factory) -> Path:
    return write_synthetic_dataset(
        tmp_path_factory.mktemp("dda") / "ds", n_episodes=3, length=12, cameras=("front", "wrist"), n_arms=1
    )


@pytest.fixture(scope="module")
def packaged(ours, tmp_path_factory) -> Path:
    dest = tmp_path_factory.mktemp("dda") / "packaged"
    assert export_3dda(ours, dest) == {"push_box+0": 2, "lift_box+1": 1}
    return dest


def test_dat_files_have_3dda_layout(ours, packaged):
    """What 3D Diffuser Actor's loader does with a file: blosc, pickle, then index the six items."""
    raw = pickle.loads(blosc.decompress((packaged / "push_box+0/ep1.dat").read_bytes()))
    ep = geomola.open_dataset(ours).episode(2)  # the second push_box episode
    frames = keyframes(ep)
    k = len(frames) - 1
    assert len(raw) == 6 and raw[0] == list(range(k))
    assert isinstance(raw[1], np.ndarray) and raw[1].dtype == np.float32 and raw[1].shape == (k, 2, 2, 3, 32, 32)
    np.testing.assert_allclose(
        raw[1][:, 0, 0] / 2 + 0.5, ep.rgb("front", frames[:-1]).transpose(0, 3, 1, 2) / 255.0, atol=1e-6
    )
    np.testing.assert_array_equal(
        raw[1][:, 1, 1], np.nan_to_num(ep.pointmap("wrist", frames[:-1])).transpose(0, 3, 1, 2)
    )
    action, gripper = torch.cat([raw[2][i] for i in raw[0]]), torch.cat([raw[4][i] for i in raw[0]])
    state = ep.get("ee_state")[:, 0]
    np.testing.assert_array_equal(action.numpy(), state[frames[1:]])
    np.testing.assert_array_equal(gripper.numpy(), state[frames[:-1]])
    assert list(raw[3][0]) == ["front", "wrist"]
    np.testing.assert_array_equal(raw[5][0].numpy(), state[frames[0] : frames[1] + 1])


def test_round_trip_gives_the_keyframe_arrays(ours, packaged, tmp_path):
    convert(DDASource(), packaged, tmp_path / "back", OPTS)
    a, b = geomola.open_dataset(ours), geomola.open_dataset(tmp_path / "back")
    # back in task, variation, episode order: lift_box+1/ep0, push_box+0/ep0, push_box+0/ep1
    for ib, ia in enumerate([1, 0, 2]):
        ea, eb = a.episode(ia), b.episode(ib)
        kf = keyframes(ea)
        obs = kf[:-1]
        assert eb.length == len(obs) and (eb.task, eb.record.variation) == (ea.task, ea.record.variation)
        np.testing.assert_array_equal(eb.get("ee_pose"), ea.get("ee_pose", obs))
        np.testing.assert_array_equal(eb.get("gripper"), ea.get("gripper", obs))
        np.testing.assert_array_equal(eb.get("extras/action"), ea.get("ee_state", kf[1:])[:, 0])
        for cam in ("front", "wrist"):
            np.testing.assert_array_equal(eb.rgb(cam), ea.rgb(cam, obs))
            expected = ea.pointmap(cam, obs)
            expected[np.all(expected == 0, axis=-1)] = np.nan  # (0, 0, 0) stands for "no depth" in .dat files
            np.testing.assert_array_equal(eb.pointmap(cam), expected)
            # cameras fitted to float16 pointmaps: within 2 % on K, 2 cm / 0.02 on the pose
            np.testing.assert_allclose(eb.intrinsics(cam), ea.intrinsics(cam, obs), rtol=0.02, atol=0.5)
            np.testing.assert_allclose(eb.extrinsics(cam), ea.extrinsics(cam, obs), atol=0.02)
        assert eb.record.extra["keyframe_observations"] is True
        assert len(eb.record.extra["trajectory"]) == len(obs)


def test_fit_pinhole_is_exact_on_float64_points():
    K = np.array([[50.0, 0, 15.5], [0, 52.0, 11.0], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1.0]])  # looking down from 1 m
    c2w[:3, 3] = [0.1, 0.2, 1.0]
    v, u = np.meshgrid(np.arange(24.0), np.arange(32.0), indexing="ij")
    depth = 1.0 - 0.3 * (u > 16)  # two planes: not degenerate
    cam = np.stack([(u - K[0, 2]) / K[0, 0] * depth, (v - K[1, 2]) / K[1, 1] * depth, depth], -1)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    K2, c2w2, rms = fit_pinhole(world)
    np.testing.assert_allclose(K2, K, atol=1e-6)
    np.testing.assert_allclose(c2w2, c2w, atol=1e-8)
    assert rms < 1e-6
    with pytest.raises(ValueError, match="degenerate"):
        fit_pinhole(np.where(np.ones_like(world, bool), world * [1, 1, 0], 0) + [0, 0, 0.5])  # one plane


def test_restricted_unpickler_refuses_other_globals(tmp_path):
    class Evil:
        def __reduce__(self):
            return (eval, ("1 + 1",))

    path = tmp_path / "evil.dat"
    path.write_bytes(blosc_compress(pickle.dumps([[0], Evil()])))
    with pytest.raises(InputError, match="refused global builtins.eval"):
        read_dat(path)
    (tmp_path / "junk.dat").write_bytes(b"not blosc at all")
    with pytest.raises(InputError, match="junk.dat.*not a blosc-compressed buffer"):
        read_dat(tmp_path / "junk.dat")
    (tmp_path / "short.dat").write_bytes(blosc_compress(pickle.dumps([[0], np.zeros((1, 1, 2, 3, 4, 4))])))
    with pytest.raises(InputError, match="list of 6"):
        read_dat(tmp_path / "short.dat")


def test_tensor_storages_are_read_weights_only(tmp_path, monkeypatch):
    """torch's own _load_from_bytes unpickles with weights_only=False; ours must never call it."""
    import torch.storage

    def forbidden(_):
        raise AssertionError("torch.storage._load_from_bytes was called")

    episode = [
        [0],
        np.zeros((1, 1, 2, 3, 4, 4), np.float32),
        [torch.arange(8.0)[None]],
        [{"front": (1, 2)}],
        [torch.ones(1, 8)],
        [torch.zeros(2, 8)],
    ]
    path = tmp_path / "ep0.dat"
    path.write_bytes(blosc_compress(pickle.dumps(episode)))
    monkeypatch.setattr(torch.storage, "_load_from_bytes", forbidden)
    got = read_dat(path)
    torch.testing.assert_close(got[2][0], torch.arange(8.0)[None])


def test_export_refuses_what_3dda_cannot_hold(tmp_path):
    two_arms = write_synthetic_dataset(tmp_path / "two", n_episodes=1, length=6, n_arms=2)
    with pytest.raises(ConfigError, match="one arm"):
        export_3dda(two_arms, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_3dda_checkpoint_gives_the_clip_backbone(tmp_path):
    from tests.models.test_backbones import clip_rn50_visual_shapes

    g = torch.Generator().manual_seed(1)
    visual = {k: torch.randn(s, generator=g) * 0.02 for k, s in clip_rn50_visual_shapes().items()}
    weight = {f"module.encoder.backbone.{k}": v for k, v in visual.items()}
    weight["module.prediction_head.time_emb.0.weight"] = torch.zeros(4, 4)  # the rest of the policy
    path = tmp_path / "last.pth"
    torch.save(
        {"weight": weight, "optimizer": {"state": {}, "param_groups": []}, "iter": 600000, "best_loss": 0.1}, path
    )
    model = load_clip_rn50(path)
    torch.testing.assert_close(model.state_dict()["layer4.2.conv3.weight"], visual["layer4.2.conv3.weight"])
    torch.save({"weight": {"module.prediction_head.x": torch.zeros(1)}}, tmp_path / "nobackbone.pth")
    with pytest.raises(InputError, match="not a CLIP ResNet state dict|backbone weights"):
        load_clip_rn50(tmp_path / "nobackbone.pth")
