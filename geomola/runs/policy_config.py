"""The config of a `geomola train-policy` run (kind "policy"): the policy's model section and options."""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from geomola.models.policy_presets import PolicyConfig, preset
from geomola.runs.config import RunConfig, Section

POLICY_KIND = "policy"


class PolicyOptions(Section):
    """What the policy trains on: the pretraining run of the latents, augmentation, evaluation defaults."""

    latents: str | None = Field(None, description="pretraining run folder (motion latents); None with model.no_latents")
    augment: bool = Field(True, description="random rescale-and-crop of RGB and pointmap together")
    scale_range: tuple[float, float] = (0.75, 1.25)
    dense_stride: int = Field(
        0, ge=0, description="also observe every N-th frame between keyposes (0: keyframes only, as 3D Diffuser Actor)"
    )
    view_cache_mb: float = Field(
        1024.0,
        ge=0,
        description="memory for decoded, resized training views kept between epochs (0: decode every draw); "
        "on 25 ALOHA demos the decoding was a fifth of a tiny CPU step",
    )
    eval_sampler: str = Field("ddim", description="default sampler of `geomola evaluate`: ddpm or ddim")
    eval_steps: int | None = Field(10, description="default sampling steps of `geomola evaluate` (None: all)")


class PolicyRunConfig(RunConfig):
    """Root config of a policy run."""

    kind: str = POLICY_KIND
    model: PolicyConfig = Field(default_factory=lambda: preset("tiny"))
    options: PolicyOptions = Field(default_factory=PolicyOptions)

    @model_validator(mode="before")
    @classmethod
    def _cameras_in_model(cls, data: Any) -> Any:
        """Read run folders saved before cameras moved to `model.cameras` (they had `options.cameras`)."""
        if isinstance(data, dict) and isinstance(data.get("options"), dict) and "cameras" in data["options"]:
            options = dict(data["options"])
            cams = options.pop("cameras")
            model = data.get("model")
            if cams and isinstance(model, dict) and not model.get("cameras"):
                model = {**model, "cameras": list(cams)}
            data = {**data, "options": options, **({"model": model} if model is not None else {})}
        return data
