"""The CLIP ResNet-50 inside a 3D Diffuser Actor checkpoint, for `--backbone-weights`.

3D Diffuser Actor saves `{"weight": model.state_dict(), "optimizer": ..., "iter": ..., ...}`,
with DDP's `module.` prefix on every key when trained on several GPUs; its frozen CLIP image
tower sits under `encoder.backbone.` with OpenAI's key names (conv1, layer1..4, attnpool).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch

DDP_PREFIX = "module."
BACKBONE_PREFIX = "encoder.backbone."


def dda_backbone_state(checkpoint: Mapping[str, Any]) -> dict[str, torch.Tensor] | None:
    """The CLIP image-tower tensors of a loaded 3D Diffuser Actor checkpoint (prefixes stripped), or None
    when `checkpoint` is not one. The file is read by `backbones.read_state_dict`, which refuses
    TorchScript before anything in it is unpickled."""
    weight = checkpoint.get("weight")
    if not isinstance(weight, Mapping):
        return None
    state = {(k.removeprefix(DDP_PREFIX)): v for k, v in weight.items()}
    backbone = {k[len(BACKBONE_PREFIX) :]: v for k, v in state.items() if k.startswith(BACKBONE_PREFIX)}
    return backbone or None
