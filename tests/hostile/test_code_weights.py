"""Code executed from a file: a TorchScript archive given as backbone weights (issue 13, item 1).

torch.load(weights_only=True) hands TorchScript archives on, and the old fallback called
torch.jit.load, which runs the archive's __setstate__. The planted module's __setstate__ creates
a file; after the fix the archive is refused from its zip entries, before anything is unpickled.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch import nn

from geomola.errors import InputError
from geomola.models.backbones import SceneBackbone, load_clip_rn50, read_state_dict


class Planted(nn.Module):
    """A TorchScript module whose __setstate__ (run by torch.jit.load) creates the file `marker`."""

    def __init__(self, marker: str):
        super().__init__()
        self.marker = marker

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x

    @torch.jit.export
    def __getstate__(self) -> tuple[str, bool]:
        return (self.marker, self.training)

    @torch.jit.export
    def __setstate__(self, state: tuple[str, bool]) -> None:
        self.marker = state[0]
        written = torch.from_file(state[0], shared=True, size=4, dtype=torch.uint8)  # creates the file
        self.training = state[1] or int(written.numel()) < 0


@pytest.fixture()
def planted(tmp_path) -> tuple[Path, Path]:
    """(the TorchScript weights file, the marker its __setstate__ would create)."""
    marker = tmp_path / "code-ran"
    path = tmp_path / "rn50.pt"
    torch.jit.save(torch.jit.script(Planted(str(marker))), str(path))
    assert not marker.exists()
    return path, marker


def test_torchscript_weights_are_refused_before_running(planted):
    path, marker = planted
    with pytest.raises(InputError, match="TorchScript") as info:
        read_state_dict(path)
    assert info.value.path == str(path)
    assert not marker.exists()


def test_torchscript_weights_under_another_suffix_are_refused(planted, tmp_path):
    path, marker = planted
    renamed = path.rename(tmp_path / "weights.bin")
    with pytest.raises(InputError, match="TorchScript"):
        read_state_dict(renamed)
    assert not marker.exists()


def test_torchscript_clip_backbone_named_by_a_run_config_is_refused(planted):
    path, marker = planted  # model.backbone_weights of a run's config.yaml reaches SceneBackbone
    with pytest.raises(InputError, match="TorchScript"):
        SceneBackbone("clip-rn50", 16, weights=str(path))
    with pytest.raises(InputError, match="TorchScript"):
        load_clip_rn50(path)
    assert not marker.exists()


def test_plain_state_dict_still_loads(tmp_path):
    path = tmp_path / "plain.pt"
    torch.save({"w": torch.arange(3.0)}, path)
    assert torch.equal(read_state_dict(path)["w"], torch.arange(3.0))
