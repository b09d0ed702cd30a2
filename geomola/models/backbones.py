"""2D image backbones for the policy's scene tokens: a small CNN, and CLIP's ResNet-50 (frozen).

`CLIPResNet50` is CLIP's modified ResNet (three-convolution stem, anti-aliased strided blocks,
attention pooling) written so that a state dict with OpenAI CLIP's visual key names loads with
``strict=True``. The policy uses one of its intermediate feature maps, not the pooled vector.
"""

from __future__ import annotations

import zipfile
from collections import OrderedDict
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from geomola.errors import InputError
from geomola.models.dda_weights import dda_backbone_state

TORCHSCRIPT_MEMBERS = ("constants.pkl", "code")  # entries torch.jit.save writes and torch.save never does
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


class SmallCNN(nn.Module):
    """A from-scratch convolutional feature extractor with output stride 4, 8 or 16."""

    def __init__(self, out_dim: int, stride: int = 8, width: int = 32):
        super().__init__()
        if stride not in (4, 8, 16):
            raise ValueError(f"SmallCNN: stride must be 4, 8 or 16, got {stride}")
        n_down = {4: 2, 8: 3, 16: 4}[stride]
        layers: list[nn.Module] = []
        c_in = 3
        for i in range(n_down):
            c_out = width * 2 ** min(i, 2)
            layers += [
                nn.Conv2d(c_in, c_out, 3, stride=2, padding=1),
                nn.GroupNorm(8, c_out),
                nn.GELU(),
                nn.Conv2d(c_out, c_out, 3, padding=1),
                nn.GroupNorm(8, c_out),
                nn.GELU(),
            ]
            c_in = c_out
        self.body = nn.Sequential(*layers)
        self.proj = nn.Conv2d(c_in, out_dim, 1)
        self.stride = stride
        self.out_dim = out_dim

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """Feature map (B, out_dim, H/stride, W/stride) of images (B, 3, H, W) in [0, 1]."""
        return self.proj(self.body(rgb * 2.0 - 1.0))


