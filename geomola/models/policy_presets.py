"""Configuration of the 3D diffusion policy and its presets (tiny, rlbench, calvin, aloha).

Defaults follow the paper's hyper-parameter table and 3D Diffuser Actor's code: loss weights
30 / 10 / 1, a `scaled_linear` position schedule and a `squaredcos_cap_v2` rotation schedule,
both epsilon-predicting. Batch size, learning rate and weight decay per benchmark live in
`geomola.runs.presets.common_sections` (shared with pretraining), not here.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from geomola.errors import ConfigError

CONDITIONS = ("latents", "language", "both")


@dataclass
class PolicyConfig:
    """Everything needed to rebuild a policy (architecture, diffusion, targets, optimisation)."""

    # inputs
    n_cameras: int = 1
    cameras: list[str] = field(default_factory=list)  # camera names (empty: the dataset's first n_cameras)
    image_size: int = 256
    n_arms: int = 1
    mode: str = "keypose"  # "keypose" (next keypose) or "trajectory" (path to it, resampled)
    horizon: int = 1
    history: int = 3
    # architecture
    embedding_dim: int = 120
    num_heads: int = 6
    num_layers: int = 4
    ffn_mult: int = 4
    attn_dropout: float = 0.0
    backbone: str = "cnn"  # "cnn" (from scratch) or "clip-rn50" (frozen, local weights)
    backbone_weights: str | None = None
    feature_stride: int = 8
    fps_ratio: float = 0.2
    # drop scene tokens outside the workspace bounds (plus margin) before FPS, as 3D Diffuser Actor
    # crops its point cloud: attention then spreads over the few tokens where the task happens (an
    # item with no token inside keeps them all)
    crop_to_workspace: bool = False
    rotary_scale: float = 1.0
    # add an MLP embedding of each scene token's normalised 3D position to its features
    scene_position_embedding: bool = False
    # position head as a pointer plus an offset: the clean position is the attention-weighted mean of
    # the context tokens' 3D positions (current and past poses, scene tokens, and an origin token)
    # plus an MLP offset, so a target that sits at a scene point (the pose above a cube) is read off
    # where the trajectory token attends instead of through the values of every layer
    position_pointer: bool = False
    # conditioning: what the cross-attention memory holds besides a null token. "latents": the motion-latent
    # code embeddings only, as the paper (Sec. 3.3: motion latents *instead of* the raw instruction);
    # "language": the instruction only (3D Diffuser Actor; no latent parameters); "both": codes and
    # instruction. None (unset): the conditioning of runs saved before the choice existed, "both", or
    # "language" with no_latents; `geomola train-policy` sets it ("latents" with a pretraining run).
    condition: str | None = None
    # the older switch, kept in step with `condition`: True means "language" (set either one; after
    # construction no_latents is True exactly when the resolved conditioning is "language")
    no_latents: bool = False
    n_latents: int = 4  # n_s code positions per observation
    latent_dim: int = 32  # code dimension
    codebook_size: int = 64  # K: rows of the frozen codebook copied from the pretraining run
    lang_dim: int = 0  # > 0: a precomputed sentence embedding of this size is fed as one token
    vocab_buckets: int = 4096
    max_instruction_tokens: int = 24
    # diffusion
    diffusion_steps: int = 100
    position_scheduler: str = "scaled_linear"
    rotation_scheduler: str = "squaredcos_cap_v2"
    # betas of the (scaled_)linear schedule; None: 1000-step DDPM's 1e-4..0.02 scaled by 1000/steps
    # (capped at 0.1 / 0.5) so that the last step is nearly pure noise even with 20-100 steps
    # clip the predicted clean sample to [-1, 1] while sampling: normalised positions (bounds plus
    # margin) and 6D entries lie there, and without it an imperfect epsilon at the first, almost
    # pure-noise step is amplified ~10x (diffusers' default; 3D Diffuser Actor keeps it)
    clip_sample: bool = True
    # what the position/rotation heads output: "epsilon" (the noise, as 3D Diffuser Actor), or
    # "sample" (the clean trajectory, turned into the noise (x_t - sqrt(a) x0) / sqrt(1 - a) before
    # the same epsilon L1 loss and the same epsilon-predicting schedulers). Measured on a tiny
    # single-batch overfit: after 100 steps the DDIM-10 position error is ~1.5 cm with "sample"
    # and ~20 cm with "epsilon", so "sample" is the default
    head_output: str = "sample"
    # what the position/rotation L1 terms compare: "epsilon" (the noise; with head_output "sample" the
    # clean-sample error is multiplied by sqrt(a_t) / sqrt(1 - a_t), ~14 at the first step and ~0.1 at
    # the last of the tiny schedule, so the almost-pure-noise steps that place the pose barely train)
    # or "sample" (the clean trajectory itself, every step alike; needs head_output "sample")
    loss_target: str = "epsilon"
    beta_start: float | None = None
    beta_end: float | None = None
    # loss
    weight_position: float = 30.0
    weight_rotation: float = 10.0
    weight_gripper: float = 1.0
    # normalisation (filled from the dataset's statistics at training time)
    workspace_lo: list[float] = field(default_factory=lambda: [-1.0, -1.0, -1.0])
    workspace_hi: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    workspace_margin: float = 0.05

    def __post_init__(self) -> None:
        """Check the combinations the model relies on."""
        if self.mode not in ("keypose", "trajectory"):
            raise ConfigError(f"policy mode must be 'keypose' or 'trajectory', got {self.mode!r}")
        if self.mode == "keypose" and self.horizon != 1:
            raise ConfigError(f"keypose mode predicts one pose: horizon must be 1, got {self.horizon}")
        if self.embedding_dim % 6 or self.embedding_dim % self.num_heads or (self.embedding_dim // self.num_heads) % 2:
            raise ConfigError(
                f"embedding_dim {self.embedding_dim} must be divisible by 6 and split into "
                f"{self.num_heads} heads of even size (3D rotary encoding)"
            )
        if self.head_output not in ("epsilon", "sample"):
            raise ConfigError(f"head_output must be 'epsilon' or 'sample', got {self.head_output!r}")
        if self.loss_target not in ("epsilon", "sample"):
            raise ConfigError(f"loss_target must be 'epsilon' or 'sample', got {self.loss_target!r}")
        if self.loss_target == "sample" and self.head_output != "sample":
            raise ConfigError("loss_target 'sample' needs head_output 'sample' (the heads must give the clean sample)")
        if self.position_pointer and self.head_output != "sample":
            raise ConfigError("position_pointer needs head_output 'sample' (the pointer gives a clean position)")
        if not 0.0 < self.fps_ratio <= 1.0:
            raise ConfigError(f"fps_ratio must be in (0, 1], got {self.fps_ratio}")
        if self.condition not in (None, *CONDITIONS):
            raise ConfigError(f"policy condition must be one of {CONDITIONS}, got {self.condition!r}")
        if self.no_latents and self.condition in ("latents", "both"):
            raise ConfigError(
                f"no_latents contradicts condition {self.condition!r} (which reads motion latents); "
                "set condition 'language' or drop no_latents"
            )
        self.no_latents = not self.reads_latents
        if self.image_size % self.feature_stride:
            raise ConfigError(
                f"image_size {self.image_size} must be a multiple of feature_stride {self.feature_stride}"
            )

    @property
    def conditioning(self) -> str:
        """The resolved conditioning: `condition`, or for configs without one, "language" with
        no_latents and "both" without (what the policy attended to before the choice existed)."""
        if self.condition is not None:
            return self.condition
        return "language" if self.no_latents else "both"

    @property
    def reads_latents(self) -> bool:
        """Whether the policy takes motion-latent codes (conditioning "latents" or "both")."""
        return self.conditioning in ("latents", "both")

    @property
    def reads_language(self) -> bool:
        """Whether the policy takes the instruction (conditioning "language" or "both")."""
        return self.conditioning in ("language", "both")

    @property
    def sentence_dim(self) -> int:
        """Size of the sentence embedding the policy reads as one token (0: none, also with "latents")."""
        return self.lang_dim if self.reads_language else 0

    def with_default_condition(self) -> PolicyConfig:
        """This config with `condition` chosen when unset, as a new run gets it: "latents" (the paper's),
        or "language" with no_latents."""
        if self.condition is not None:
            return self
        return self.replace(condition="language" if self.no_latents else "latents")

    def betas(self) -> tuple[float, float]:
        """(beta_start, beta_end) of the linear schedules, derived from the step count when unset."""
        scale = 1000.0 / self.diffusion_steps
        start = self.beta_start if self.beta_start is not None else min(1e-4 * scale, 0.1)
        end = self.beta_end if self.beta_end is not None else min(0.02 * scale, 0.5)
        return float(start), float(end)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON/YAML-ready) of every field."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolicyConfig:
        """Rebuild from `to_dict` output; unknown keys are an error naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown policy config keys: {unknown}")
        return cls(**data)

    def replace(self, **changes: Any) -> PolicyConfig:
        """A copy with some fields changed (validated again)."""
        return self.from_dict({**self.to_dict(), **changes})


PRESETS: dict[str, dict[str, Any]] = {
    # tiny: issue 14's fit on 10 ALOHA demos (benchmarks/RESULTS.md) needed the clean-sample loss,
    # positions in the scene tokens' values, the workspace crop and rotary frequencies x10; its
    # closed loop (84-90 % on 50 ALOHA demos) needed 64x64 inputs (at 32 px the 4 cm cube lies under
    # one feature token) and 32 of the 256 scene tokens kept, about the ~30 inside the workspace crop
    # the position pointer: without it the pose above the cube stayed one guess in 1 of 7 seeds on 25
    # demos (and in 2 of 3 demo runs); with it 3 of 3 collapse-prone seeds fit and rolled out 16-17/20,
    # and on 50 demos the closed loop reached 82 % without latents and 84 % with them (10 demos: 82 %)
    "tiny": dict(
        n_cameras=1,
        image_size=64,
        embedding_dim=48,
        num_heads=4,
        num_layers=2,
        feature_stride=4,
        fps_ratio=0.125,
        diffusion_steps=20,
        attn_dropout=0.0,
        loss_target="sample",
        scene_position_embedding=True,
        crop_to_workspace=True,
        rotary_scale=10.0,
        position_pointer=True,
    ),
    "rlbench": dict(
        n_cameras=1,
        image_size=256,
        embedding_dim=120,
        num_heads=6,
        num_layers=4,
        fps_ratio=0.2,
        diffusion_steps=100,
        mode="keypose",
        horizon=1,
    ),
    "calvin": dict(
        n_cameras=2,
        image_size=200,
        embedding_dim=192,
        num_heads=8,
        num_layers=4,
        fps_ratio=0.33,
        diffusion_steps=25,
        mode="trajectory",
        horizon=20,
        lang_dim=384,
    ),
    "aloha": dict(
        n_cameras=2,
        image_size=256,
        n_arms=2,
        embedding_dim=120,
        num_heads=6,
        num_layers=4,
        fps_ratio=0.2,
        diffusion_steps=100,
        mode="keypose",
        horizon=1,
    ),
}


def preset(name: str, **overrides: Any) -> PolicyConfig:
    """The named preset's PolicyConfig with optional field overrides."""
    if name not in PRESETS:
        raise ConfigError(f"unknown policy preset {name!r}; choose one of {sorted(PRESETS)}")
    return PolicyConfig.from_dict({**PRESETS[name], **overrides})
