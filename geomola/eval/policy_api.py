"""Closed-loop use of a trained policy: `geomola.Policy.load(RUN)` and `policy.act(observation)`.

Everything comes from the run folder (config.yaml and the latest checkpoint); a latent-conditioned
policy also reloads the frozen pretraining run copied into it (POLICY/latent_run/; runs trained
before that copy existed: the path in options.latents) to encode each observation into
motion-latent codes, with the instruction the observation gives. The policy keeps the keypose history itself: each call after the first is
taken to happen at a reached keypose, whose end-effector state becomes history for later calls.
Call `reset()` at the start of every episode.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geomola.data.keypose_samples import policy_views, resize_views
from geomola.data.windows import encoder_pointmap, encoder_rgb
from geomola.errors import InputError
from geomola.eval.policy_inputs import camera_array as _camera_array
from geomola.eval.policy_inputs import check_observation
from geomola.models.policy import Policy3D
from geomola.models.pretrain_presets import LatentModelConfig
from geomola.runs.checkpoint import load_checkpoint
from geomola.runs.codes import current_frame_batch
from geomola.runs.config import load_run_config
from geomola.runs.latent_run import LoadedRun, load_run, policy_latent_run
from geomola.runs.policy_config import PolicyRunConfig


def observation_views(obs: Mapping[str, Any], cameras: list[str], size: int | None) -> dict[str, np.ndarray]:
    """Per-camera RGB uint8 and metric pointmaps (NaN invalid) of an observation, resized to `size`."""
    rgbs, pms = [], []
    for cam in cameras:
        rgb = _camera_array(obs, cam, "rgb")
        pm = _camera_array(obs, cam, "pointmap").astype(np.float32)
        if rgb.shape[:2] != pm.shape[:2] or rgb.shape[-1] != 3 or pm.shape[-1] != 3:
            raise InputError(None, f"camera {cam!r}: rgb {rgb.shape} and pointmap {pm.shape} must be (H, W, 3) alike")
        if size is not None:
            rgb, pm = resize_views(rgb, pm, size)
        rgbs.append(rgb)
        pms.append(pm)
    return {"rgb": np.stack(rgbs), "pointmap": np.stack(pms)}


def policy_inputs(obs: Mapping[str, Any], cameras: list[str], size: int) -> dict[str, torch.Tensor]:
    """The policy's view tensors (1, n_cams, ...) of one observation: RGB in [0, 1], pointmap, valid."""
    v = observation_views(obs, cameras, size)
    return {key: value[None] for key, value in policy_views(list(v["rgb"]), list(v["pointmap"])).items()}


def latent_window_batch(obs: Mapping[str, Any], latent_cfg: LatentModelConfig) -> dict[str, Any]:
    """A window-1 frame batch of one observation in the motion encoder's layout (see FrameWindowDataset)."""
    cams = list(latent_cfg.cameras)
    size = tuple(int(v) for v in latent_cfg.image_size)
    rgbs, pms, valids = [], [], []
    for cam in cams:  # each view at its stored size, resized by the encoder's own input functions
        v = observation_views(obs, [cam], None)
        rgbs.append(encoder_rgb(v["rgb"], size))
        pm, valid = encoder_pointmap(v["pointmap"], size, latent_cfg.bounds_lo, latent_cfg.bounds_hi)
        pms.append(pm)
        valids.append(valid)
    rgb, pm, valid = np.concatenate(rgbs), np.concatenate(pms), np.concatenate(valids)
    lang = obs.get("lang_embedding")
    return {
        "rgb_past": torch.from_numpy(rgb)[None, None],
        "pointmap_past": torch.from_numpy(pm)[None, None],
        "valid_past": torch.from_numpy(valid)[None, None],
        "lang_embedding": torch.zeros(1, 0) if lang is None else torch.as_tensor(np.asarray(lang, np.float32))[None],
    }


