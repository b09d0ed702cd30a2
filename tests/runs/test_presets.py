"""Every preset builds and trains: each pretrain and policy preset, at its own image size, takes one
forward and backward step on a batch of one; a config that cannot be built is refused before training."""

from __future__ import annotations

import pytest
import torch

import geomola
from geomola.data.windows import collate_windows
from geomola.errors import ConfigError
from geomola.models.latent_model import LatentModel
from geomola.models.policy import Policy3D
from geomola.runs.config import get_preset, load_config, presets
from geomola.runs.samples import fill_policy_from_dataset, fill_pretrain_from_dataset, policy_sets, pretrain_sets
from tests.fixtures.synthetic import write_synthetic_dataset

torch.set_num_threads(2)
PRETRAIN = presets("pretrain")["pretrain"]
POLICY = presets("policy")["policy"]
# a paper-scale latent model (86M encoder, 2 x 39M denoisers) takes ~25 s of CPU per step: those
# steps run with the slow tests; building every preset (which checks every shape) runs always
PRETRAIN_STEPS = [name if name == "tiny" else pytest.param(name, marks=pytest.mark.slow) for name in PRETRAIN]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    """A one-arm dataset with every camera a preset names, and a two-arm one for ALOHA."""
    root = tmp_path_factory.mktemp("preset-data")
    one = write_synthetic_dataset(root / "one", n_episodes=2, length=8, cameras=("front", "static", "gripper"))
    two = write_synthetic_dataset(root / "two", n_episodes=2, length=8, cameras=("cam_high", "cam_low"), n_arms=2)
    return {"one": geomola.open_dataset(one), "two": geomola.open_dataset(two)}


def _step(loss: torch.Tensor, module: torch.nn.Module) -> None:
    """Backward of one loss: finite, and some trainable parameter got a non-zero gradient."""
    assert torch.isfinite(loss), loss
    loss.backward()
    grads = [p.grad for p in module.parameters() if p.requires_grad and p.grad is not None]
    assert grads and any(bool(g.abs().sum() > 0) for g in grads)


def test_both_kinds_have_the_same_presets():
    assert PRETRAIN == POLICY == ["aloha", "calvin", "rlbench", "tiny"]


@pytest.mark.parametrize("name", PRETRAIN)
def test_pretrain_preset_builds(name, datasets):
    ds = datasets["two" if name == "aloha" else "one"]
    cfg = fill_pretrain_from_dataset(get_preset(f"pretrain/{name}"), ds)
    model = LatentModel.from_config(cfg.latent_config())
    assert model.encoder is not None and set(model.branches) == set(cfg.model.branches)


@pytest.mark.parametrize("name", PRETRAIN_STEPS)
def test_pretrain_preset_builds_and_trains_one_step(name, datasets):
    ds = datasets["two" if name == "aloha" else "one"]
    cfg = fill_pretrain_from_dataset(get_preset(f"pretrain/{name}"), ds)
    assert tuple(cfg.model.image_size) == tuple(get_preset(f"pretrain/{name}").model.image_size)
    torch.manual_seed(0)
    model = LatentModel.from_config(cfg.latent_config())
    train, _ = pretrain_sets(cfg, ds)
    batch = collate_windows([train[0]])
    assert batch["rgb_past"].shape[-2:] == tuple(cfg.model.image_size)
    for branch, vae in model.vaes.items():  # cached VAE latents (as --cache-latents feeds them): no VAE pass
        h, w = (s // vae.downsample for s in cfg.model.image_size)
        for part in ("past", "future"):
            batch[f"latent_{branch}_{part}"] = torch.randn(
                1, cfg.model.window, model.n_views, vae.latent_channels, h, w
            )
    loss, metrics = model.loss(batch)
    _step(loss, model)


@pytest.mark.parametrize("name", POLICY)
def test_policy_preset_builds_and_trains_one_step(name, datasets):
    ds = datasets["two" if name == "aloha" else "one"]
    cfg = load_config(f"policy/{name}", None, {"model.no_latents": True, "options.augment": False})
    cfg = fill_policy_from_dataset(cfg, ds, None)
    torch.manual_seed(0)
    policy = Policy3D(cfg.model)
    train, _ = policy_sets(cfg, ds, None, augment=False)
    batch = torch.utils.data.default_collate([train[0]])
    assert batch["rgb"].shape[-1] == get_preset(f"policy/{name}").model.image_size
    loss, metrics = policy.loss(batch)
    _step(loss, policy)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"model.image_size": [200, 200]}, "not a multiple of model.encoder.patch_size 16"),
        ({"model.image_size": [208, 208]}, r"26x26 latent grid .* not a multiple of model.diffusion.latent_patch 4"),
        ({"model.encoder.heads": 5}, "not divisible by heads 5"),
        ({"model.branches": ["depth"]}, "branches must be a non-empty subset"),
    ],
)
def test_a_pretrain_config_that_cannot_work_is_refused_when_loaded(change, message):
    base = {"model.image_size": [256, 256], "model.encoder.patch_size": 16} if "model.image_size" in change else {}
    if "model.image_size" in change:
        base["model.diffusion.latent_patch"] = 4 if change["model.image_size"] == [208, 208] else 2
        base["model.vae.block_out_channels"] = [16, 32, 64, 64]
    with pytest.raises(ConfigError, match=message):
        load_config("pretrain/tiny", None, {**base, **change})


def test_the_old_calvin_shapes_are_refused_and_the_preset_works():
    """The paper's CALVIN 200x200 with patch 16 and an 8x VAE cannot be built; the preset's 192 can."""
    with pytest.raises(ConfigError, match="200x200 is not a multiple"):
        load_config("pretrain/calvin", None, {"model.image_size": [200, 200]})
    cfg = get_preset("pretrain/calvin")
    assert tuple(cfg.model.image_size) == (192, 192) and cfg.model.encoder.patch_size == 16
