"""The CLIP ResNet-50 inside a 3D Diffuser Actor checkpoint, for `--backbone-weights`.

3D Diffuser Actor saves `{"weight": model.state_dict(), "optimizer": ..., "iter": ..., ...}`,
with DDP's `module.` prefix on every key when trained on several GPUs; its frozen CLIP image
tower sits under `encoder.backbone.` with OpenAI's key names (conv1, layer1..4, attnpool).
"""

from __future__ import annotations

from pathlib import Path

import torch

DDP_PREFIX = "module."
BACKBONE_PREFIX = "encoder.backbone."


def dda_backbone_state(path: str | Path) -> dict[str, torch.Tensor] | None:
    """The CLIP image-tower tensors of a 3D Diffuser Actor checkpoint (prefixes stripped), or None when
    `path` is not such a checkpoint (then the caller reads it as a plain weights file)."""
    path = Path(path)
    if not path.is_file() or path.suffix == ".safetensors":
        return None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - not a weights-only torch file: not a 3D Diffuser Actor checkpoint
        return None
    weight = obj.get("weight") if isinstance(obj, dict) else None
    if not isinstance(weight, dict):
        return None
    state = {(k.removeprefix(DDP_PREFIX)): v for k, v in weight.items()}
    backbone = {k[len(BACKBONE_PREFIX) :]: v for k, v in state.items() if k.startswith(BACKBONE_PREFIX)}
    return backbone or None
