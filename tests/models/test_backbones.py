"""Backbones: CLIP RN50 weights with OpenAI's key names load strictly and stay frozen; CNN strides."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import save_file

from geomola.errors import InputError
from geomola.models.backbones import SceneBackbone, SmallCNN, load_clip_rn50


def _bn(prefix: str, c: int) -> dict[str, tuple[int, ...]]:
    return {f"{prefix}.{n}": (c,) for n in ("weight", "bias", "running_mean", "running_var")}


def clip_rn50_visual_shapes() -> dict[str, tuple[int, ...]]:
    """Key names and shapes of OpenAI CLIP RN50's `visual.*` tensors, written out from its spec."""
    shapes = {"conv1.weight": (32, 3, 3, 3), "conv2.weight": (32, 32, 3, 3), "conv3.weight": (64, 32, 3, 3)}
    shapes |= _bn("bn1", 32) | _bn("bn2", 32) | _bn("bn3", 64)
    inplanes = 64
    for li, (planes, blocks) in enumerate([(64, 3), (128, 4), (256, 6), (512, 3)], start=1):
        for b in range(blocks):
            p = f"layer{li}.{b}"
            shapes[f"{p}.conv1.weight"] = (planes, inplanes, 1, 1)
            shapes[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            shapes[f"{p}.conv3.weight"] = (planes * 4, planes, 1, 1)
            shapes |= _bn(f"{p}.bn1", planes) | _bn(f"{p}.bn2", planes) | _bn(f"{p}.bn3", planes * 4)
            if b == 0:
                shapes[f"{p}.downsample.0.weight"] = (planes * 4, inplanes, 1, 1)
                shapes |= _bn(f"{p}.downsample.1", planes * 4)
            inplanes = planes * 4
    shapes["attnpool.positional_embedding"] = (50, 2048)
    for n in ("k_proj", "q_proj", "v_proj"):
        shapes[f"attnpool.{n}.weight"], shapes[f"attnpool.{n}.bias"] = (2048, 2048), (2048,)
    shapes["attnpool.c_proj.weight"], shapes["attnpool.c_proj.bias"] = (1024, 2048), (1024,)
    return shapes


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory):
    g = torch.Generator().manual_seed(0)
    state = {f"visual.{k}": torch.randn(s, generator=g) * 0.02 for k, s in clip_rn50_visual_shapes().items()}
    for k in state:
        if k.endswith("running_var"):
            state[k] = state[k].abs() + 1.0
    state["logit_scale"] = torch.tensor(4.6)  # a text-side key of the full CLIP state dict
    path = tmp_path_factory.mktemp("clip") / "RN50.safetensors"
    save_file(state, str(path))
    return path, state


def test_clip_rn50_loads_strictly_with_the_real_key_names(clip_file):
    path, state = clip_file
    model = load_clip_rn50(path)
    own = model.state_dict()
    expected = {k[len("visual.") :] for k in state if k.startswith("visual.")}
    assert {k for k in own if not k.endswith("num_batches_tracked")} == expected
    torch.testing.assert_close(own["layer3.2.conv2.weight"], state["visual.layer3.2.conv2.weight"])


def test_clip_rn50_is_frozen_and_stays_in_eval_mode(clip_file):
    torch.set_num_threads(2)
    backbone = SceneBackbone("clip-rn50", 48, weights=str(clip_file[0]))
    assert all(not p.requires_grad for p in backbone.net.parameters())
    assert all(p.requires_grad for p in backbone.proj.parameters())
    backbone.train()
    assert not backbone.net.training and not backbone.net.bn1.training
    out = backbone(torch.rand(1, 3, 64, 64))
    assert out.shape == (1, 48, 8, 8) and backbone.stride == 8
    out.sum().backward()
    assert all(p.grad is None for p in backbone.net.parameters())
    pooled = backbone.net(torch.rand(1, 3, 224, 224))
    assert pooled.shape == (1, 1024)


def test_clip_rn50_rejects_a_wrong_file(tmp_path):
    bad = tmp_path / "bad.safetensors"
    save_file({"visual.attnpool.positional_embedding": torch.zeros(50, 2048)}, str(bad))
    with pytest.raises(InputError, match="do not match"):
        load_clip_rn50(bad)
    with pytest.raises(InputError, match="not found"):
        load_clip_rn50(tmp_path / "missing.pt")


@pytest.mark.parametrize("stride", [4, 8, 16])
def test_small_cnn_output_stride(stride):
    out = SmallCNN(24, stride=stride)(torch.rand(2, 3, 32, 32))
    assert out.shape == (2, 24, 32 // stride, 32 // stride)
