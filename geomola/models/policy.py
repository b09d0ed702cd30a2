"""The latent-conditioned 3D denoising transformer (after 3D Diffuser Actor).

Tokens: the noisy trajectory (normalised position + 6D rotation per horizon step and arm), the
proprioception (current end-effector pose and gripper, and the previous keyposes), and scene
tokens (backbone features lifted to 3D with the pointmap, subsampled by farthest point
sampling). All of them attend to each other with the 3D rotary relative encoding, then
cross-attend to a memory of a null token and the conditions `PolicyConfig.condition` names: the
motion-latent code embeddings ("latents", the paper's), the instruction ("language") or both; the
diffusion step enters
by adaptive layer norm (with the proprioception, as in 3D Diffuser Actor). The position and
rotation heads give the noise epsilon (directly, or via the clean sample with `head_output=
"sample"`, the default: see PolicyConfig) and a gripper logit (positive = open, the dataset's 1);
the loss is lambda_p L1_p + lambda_r L1_r + lambda_g BCE, the L1 terms on the noise or, with
`loss_target="sample"` (the tiny preset), on the clean sample itself. Condition "language" (or
`no_latents=True`) is the instruction-only baseline (3D Diffuser Actor) with no latent parameters;
"latents" has no instruction parameters and reads no instruction or sentence embedding.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from diffusers import DDIMScheduler, DDPMScheduler
from torch import nn

from geomola.errors import ConfigError, InputError
from geomola.geometry import farthest_point_sampling
from geomola.geometry import quat_xyzw_to_6d_torch as quat_to_6d
from geomola.geometry import rotation_6d_to_quat_xyzw_torch as sixd_to_quat
from geomola.geometry.trajectory import PositionNormalizer
from geomola.models.backbones import SceneBackbone
from geomola.models.diffusion_common import make_scheduler, timestep_embedding
from geomola.models.policy_presets import PolicyConfig
from geomola.models.rotary3d import MultiHeadAttention, Rotary3D
from geomola.models.text import hash_tokens


def mlp(d_in: int, d_out: int, hidden: int) -> nn.Sequential:
    """Two-layer perceptron with a GELU."""
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DenoisingBlock(nn.Module):
    """Self-attention (3D rotary) over all tokens, cross-attention to the conditions, FFN; AdaLN on the step."""

    def __init__(self, dim: int, heads: int, ffn_mult: int, dropout: float):
        super().__init__()
        self.norms = nn.ModuleList([nn.LayerNorm(dim, elementwise_affine=False) for _ in range(3)])
        self.self_attn = MultiHeadAttention(dim, heads, dropout)
        self.cross_attn = MultiHeadAttention(dim, heads, dropout)
        self.ffn = mlp(dim, dim, dim * ffn_mult)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim))
        nn.init.normal_(self.ada[1].weight, std=0.02)  # small, not zero: overfits a batch ~2x sooner
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x, valid, rope, cond, cond_valid, temb, cond_kv=None, n_out=None):  # noqa: ANN001
        """Update tokens x (B, N, D) given their validity, rotary tables, conditions and step embedding.

        cond_kv: the cross-attention's keys and values of `cond` (`cross_attn.project_kv`), made once
        when cond is reused; n_out: update and return only the first n_out tokens, all N still serving
        as keys and values (the last block, when only the trajectory tokens are read)."""
        mods = self.ada(temb).chunk(9, dim=-1)
        h = _modulate(self.norms[0](x), mods[0], mods[1])
        q, rope_q = h, rope
        if n_out is not None:
            x, q, rope_q = x[:, :n_out], h[:, :n_out], (rope[0][:, :n_out], rope[1][:, :n_out])
        x = x + mods[2][:, None] * self.self_attn(q, context=h, key_valid=valid, rope_q=rope_q, rope_k=rope)
        h = _modulate(self.norms[1](x), mods[3], mods[4])
        kv = self.cross_attn.project_kv(cond) if cond_kv is None else cond_kv
        x = x + mods[5][:, None] * self.cross_attn(h, key_valid=cond_valid, kv=kv)
        h = _modulate(self.norms[2](x), mods[6], mods[7])
        return x + mods[8][:, None] * self.ffn(h)


class PositionPointer(nn.Module):
    """Attention-weighted mean of context token positions (plus an origin token at 0) per query token.

    One head: a query token's scores over the context tokens (masked by validity) and a learned origin
    key; the result is sum_i softmax(score)_i * position_i, in the normalised coordinates of the tokens."""

    def __init__(self, dim: int):
        super().__init__()
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.origin_key = nn.Parameter(torch.zeros(1, 1, dim))

    def forward(
        self, queries: torch.Tensor, states: torch.Tensor, positions: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        """(B, Q, 3) pointed positions of queries (B, Q, D) over context states (B, N, D) at positions (B, N, 3)."""
        b = states.shape[0]
        keys = torch.cat([self.origin_key.expand(b, 1, -1), self.key(states)], dim=1)
        points = torch.cat([positions.new_zeros(b, 1, 3), positions], dim=1)
        usable = torch.cat([valid.new_ones(b, 1), valid.bool()], dim=1)
        scores = self.query(queries) @ keys.transpose(1, 2) / keys.shape[-1] ** 0.5
        weights = scores.masked_fill(~usable[:, None], float("-inf")).softmax(dim=-1)
        return weights @ points


def policy_scheduler(kind: str, config: PolicyConfig, beta_schedule: str) -> DDPMScheduler | DDIMScheduler:
    """A diffusers DDPM or DDIM scheduler of the config: epsilon prediction, its betas and sample clipping."""
    beta_start, beta_end = config.betas()
    return make_scheduler(
        kind,
        config.diffusion_steps,
        beta_schedule,
        beta_start,
        beta_end,
        prediction_type="epsilon",
        clip_sample=config.clip_sample,
    )


class Policy3D(nn.Module):
    """3D diffusion policy: (RGB-D views, proprioception, history, motion latents, instruction) -> trajectory."""

    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = cfg = config
        d = cfg.embedding_dim
        self.normalizer = PositionNormalizer.from_bounds(cfg.workspace_lo, cfg.workspace_hi, cfg.workspace_margin)
        self.backbone = SceneBackbone(cfg.backbone, d, cfg.feature_stride, cfg.backbone_weights)
        self.camera_embed = nn.Embedding(cfg.n_cameras, d)
        # absolute position in the scene tokens' values: the rotary encoding only shapes attention
        # weights, so without it a clean-sample head cannot read where the attended token lies
        self.scene_position = mlp(3, d, d) if cfg.scene_position_embedding else None
        self.rotary = Rotary3D(d, scale=cfg.rotary_scale)
        self.traj_in = mlp(9, d, d)
        self.step_embed = nn.Embedding(cfg.horizon, d)
        self.arm_embed = nn.Embedding(cfg.n_arms, d)
        self.proprio_in = mlp(10, d, d)
        self.proprio_slot = nn.Embedding(1 + cfg.history, d)
        if cfg.reads_language:  # registered in this order since before `condition`: resumed optimisers match
            self.word_embed = nn.Embedding(cfg.vocab_buckets, d, padding_idx=0)
            self.word_pos = nn.Embedding(cfg.max_instruction_tokens, d)
        self.null_cond = nn.Parameter(torch.zeros(1, 1, d))
        self.lang_proj = nn.Linear(cfg.sentence_dim, d) if cfg.sentence_dim > 0 else None
        if cfg.reads_latents:
            self.latent_proj = nn.Linear(cfg.latent_dim, d)
            self.latent_slot = nn.Embedding(cfg.n_latents, d)
            # frozen copy of the pretraining run's codebook: codes -> embeddings (saved with the policy)
            self.register_buffer("latent_codebook", torch.zeros(cfg.codebook_size, cfg.latent_dim))
        self.time_mlp = mlp(d, d, d)
        # as in 3D Diffuser Actor, the adaptive norm sees the proprioception beside the step
        self.proprio_cond = mlp((1 + cfg.history) * cfg.n_arms * 10, d, d)
        self.blocks = nn.ModuleList(
            [DenoisingBlock(d, cfg.num_heads, cfg.ffn_mult, cfg.attn_dropout) for _ in range(cfg.num_layers)]
        )
        self.out_norm = nn.LayerNorm(d, elementwise_affine=False)
        self.out_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.position_head = mlp(d, 3, d)
        self.pointer = PositionPointer(d) if cfg.position_pointer else None
        self.rotation_head = mlp(d, 6, d)
        self.gripper_head = mlp(d, 1, d)
        for module in self.modules():  # small embeddings: the noisy input must not drown in constants
            if isinstance(module, nn.Embedding):
                nn.init.normal_(module.weight, std=0.02)
        self.position_scheduler = policy_scheduler("ddpm", cfg, cfg.position_scheduler)
        self.rotation_scheduler = policy_scheduler("ddpm", cfg, cfg.rotation_scheduler)

    # ------------------------------------------------------------------ conditioning

    def set_codebook(self, codebook: torch.Tensor) -> None:
        """Copy the frozen motion-latent codebook (K, code_dim) used to embed batch['latent_codes']."""
        if not self.config.reads_latents:
            raise ConfigError(f"a policy conditioned on {self.config.conditioning!r} has no codebook")
        if tuple(codebook.shape) != tuple(self.latent_codebook.shape):
            raise ConfigError(
                f"codebook of shape {tuple(codebook.shape)}, policy expects "
                f"{tuple(self.latent_codebook.shape)} (codebook_size, latent_dim)"
            )
        self.latent_codebook.copy_(codebook.detach().to(self.latent_codebook))

    def latent_embeddings(self, batch: dict[str, Any]) -> torch.Tensor:
        """(B, n_s, code_dim) code embeddings: batch['latents'], or codebook rows of batch['latent_codes']."""
        lat = batch.get("latents")
        if lat is None and batch.get("latent_codes") is not None:
            codes = torch.as_tensor(batch["latent_codes"]).long().to(self.latent_codebook.device)
            if int(codes.min()) < 0 or int(codes.max()) >= self.config.codebook_size:
                raise InputError(None, f"latent codes outside 0..{self.config.codebook_size - 1}")
            lat = self.latent_codebook[codes]
        if lat is None:
            raise InputError(
                None,
                "latent-conditioned policy needs batch['latents'] (B, n_s, code_dim) or batch['latent_codes'] (B, n_s)",
            )
        return lat

    def _device(self) -> torch.device:
        return self.null_cond.device

    def scene_tokens(self, rgb: torch.Tensor, pointmap: torch.Tensor, valid: torch.Tensor):
        """Backbone features lifted to 3D (normalised), optionally cropped to the workspace, FPS-subsampled:
        (feats, positions, valid)."""
        b, n_cam, _, h, w = rgb.shape
        if n_cam != self.config.n_cameras:
            raise InputError(None, f"policy expects {self.config.n_cameras} camera(s), batch has {n_cam}")
        feats = self.backbone(rgb.flatten(0, 1))  # (B*n, D, h', w')
        fh, fw = feats.shape[-2:]
        if h % fh or w % fw:
            raise InputError(None, f"image {h}x{w} is not a multiple of the feature map {fh}x{fw}")
        m = valid.flatten(0, 1).float()[:, None]  # (B*n, 1, H, W)
        pts = torch.nan_to_num(pointmap.flatten(0, 1).float()) * m
        count = F.avg_pool2d(m, (h // fh, w // fw))
        centre = F.avg_pool2d(pts, (h // fh, w // fw)) / count.clamp_min(1e-6)
        feats = feats + self.camera_embed.weight[:, :, None, None].repeat(b, 1, 1, 1)
        feats = feats.unflatten(0, (b, n_cam)).permute(0, 1, 3, 4, 2).reshape(b, -1, feats.shape[1])
        pos = centre.unflatten(0, (b, n_cam)).permute(0, 1, 3, 4, 2).reshape(b, -1, 3)
        tok_valid = (count > 0).reshape(b, -1)
        pos = self.normalizer.normalize(pos)
        if self.config.crop_to_workspace:  # only tokens inside the (widened) workspace box take part
            inside = tok_valid & (pos.abs() <= 1.0).all(dim=-1)
            tok_valid = torch.where(inside.any(dim=1, keepdim=True), inside, tok_valid)  # none inside: keep all
        if self.scene_position is not None:
            feats = feats + self.scene_position(pos)
        k = max(1, round(pos.shape[1] * self.config.fps_ratio))
        if k < pos.shape[1]:
            usable = tok_valid | ~tok_valid.any(dim=1, keepdim=True)
            idx = farthest_point_sampling(pos.detach(), k, valid=usable, seed=0)
            feats = feats.gather(1, idx[..., None].expand(-1, -1, feats.shape[-1]))
            pos = pos.gather(1, idx[..., None].expand(-1, -1, 3))
            # an item with fewer usable tokens than k repeats some: keep one copy of each in attention
            repeat = (idx[:, :, None] == idx[:, None, :]).tril(-1).any(dim=-1)
            tok_valid = tok_valid.gather(1, idx) & ~repeat
        return feats, pos, tok_valid

    def _pose_features(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(normalised xyz, 6D, gripper) features (..., 10) and normalised positions of (..., 8) states."""
        pos = self.normalizer.normalize(state[..., :3].float())
        return torch.cat([pos, quat_to_6d(state[..., 3:7].float()), state[..., 7:8].float()], dim=-1), pos

    def proprio_tokens(self, ee_state: torch.Tensor, history: torch.Tensor | None, history_valid: torch.Tensor | None):
        """Tokens, positions and validity of the current pose (B, A, 8) and previous keyposes (B, K, A, 8),
        and their summary vector for the adaptive norm."""
        b, arms = ee_state.shape[:2]
        k = self.config.history
        if history is None or k == 0:
            history = ee_state[:, None].expand(b, k, arms, 8)
            history_valid = torch.zeros(b, k, dtype=torch.bool, device=ee_state.device)
        states = torch.cat([ee_state[:, None], history[:, :k]], dim=1)  # (B, 1+K, A, 8)
        feats, pos = self._pose_features(states)
        valid = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=ee_state.device), history_valid.bool()], 1)
        summary = self.proprio_cond((feats * valid[:, :, None, None]).flatten(1))
        tok = self.proprio_in(feats) + self.proprio_slot.weight[None, :, None] + self.arm_embed.weight[None, None]
        valid = valid[:, :, None].expand(b, 1 + k, arms)
        return tok.flatten(1, 2), pos.flatten(1, 2), valid.flatten(1, 2), summary

    def condition_tokens(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """Cross-attention memory (B, 1 + ..., D) and its validity: a null token, then per `conditioning`
        the instruction's word tokens (and the sentence embedding's token) and the code embeddings."""
        dev = self._device()
        b = batch["ee_state"].shape[0]
        parts = [self.null_cond.expand(b, 1, -1)]
        valids = [torch.ones(b, 1, dtype=torch.bool, device=dev)]
        if self.config.reads_language:
            tokens, valid = self.language_tokens(batch, b)
            parts += tokens
            valids += valid
        if self.config.reads_latents:
            lat = self.latent_embeddings(batch)
            if lat.shape[1:] != (self.config.n_latents, self.config.latent_dim):
                raise InputError(
                    None,
                    f"latents of shape {tuple(lat.shape[1:])}, policy expects "
                    f"({self.config.n_latents}, {self.config.latent_dim})",
                )
            parts.append(self.latent_proj(lat.float().to(dev)) + self.latent_slot.weight[None])
            valids.append(torch.ones(b, lat.shape[1], dtype=torch.bool, device=dev))
        return torch.cat(parts, dim=1), torch.cat(valids, dim=1)

    def language_tokens(self, batch: dict[str, Any], b: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The instruction's word tokens (B, max_instruction_tokens, D), and the sentence embedding's
        token (B, 1, D) when the policy reads one, with their validity masks."""
        dev = self._device()
        texts = batch.get("instruction") or [""] * b
        if isinstance(texts, str):
            texts = [texts]
        ids, ids_valid = hash_tokens(list(texts), self.config.max_instruction_tokens, self.config.vocab_buckets)
        ids, ids_valid = ids.to(dev), ids_valid.to(dev)
        parts = [self.word_embed(ids) + self.word_pos.weight[None, : ids.shape[1]]]
        valids = [ids_valid]
        if self.lang_proj is not None:
            emb = batch.get("lang_embedding")
            if emb is None:
                raise InputError(
                    None, f"policy built with lang_dim={self.config.lang_dim} needs batch['lang_embedding']"
                )
            parts.append(self.lang_proj(emb.float().to(dev))[:, None])
            valids.append(torch.ones(b, 1, dtype=torch.bool, device=dev))
        return parts, valids

    def encode_context(self, batch: dict[str, Any], cache: bool = True) -> dict[str, Any]:
        """Everything that does not change across denoising steps, computed once per batch: the context
        tokens, their positions and validity, the condition memory, the proprioception summary and,
        with `cache`, the context tokens' rotary tables ("ctx_rope") and each block's cross-attention
        keys and values of the memory ("cond_kv"), which `heads` otherwise computes on every call
        (the cache holds the weights' values: encode again after changing them)."""
        dev = self._device()
        get = lambda k: batch[k].to(dev) if batch.get(k) is not None else None  # noqa: E731
        s_tok, s_pos, s_val = self.scene_tokens(get("rgb").float(), get("pointmap"), get("valid"))
        p_tok, p_pos, p_val, p_sum = self.proprio_tokens(get("ee_state").float(), get("history"), get("history_valid"))
        cond, cond_valid = self.condition_tokens(batch)
        ctx: dict[str, Any] = dict(
            ctx_tok=torch.cat([p_tok, s_tok], 1),
            ctx_pos=torch.cat([p_pos, s_pos], 1),
            ctx_valid=torch.cat([p_val, s_val], 1),
            cond=cond,
            cond_valid=cond_valid,
            proprio=p_sum,
        )
        if cache:
            ctx["ctx_rope"] = self.rotary(ctx["ctx_pos"])
            ctx["cond_kv"] = [block.cross_attn.project_kv(cond) for block in self.blocks]
        return ctx

    # ------------------------------------------------------------------ denoiser

    def heads(
        self, ctx: dict[str, Any], noisy_pos: torch.Tensor, noisy_rot: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Raw head outputs (the noise or the clean sample, per `head_output`) for position (B, h, A, 3)
        and 6D rotation (B, h, A, 6), and gripper logits (B, h, A)."""
        b, h, arms = noisy_pos.shape[:3]
        traj = self.traj_in(torch.cat([noisy_pos, noisy_rot], -1))
        traj = traj + self.step_embed.weight[None, :h, None] + self.arm_embed.weight[None, None]
        n_traj = h * arms
        x = torch.cat([traj.flatten(1, 2), ctx["ctx_tok"]], 1)
        valid = torch.cat([torch.ones(b, n_traj, dtype=torch.bool, device=x.device), ctx["ctx_valid"]], 1)
        rope_traj = self.rotary(noisy_pos.flatten(1, 2))
        rope_ctx = ctx.get("ctx_rope") or self.rotary(ctx["ctx_pos"])
        rope = (torch.cat([rope_traj[0], rope_ctx[0]], 1), torch.cat([rope_traj[1], rope_ctx[1]], 1))
        temb = self.time_mlp(timestep_embedding(t, self.config.embedding_dim)) + ctx["proprio"]
        cond_kv = ctx.get("cond_kv") or [None] * len(self.blocks)
        last = len(self.blocks) - 1
        n_out = n_traj if self.pointer is None else None  # no pointer: only the trajectory tokens are read
        for i, (block, kv) in enumerate(zip(self.blocks, cond_kv)):
            x = block(x, valid, rope, ctx["cond"], ctx["cond_valid"], temb, kv, n_out if i == last else None)
        shift, scale = self.out_ada(temb).chunk(2, dim=-1)
        y = _modulate(self.out_norm(x[:, :n_traj]), shift, scale)
        position = self.position_head(y)
        if self.pointer is not None:
            ctx_states = self.out_norm(x[:, n_traj:])
            position = position + self.pointer(y, ctx_states, ctx["ctx_pos"], ctx["ctx_valid"])
        y = y.unflatten(1, (h, arms))
        return position.unflatten(1, (h, arms)), self.rotation_head(y), self.gripper_head(y)[..., 0]

    def denoise(
        self, ctx: dict[str, Any], noisy_pos: torch.Tensor, noisy_rot: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Noise predictions for position (B, h, A, 3) and 6D rotation (B, h, A, 6), and gripper logits (B, h, A)."""
        out_p, out_r, logits = self.heads(ctx, noisy_pos, noisy_rot, t)
        if self.config.head_output == "sample":  # heads give the clean sample; turn it into noise
            out_p = self._epsilon_from_sample(self.position_scheduler, noisy_pos, out_p, t)
            out_r = self._epsilon_from_sample(self.rotation_scheduler, noisy_rot, out_r, t)
        return out_p, out_r, logits

    @staticmethod
    def _epsilon_from_sample(
        scheduler: DDPMScheduler, noisy: torch.Tensor, clean: torch.Tensor, t: torch.Tensor
    ) -> torch.Tensor:
        """The noise that takes `clean` to `noisy` at step t: (x_t - sqrt(a_t) x_0) / sqrt(1 - a_t)."""
        a = scheduler.alphas_cumprod.to(noisy.device)[t].view(-1, *([1] * (noisy.ndim - 1)))
        return (noisy - a.sqrt() * clean) / (1 - a).sqrt()

    # ------------------------------------------------------------------ training and sampling

    def loss(self, batch: dict[str, Any]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Weighted λp·L1_p + λr·L1_r + λg·BCE(gripper) on one batch, and its parts (0-d, detached); the L1
        terms compare the noise (loss_target "epsilon") or the clean sample ("sample")."""
        cfg, dev = self.config, self._device()
        ctx = self.encode_context(batch)
        pos0 = self.normalizer.normalize(batch["target_position"].to(dev).float())
        rot0 = quat_to_6d(batch["target_rotation"].to(dev).float())
        grip = batch["target_gripper"].to(dev).float()
        b = pos0.shape[0]
        t = torch.randint(0, cfg.diffusion_steps, (b,), device=dev)
        noise_p, noise_r = torch.randn_like(pos0), torch.randn_like(rot0)
        noisy_p = self.position_scheduler.add_noise(pos0, noise_p, t)
        noisy_r = self.rotation_scheduler.add_noise(rot0, noise_r, t)
        if cfg.loss_target == "sample":  # the clean trajectory itself: every diffusion step weighs alike
            out_p, out_r, logits = self.heads(ctx, noisy_p, noisy_r, t)
            l_pos, l_rot = F.l1_loss(out_p, pos0), F.l1_loss(out_r, rot0)
        else:
            eps_p, eps_r, logits = self.denoise(ctx, noisy_p, noisy_r, t)
            l_pos, l_rot = F.l1_loss(eps_p, noise_p), F.l1_loss(eps_r, noise_r)
        l_grip = F.binary_cross_entropy_with_logits(logits, grip)
        loss = cfg.weight_position * l_pos + cfg.weight_rotation * l_rot + cfg.weight_gripper * l_grip
        metrics = {"loss_position": l_pos.detach(), "loss_rotation": l_rot.detach(), "loss_gripper": l_grip.detach()}
        return loss, metrics

    @torch.no_grad()
    def sample(
        self,
        batch: dict[str, Any],
        sampler: str = "ddpm",
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, torch.Tensor]:
        """Denoise a trajectory: position (B, h, A, 3) metres, rotation xyzw (B, h, A, 4), gripper prob (B, h, A)."""
        cfg, dev = self.config, self._device()
        if steps is None:
            steps = cfg.diffusion_steps if sampler == "ddpm" else 10
        if not 1 <= steps <= cfg.diffusion_steps:
            raise ConfigError(f"sample steps must be in 1..{cfg.diffusion_steps}, got {steps}")
        ctx = self.encode_context(batch)
        b = ctx["cond"].shape[0]
        sched_p = policy_scheduler(sampler, cfg, cfg.position_scheduler)
        sched_r = policy_scheduler(sampler, cfg, cfg.rotation_scheduler)
        sched_p.set_timesteps(steps)
        sched_r.set_timesteps(steps)
        shape = (b, cfg.horizon, cfg.n_arms)
        noise_dev = generator.device if generator is not None else dev
        x_p = torch.randn(*shape, 3, generator=generator, device=noise_dev).to(dev)
        x_r = torch.randn(*shape, 6, generator=generator, device=noise_dev).to(dev)
        logits = torch.zeros(shape, device=dev)
        for t in sched_p.timesteps:
            tt = torch.full((b,), int(t), device=dev, dtype=torch.long)
            eps_p, eps_r, logits = self.denoise(ctx, x_p, x_r, tt)
            x_p = sched_p.step(eps_p, t, x_p, generator=generator).prev_sample
            x_r = sched_r.step(eps_r, t, x_r, generator=generator).prev_sample
        return {
            "position": self.normalizer.unnormalize(x_p),
            "rotation": sixd_to_quat(x_r),
            "gripper": torch.sigmoid(logits),
        }