class Bottleneck(nn.Module):
    """CLIP's bottleneck block: strided by average pooling before the last 1x1 convolution."""

    expansion = 4

    def __init__(self, inplanes: int, planes: int, stride: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.avgpool = nn.AvgPool2d(stride) if stride > 1 else nn.Identity()
        self.conv3 = nn.Conv2d(planes, planes * self.expansion, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.downsample = None
        if stride > 1 or inplanes != planes * self.expansion:
            self.downsample = nn.Sequential(
                OrderedDict(
                    [
                        ("-1", nn.AvgPool2d(stride)),
                        ("0", nn.Conv2d(inplanes, planes * self.expansion, 1, bias=False)),
                        ("1", nn.BatchNorm2d(planes * self.expansion)),
                    ]
                )
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Residual bottleneck on x (B, C, H, W)."""
        out = F.relu(self.bn1(self.conv1(x)))
        out = F.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(self.avgpool(out)))
        identity = x if self.downsample is None else self.downsample(x)
        return F.relu(out + identity)


class AttentionPool2d(nn.Module):
    """CLIP's attention pooling: the mean token attends over the feature map (+ learned positions)."""

    def __init__(self, spacial_dim: int, embed_dim: int, num_heads: int, output_dim: int):
        super().__init__()
        self.positional_embedding = nn.Parameter(torch.randn(spacial_dim**2 + 1, embed_dim) / embed_dim**0.5)
        self.k_proj = nn.Linear(embed_dim, embed_dim)
        self.q_proj = nn.Linear(embed_dim, embed_dim)
        self.v_proj = nn.Linear(embed_dim, embed_dim)
        self.c_proj = nn.Linear(embed_dim, output_dim)
        self.num_heads = num_heads

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Pooled vector (B, output_dim) of a feature map (B, C, h, w) at the trained resolution."""
        tokens = x.flatten(2).transpose(1, 2)  # (B, hw, C)
        tokens = torch.cat([tokens.mean(1, keepdim=True), tokens], dim=1)
        if tokens.shape[1] != self.positional_embedding.shape[0]:
            raise ValueError(
                f"AttentionPool2d: feature map of {tokens.shape[1] - 1} cells, "
                f"positional embedding for {self.positional_embedding.shape[0] - 1}"
            )
        tokens = tokens + self.positional_embedding.to(tokens.dtype)
        heads = lambda t: t.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)  # noqa: E731
        q = heads(self.q_proj(tokens[:, :1]))
        k, v = heads(self.k_proj(tokens)), heads(self.v_proj(tokens))
        out = F.scaled_dot_product_attention(q, k, v)
        return self.c_proj(out.transpose(1, 2).flatten(-2))[:, 0]


class CLIPResNet50(nn.Module):
    """CLIP's modified ResNet-50 image tower; `features` returns one stage's map for scene tokens."""

    stage_strides = {"layer1": 4, "layer2": 8, "layer3": 16, "layer4": 32}
    stage_channels = {"layer1": 256, "layer2": 512, "layer3": 1024, "layer4": 2048}

    def __init__(
        self,
        layers: tuple[int, ...] = (3, 4, 6, 3),
        width: int = 64,
        output_dim: int = 1024,
        input_resolution: int = 224,
        heads: int = 32,
    ):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width // 2, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(width // 2)
        self.conv2 = nn.Conv2d(width // 2, width // 2, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(width // 2)
        self.conv3 = nn.Conv2d(width // 2, width, 3, padding=1, bias=False)
        self.bn3 = nn.BatchNorm2d(width)
        self.avgpool = nn.AvgPool2d(2)
        self._inplanes = width
        self.layer1 = self._make_layer(width, layers[0])
        self.layer2 = self._make_layer(width * 2, layers[1], stride=2)
        self.layer3 = self._make_layer(width * 4, layers[2], stride=2)
        self.layer4 = self._make_layer(width * 8, layers[3], stride=2)
        self.attnpool = AttentionPool2d(input_resolution // 32, width * 32, heads, output_dim)
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        self.frozen = False

    def freeze(self) -> CLIPResNet50:
        """Turn off gradients and stay in eval mode from now on (batch-norm statistics fixed)."""
        for p in self.parameters():
            p.requires_grad_(False)
        self.frozen = True
        return self.eval()

    def train(self, mode: bool = True) -> CLIPResNet50:
        """Switch train/eval mode; a frozen tower always stays in eval mode."""
        return super().train(False if self.frozen else mode)

    def _make_layer(self, planes: int, blocks: int, stride: int = 1) -> nn.Sequential:
        mods = [Bottleneck(self._inplanes, planes, stride)]
        self._inplanes = planes * Bottleneck.expansion
        mods += [Bottleneck(self._inplanes, planes) for _ in range(1, blocks)]
        return nn.Sequential(*mods)

    def _stem(self, rgb: torch.Tensor) -> torch.Tensor:
        x = (rgb - self.mean) / self.std
        x = F.relu(self.bn1(self.conv1(x)))
        x = F.relu(self.bn2(self.conv2(x)))
        x = F.relu(self.bn3(self.conv3(x)))
        return self.avgpool(x)

    def features(self, rgb: torch.Tensor, stage: str = "layer2") -> torch.Tensor:
        """Feature map of `stage` (layer1..layer4) for images (B, 3, H, W) in [0, 1]."""
        if stage not in self.stage_strides:
            raise ValueError(f"CLIPResNet50: unknown stage {stage!r}; use one of {list(self.stage_strides)}")
        x = self._stem(rgb)
        for name in ("layer1", "layer2", "layer3", "layer4"):
            x = getattr(self, name)(x)
            if name == stage:
                return x
        raise AssertionError("unreachable")

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """CLIP image embedding (B, output_dim) of images (B, 3, 224, 224) in [0, 1]."""
        return self.attnpool(self.features(rgb, "layer4"))


def _refuse_torchscript(path: Path) -> None:
    """InputError when a zip weights file is a TorchScript archive (its code would run on load)."""
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError):
        return  # not a zip: torch.load's weights_only reader judges it
    scripted = [n for n in names if n.split("/", 1)[-1] in TORCHSCRIPT_MEMBERS or "/code/" in f"/{n}"]
    if scripted:
        raise InputError(
            path,
            f"is a TorchScript archive (holds {scripted[0]}), which runs code when loaded; refused. "
            "Save a plain state dict instead: safetensors, or torch.save(model.state_dict(), FILE)",
        )


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Tensors of a weights file holding a plain state dict: safetensors, or torch.save's zip read
    with weights_only=True. TorchScript archives (OpenAI CLIP's own .pt) are refused before any
    of their content is unpickled: loading one runs code from the file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "backbone weights file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        _refuse_torchscript(path)
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except InputError:
        raise
    except Exception as exc:  # noqa: BLE001 - any reader failure is a bad weights file
        raise InputError(path, f"cannot read backbone weights ({exc.__class__.__name__}: {exc})") from exc
    if isinstance(obj, dict) and "state_dict" in obj and isinstance(obj["state_dict"], dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict):
        raise InputError(path, f"backbone weights hold a {type(obj).__name__}, not a state dict")
    return dict(obj)


def visual_state_dict(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The image-tower part of a CLIP state dict: keys under `visual.` (prefix removed), or all keys."""
    if any(k.startswith("visual.") for k in state):
        return {k[len("visual.") :]: v for k, v in state.items() if k.startswith("visual.")}
    return state


def load_clip_rn50(path: str | Path) -> CLIPResNet50:
    """A frozen CLIPResNet50 with weights from a local file (full CLIP or visual-only key names, or a
    3D Diffuser Actor checkpoint)."""

    raw = read_state_dict(path)
    state = dda_backbone_state(raw) or visual_state_dict(raw)
    pos = state.get("attnpool.positional_embedding")
    if pos is None:
        raise InputError(path, "not a CLIP ResNet state dict: no attnpool.positional_embedding")
    resolution = int(round((pos.shape[0] - 1) ** 0.5)) * 32
    output_dim = state["attnpool.c_proj.weight"].shape[0] if "attnpool.c_proj.weight" in state else 1024
    model = CLIPResNet50(output_dim=output_dim, input_resolution=resolution)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(path, f"CLIP ResNet-50 weights do not match the architecture: {exc}") from exc
    return model.freeze()


class SceneBackbone(nn.Module):
    """Backbone wrapper: images (B, 3, H, W) in [0, 1] -> features (B, dim, h, w) and its stride."""

    def __init__(self, kind: str, dim: int, stride: int = 8, weights: str | None = None, clip_stage: str = "layer2"):
        super().__init__()
        self.kind = kind
        if kind == "cnn":
            self.net: nn.Module = SmallCNN(dim, stride=stride)
            self.proj: nn.Module = nn.Identity()
            self.stride = stride
        elif kind == "clip-rn50":
            if not weights:
                raise ValueError("backbone clip-rn50 needs a local weights file (backbone_weights)")
            self.net = load_clip_rn50(weights)
            self.clip_stage = clip_stage
            self.stride = CLIPResNet50.stage_strides[clip_stage]
            self.proj = nn.Conv2d(CLIPResNet50.stage_channels[clip_stage], dim, 1)
        else:
            raise ValueError(f"unknown backbone {kind!r}; use 'cnn' or 'clip-rn50'")

    def forward(self, rgb: torch.Tensor) -> torch.Tensor:
        """Feature map (B, dim, H/stride, W/stride)."""
        if self.kind == "cnn":
            return self.net(rgb)
        with torch.no_grad():
            feats = self.net.features(rgb, self.clip_stage)
        return self.proj(feats)
