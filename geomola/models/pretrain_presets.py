"""Model hyper-parameters of the pretraining stage (VAEs + motion-latent model), per preset.

Defaults follow the paper's hyper-parameter table where it gives them (patch 16, hidden 768,
codebook 64 x 32, n_s = 4, image 256 on RLBench / 200 on CALVIN, here 192: see _calvin); the rest (window w, depths,
DDPM steps) are choices documented beside each field. `tiny` is sized to train in minutes on a
2-core CPU. Optimiser settings live with the run presets (geomola.runs.presets). Every config is a plain dataclass that round-trips
through `config_to_dict` / `config_from_dict`, so a run folder can rebuild the model from JSON.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any

from geomola.errors import ConfigError

BRANCHES = ("pointmap", "rgb")


@dataclass
class VAEConfig:
    """A diffusers AutoencoderKL shape plus its reconstruction-loss weights."""

    block_out_channels: tuple[int, ...] = (128, 256, 512, 512)
    layers_per_block: int = 2
    latent_channels: int = 4
    norm_num_groups: int = 32
    mid_block_attention: bool = True
    loss: str = "l1"  # "l1" | "mse", over valid pixels only
    kl_weight: float = 1e-4  # times the KL per latent element

    @property
    def downsample(self) -> int:
        """Spatial factor between image and latent (one halving per extra block)."""
        return 2 ** (len(self.block_out_channels) - 1)


@dataclass
class EncoderConfig:
    """The motion encoder phi(o^t, l): RGB-D patches + instruction tokens -> n_s query features."""

    patch_size: int = 16
    hidden: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    n_queries: int = 4  # n_s
    dropout: float = 0.0


@dataclass
class CodebookConfig:
    """NSVQ codebook size and its dead-code replacement schedule."""

    num_codes: int = 64
    code_dim: int = 32
    beta: float = 0.25  # commitment coefficient of L_vq
    # (until_step, every): replace dead codes every `every` steps while step < until_step;
    # no replacement after the last until_step (LAPA-like shrinking schedule).
    replace_schedule: tuple[tuple[int, int], ...] = ((1000, 10), (10000, 100), (50000, 500))


FUTURE_DECODES = ("absolute", "residual", "composite")
POINTMAP_INPUTS = ("xyz", "range")  # what the pointmap VAE encodes: geomola.models.pointmap_coding


@dataclass
class DiffusionConfig:
    """One future-prediction denoiser (a DiT-style transformer over latent patches) and its DDPM."""

    hidden: int = 512
    depth: int = 8
    heads: int = 8
    mlp_ratio: float = 4.0
    latent_patch: int = 2
    train_timesteps: int = 1000
    inference_steps: int = 50
    beta_schedule: str = "scaled_linear"
    beta_start: float = 0.00085
    beta_end: float = 0.012
    dropout: float = 0.0
    # diffuse the change from the last past frame (scaled to unit std) instead of the future
    # itself; the paper diffuses the future latents directly (False)
    residual: bool = False
    sampler: str = "ddpm"  # "ddpm" (ancestral) or "ddim" (deterministic, eta 0) at inference
    # what the denoiser outputs and its loss is on: "epsilon" (the paper: the noise, MSE to it) or
    # "sample" (the clean x0, MSE to it; with zero-initialised outputs a residual branch then
    # starts at "nothing moves" instead of at noise)
    prediction: str = "epsilon"
    # training noise levels k = floor(T * u ** (1 / timestep_power)), u ~ U(0, 1): 1 is DDPM's
    # uniform draw; above 1 the draws lean towards pure noise, where sampling with few steps starts
    timestep_power: float = 1.0
    # training only: the share of samples whose past frames the denoiser does not see (zeroed), so
    # that the future must come from the codes z^t alone there. The codes see the current frame, which
    # is also the last past frame: with the past always in view the denoiser needs little from them.
    # 0 is the paper (past always seen; 0.5 measured worse on ALOHA); sampling always sees the past
    past_dropout: float = 0.0
    # hide the current frame (the last past one, which phi encodes) from the denoiser in training and
    # sampling: what changed since the frame before must then come through the codes
    hide_current: bool = False
    # how sampled future latents become frames: "absolute" (decode them, as the paper) or "residual"
    # (the observed last frame plus decode(future) - decode(last past latent)): the VAE's own error,
    # the same in both decodes where nothing moves, cancels, so static pixels keep their observed values;
    # or "composite": the plain decode where it predicts a change (a pointmap pixel moving more than
    # `motion_pixels.MOVING_THRESHOLD_M`, an RGB pixel changing more than COMPOSITE_RGB_CHANGE),
    # the observed last frame everywhere else
    decode: str = "absolute"


@dataclass
class TextConfig:
    """How the instruction l reaches the encoder.

    kind: "auto" (stored sentence embedding when the dataset has one, else "builtin"),
    "builtin" (word vocabulary + small transformer trained from scratch), "stored",
    "clip" (a CLIP text model from `clip_path`, frozen) or "none".
    """

    kind: str = "auto"
    dim: int = 256
    depth: int = 2
    heads: int = 4
    max_len: int = 32
    stored_dim: int = 0  # size of the dataset's sentence embedding (CALVIN: 384)
    clip_path: str | None = None
    vocab: list[str] = field(default_factory=list)  # built-in tokenizer's words, saved with the run


@dataclass
class LatentModelConfig:
    """Everything that rebuilds the stage-2 model: encoder, NSVQ, branches, data geometry."""

    image_size: tuple[int, int] = (256, 256)
    vae: VAEConfig = field(default_factory=VAEConfig)  # shape of both VAEs (when built here)
    window: int = 4  # w: past frames in, future frames out (paper does not state it)
    cameras: tuple[str, ...] = ()  # views fed to the model; () = the dataset's first camera
    branches: tuple[str, ...] = BRANCHES
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    codebook: CodebookConfig = field(default_factory=CodebookConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    text: TextConfig = field(default_factory=TextConfig)
    # pointmap normalisation box (metres): the dataset's scene_bounds, filled at run start; the
    # same box FrameWindowDataset normalises by, used to turn predictions back into metres
    bounds_lo: tuple[float, float, float] = (-1.0, -1.0, -1.0)
    bounds_hi: tuple[float, float, float] = (1.0, 1.0, 1.0)
    # what the pointmap VAE encodes (geomola.models.pointmap_coding): "xyz", world points by the scene
    # box (the paper), or "range", each pixel's distance from its camera centre, rebuilt along the
    # pixel's ray (a fraction of the held-out VAE error on RLBench and ALOHA: benchmarks/RESULTS.md)
    pointmap_input: str = "xyz"
    # range box (metres) of "range": the nearest and farthest distances from the cameras to the scene
    # box, filled at run start (geomola.runs.samples.fill_pretrain_from_dataset)
    range_lo: float = 0.0
    range_hi: float = 1.0
    # the pointmap VAE's latent also carries its input's low-pass grid, each latent cell's mean (one
    # channel for "range", three for "xyz"; geomola.models.lowpass), and the VAE codes only the rest:
    # the level of every region then passes through unlearned to frames of unseen scenes
    pointmap_lowpass: bool = False


def _tiny() -> LatentModelConfig:
    """CPU / CI scale: 64x64 frames, 0.7M-parameter VAEs, small transformers, 100 DDPM steps.

    The cosine schedule reaches pure noise in 100 steps (DDPM's linear 1e-4..0.02 does not: it
    would leave 60 % of the signal at the last step). On the real RLBench sample (benchmarks/RESULTS.md)
    a denoiser that predicts the clean residual from 4x4-latent patches, trained on noise levels
    leaning towards pure noise and sampled with 2 DDIM steps, beats copy-the-last-frame
    within a few thousand CPU steps; epsilon prediction over 2x2 patches sampled with 20 steps
    did not (worse than copying the last frame after 1500 steps). The pointmap VAE encodes range
    along the rays (`pointmap_input="range"`), which held-out frames of RLBench and ALOHA
    reconstruct with a fraction of world xyz's error, and predicted frames keep the observed last
    frame where they show no motion (`decode="composite"`): the one decode that beats copy-last on
    both datasets over all pixels and over the moving ones. The pointmap latent carries the range's
    low-pass grid (`pointmap_lowpass`): held-out RLBench frames reconstruct at 6 mm instead of 56.
    """
    return LatentModelConfig(
        image_size=(64, 64),
        window=2,
        pointmap_input="range",
        pointmap_lowpass=True,
        vae=VAEConfig(
            block_out_channels=(16, 32, 64), layers_per_block=1, latent_channels=4, norm_num_groups=8, kl_weight=1e-4
        ),
        encoder=EncoderConfig(patch_size=8, hidden=128, depth=2, heads=4, mlp_ratio=2.0),
        codebook=CodebookConfig(replace_schedule=((200, 10), (1000, 50), (3000, 200))),
        diffusion=DiffusionConfig(
            hidden=128,
            depth=3,
            heads=4,
            mlp_ratio=2.0,
            latent_patch=4,
            train_timesteps=100,
            inference_steps=2,
            sampler="ddim",
            beta_schedule="squaredcos_cap_v2",
            residual=True,
            prediction="sample",
            timestep_power=3.0,
            decode="composite",
        ),
        text=TextConfig(dim=64, depth=1, heads=4, max_len=24),
    )


def _rlbench() -> LatentModelConfig:
    """Paper table, RLBench column: the front camera at 256x256."""
    return LatentModelConfig(image_size=(256, 256), window=4, cameras=("front",))


def _calvin() -> LatentModelConfig:
    """Paper table, CALVIN column: the static camera, CALVIN's stored sentence embeddings.

    The table's 200x200 is not a multiple of patch 16 and gives an odd 25x25 latent grid (the
    denoisers cut it into 2x2 patches), so frames are resized to 192x192: the nearest size below
    that keeps the paper's patch 16 and an even 24x24 latent grid.
    """
    return LatentModelConfig(
        image_size=(192, 192), window=4, cameras=("static",), text=TextConfig(kind="auto", stored_dim=384)
    )


def _aloha() -> LatentModelConfig:
    """ALOHA (not in the paper's table): RLBench's shapes at 256x256 on the dataset's first camera."""
    return LatentModelConfig(image_size=(256, 256), window=4, cameras=())


PRESETS = {"tiny": _tiny, "rlbench": _rlbench, "calvin": _calvin, "aloha": _aloha}


def get_preset(name: str) -> LatentModelConfig:
    """A fresh copy of the named preset's model config; ConfigError naming the known ones otherwise."""
    if name not in PRESETS:
        raise ConfigError(f"unknown pretrain preset {name!r}; known: {', '.join(PRESETS)}")
    return PRESETS[name]()


def check_branches(branches: typing.Sequence[str]) -> tuple[str, ...]:
    """Validate a branch selection ("pointmap", "rgb" or both), returned in canonical order."""
    bad = [b for b in branches if b not in BRANCHES]
    if bad or not branches:
        raise ConfigError(f"branches must be a non-empty subset of {BRANCHES}, got {tuple(branches)}")
    return tuple(b for b in BRANCHES if b in branches)


def check_latent_config(cfg: LatentModelConfig) -> None:
    """ConfigError for shapes the model cannot be built with, before anything trains.

    The encoder cuts frames into patch_size patches; each VAE halves them len(blocks) - 1 times and
    the denoisers cut the latent grid into latent_patch patches; attention widths split into heads.
    """
    check_branches(cfg.branches)
    h, w = (int(v) for v in cfg.image_size)
    p, f, lp = cfg.encoder.patch_size, cfg.vae.downsample, cfg.diffusion.latent_patch
    if h % p or w % p:
        raise ConfigError(f"model.image_size {h}x{w} is not a multiple of model.encoder.patch_size {p}")
    if h % f or w % f:
        raise ConfigError(f"model.image_size {h}x{w} is not a multiple of the VAE's downsampling {f}")
    if (h // f) % lp or (w // f) % lp:
        raise ConfigError(
            f"the {h // f}x{w // f} latent grid of model.image_size {h}x{w} is not a multiple of "
            f"model.diffusion.latent_patch {lp}"
        )
    if cfg.encoder.hidden % cfg.encoder.heads:
        raise ConfigError(f"model.encoder.hidden {cfg.encoder.hidden} is not divisible by heads {cfg.encoder.heads}")
    if cfg.diffusion.hidden % cfg.diffusion.heads:
        raise ConfigError(
            f"model.diffusion.hidden {cfg.diffusion.hidden} is not divisible by heads {cfg.diffusion.heads}"
        )
    if cfg.window < 1:
        raise ConfigError(f"model.window must be >= 1, got {cfg.window}")
    if not 0.0 <= cfg.diffusion.past_dropout <= 1.0:
        raise ConfigError(f"model.diffusion.past_dropout must be in [0, 1], got {cfg.diffusion.past_dropout}")
    if cfg.pointmap_input not in POINTMAP_INPUTS:
        raise ConfigError(f"model.pointmap_input must be one of {POINTMAP_INPUTS}, got {cfg.pointmap_input!r}")
    if cfg.diffusion.decode not in FUTURE_DECODES:
        raise ConfigError(f"model.diffusion.decode must be one of {FUTURE_DECODES}, got {cfg.diffusion.decode!r}")


def config_to_dict(cfg: Any) -> dict:
    """A JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(cfg)


def _coerce(tp: Any, value: Any, where: str) -> Any:
    """Turn a JSON value back into the annotated type (nested dataclasses, tuples)."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return config_from_dict(tp, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, where) for v in value)
        return tuple(_coerce(a, v, where) for a, v in zip(args, value))
    if origin is list:
        (arg,) = typing.get_args(tp)
        return [_coerce(arg, v, where) for v in value]
    return value


def config_from_dict(cls: type, data: dict, where: str = "config") -> Any:
    """Rebuild a config dataclass from `config_to_dict` output; unknown keys are a ConfigError."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping for {cls.__name__}, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown {cls.__name__} keys {unknown}")
    kwargs = {k: _coerce(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from exc