class Policy:
    """A trained policy ready for closed-loop control (one episode at a time)."""

    def __init__(
        self,
        model: Policy3D,
        cfg: PolicyRunConfig,
        latent_run: LoadedRun | None = None,
        sampler: str | None = None,
        steps: int | None = None,
        seed: int = 0,
    ):
        self.model = model.eval()
        self.cfg = cfg
        self.latent_run = latent_run
        self.sampler = sampler or cfg.options.eval_sampler
        self.steps = steps if steps is not None or sampler is not None else cfg.options.eval_steps
        self.cameras = list(cfg.model.cameras)
        self.generator = torch.Generator().manual_seed(seed)
        self.reset()

    @classmethod
    def load(
        cls,
        run_dir: str | Path,
        device: str | torch.device | None = None,
        sampler: str | None = None,
        steps: int | None = None,
        seed: int = 0,
    ) -> Policy:
        """Rebuild the policy of a `geomola train-policy` run folder at its latest checkpoint."""
        run_dir = Path(run_dir)
        if not run_dir.is_dir():
            raise InputError(run_dir, "no such policy run folder")
        cfg = load_run_config(run_dir)
        if not isinstance(cfg, PolicyRunConfig):
            raise InputError(run_dir / "config.yaml", f"is a {cfg.kind!r} run, not a policy run")
        dev = (
            torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
        )
        model = Policy3D(cfg.model)
        load_checkpoint(run_dir, {"policy": model})
        model.to(dev)
        run = None
        if not cfg.model.no_latents:
            run = load_run(policy_latent_run(run_dir, cfg.options.latents), device=dev)
        return cls(model, cfg, run, sampler, steps, seed)

    @property
    def device(self) -> torch.device:
        """Where the model runs."""
        return next(self.model.parameters()).device

    def reset(self) -> None:
        """Forget the keypose history (call at the start of an episode)."""
        self._history: list[np.ndarray] = []
        self._calls = 0

    def encode_codes(self, obs: Mapping[str, Any], instruction: str) -> torch.Tensor:
        """Motion-latent codes (1, n_s) of an observation with the pretraining run's frozen encoder.

        Encoded with `instruction` as given; training encoded each dataset frame with its episode's
        first paraphrase (`geomola.runs.codes.first_instruction`), so pass that sentence to get a
        training frame's codes exactly.
        """
        batch = latent_window_batch(obs, self.latent_run.cfg)
        return self.latent_run.model.encode_codes(current_frame_batch(batch, self.latent_run.window, [instruction]))

    @torch.no_grad()
    def predict(self, batch: dict[str, Any]) -> dict[str, torch.Tensor]:
        """Sample trajectories for a collated keypose-sample batch (positions m, xyzw, gripper prob)."""
        return self.model.sample(batch, sampler=self.sampler, steps=self.steps, generator=self.generator)

    def act(self, observation: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Trajectory to the next keypose: position (h, A, 3) m, rotation xyzw (h, A, 4), gripper (h, A) prob.

        observation: per-camera "rgb" uint8 (H, W, 3) and "pointmap" (H, W, 3) world metres with NaN
        invalid (as dicts by camera name, or as "CAM/rgb" keys like a dataset frame), "ee_state"
        (A, 8) = xyz, quaternion xyzw, gripper (1 open), "instruction" (str), optional "lang_embedding".
        A NaN/Inf or wrongly shaped ee_state, or pointmaps without one valid point, are InputErrors
        (`geomola.eval.policy_inputs.check_observation`).
        """
        m = self.model.config
        state = check_observation(observation, m.n_arms, self.cameras)
        instruction = str(observation.get("instruction", ""))
        batch: dict[str, Any] = policy_inputs(observation, self.cameras, m.image_size)
        k = m.history
        past = self._history[-k:] if k else []
        hist = np.repeat(state[None], k, axis=0)
        valid = np.zeros(k, dtype=bool)
        if past:
            hist[k - len(past) :] = np.stack(past)
            valid[k - len(past) :] = True
        batch.update(
            ee_state=torch.from_numpy(state)[None],
            history=torch.from_numpy(hist)[None],
            history_valid=torch.from_numpy(valid)[None],
            instruction=[instruction],
        )
        if m.sentence_dim:
            if observation.get("lang_embedding") is None:
                raise InputError(
                    None, f"this policy reads a {m.sentence_dim}-d sentence embedding: give 'lang_embedding'"
                )
            batch["lang_embedding"] = torch.as_tensor(np.asarray(observation["lang_embedding"], np.float32))[None]
        if self.latent_run is not None:
            batch["latent_codes"] = self.encode_codes(observation, instruction)
        out = self.predict(batch)
        if self._calls > 0:  # the start state is not a keypose; later calls happen at reached keyposes
            self._history.append(state)
        self._calls += 1
        return {key: value[0].cpu().numpy() for key, value in out.items()}
