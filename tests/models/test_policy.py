"""The 3D diffusion policy: 6D round trip, overfitting, gripper sign, no-latents baseline, sampling."""

from __future__ import annotations

import math

import pytest
import torch

from geomola.errors import InputError
from geomola.models.policy import Policy3D, quat_to_6d, sixd_to_quat
from geomola.models.policy_presets import preset

LO, HI = [-0.5, -0.5, 0.0], [0.5, 0.5, 1.0]


@pytest.fixture(autouse=True)
def _threads():
    torch.set_num_threads(2)


def _zquat(angle: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.zeros_like(angle), torch.zeros_like(angle), (angle / 2).sin(), (angle / 2).cos()], -1)


def make_batch(b: int = 4, horizon: int = 1, n_arms: int = 1, size: int = 32, seed: int = 0) -> dict:
    """A toy batch: each item's target is a fixed function of its current pose (learnable)."""
    g = torch.Generator().manual_seed(seed)
    cur = torch.rand(b, n_arms, 3, generator=g) * 0.6 - 0.3 + torch.tensor([0.0, 0.0, 0.5])
    angle = torch.rand(b, n_arms, generator=g) * math.pi
    grip = (torch.arange(b) % 2).float()[:, None].expand(b, n_arms)
    ee = torch.cat([cur, _zquat(angle), grip[..., None]], -1)
    steps = torch.linspace(0, 1, horizon)[None, :, None, None]
    tgt_pos = cur[:, None] + steps * torch.tensor([0.1, -0.1, 0.05])
    tgt_rot = _zquat(angle[:, None] + 0.5 * steps[..., 0]).expand(b, horizon, n_arms, 4)
    yy, xx = torch.meshgrid(torch.linspace(-0.5, 0.5, size), torch.linspace(-0.5, 0.5, size), indexing="ij")
    pm = torch.stack([xx, yy, torch.full_like(xx, 0.2)], 0).expand(b, 1, 3, size, size).clone()
    return dict(
        rgb=torch.rand(b, 1, 3, size, size, generator=g),
        pointmap=pm,
        valid=torch.ones(b, 1, size, size, dtype=torch.bool),
        ee_state=ee,
        history=ee[:, None].repeat(1, 3, 1, 1),
        history_valid=torch.tensor([[False, True, True]]).expand(b, 3),
        target_position=tgt_pos,
        target_rotation=tgt_rot,
        target_gripper=1.0 - grip[:, None].expand(b, horizon, n_arms),  # toggle the gripper
        instruction=["open the drawer", "close the jar"] * (b // 2),
        latents=torch.randn(b, 4, 32, generator=g),
    )


def tiny(**kw):
    return preset("tiny", workspace_lo=LO, workspace_hi=HI, **kw)


def fixed_loss(model: Policy3D, batch: dict, seed: int = 123) -> float:
    """The training loss at fixed noise and steps (so before/after values compare)."""
    torch.manual_seed(seed)
    with torch.no_grad():
        return float(model.loss(batch)[0])


def train(model: Policy3D, batch: dict, steps: int, lr: float = 1e-3) -> None:
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    model.train()
    torch.manual_seed(0)
    for _ in range(steps):
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()


@pytest.fixture(scope="module")
def trained():
    """A tiny policy (20 DDPM steps) overfit on one toy batch; shared by the checks below."""
    torch.set_num_threads(2)
    torch.manual_seed(0)
    batch = make_batch()
    model = Policy3D(tiny())
    before = fixed_loss(model, batch)
    train(model, batch, 150, lr=2e-3)
    return model, batch, before


def test_6d_round_trip():
    g = torch.Generator().manual_seed(1)
    q = torch.randn(50, 4, generator=g)
    q = q / q.norm(dim=-1, keepdim=True)
    back = sixd_to_quat(quat_to_6d(q))
    torch.testing.assert_close((back * q).sum(-1).abs(), torch.ones(50), atol=1e-5, rtol=0)
    torch.testing.assert_close(
        quat_to_6d(torch.tensor([0.0, 0.0, 0.0, 1.0])), torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    )


def test_loss_falls_when_overfitting_one_batch(trained):
    model, batch, before = trained
    after = fixed_loss(model, batch)
    assert after < 0.3 * before, (before, after)


def test_overfit_policy_samples_the_targets(trained):
    model, batch, _ = trained
    out = model.sample(batch, sampler="ddim", steps=10, generator=torch.Generator().manual_seed(0))
    err = (out["position"] - batch["target_position"]).norm(dim=-1)
    assert err.mean() < 0.1, err  # metres; the targets spread over 0.6 m, an untrained net misses by ~0.7 m


def test_gripper_logit_sign_matches_the_dataset_convention(trained):
    model, batch, _ = trained
    is_open = batch["target_gripper"] > 0.5  # dataset convention: 1 = open
    assert is_open.any() and (~is_open).any()
    ctx = model.encode_context(batch)
    clean_p = model.normalizer.normalize(batch["target_position"])
    clean_r = quat_to_6d(batch["target_rotation"])
    with torch.no_grad():
        _, _, logits = model.denoise(ctx, clean_p, clean_r, torch.zeros(4, dtype=torch.long))
    assert bool((logits[is_open] > 0).all()) and bool((logits[~is_open] < 0).all())  # positive = open
    out = model.sample(batch, sampler="ddpm", generator=torch.Generator().manual_seed(0))
    assert bool((out["gripper"][is_open] > 0.5).all()) and bool((out["gripper"][~is_open] < 0.5).all())


def test_sample_heads_give_the_exact_noise_for_the_true_clean_sample():
    model = Policy3D(tiny())
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.rand(6, 1, 1, 3, generator=g) * 2 - 1, torch.randn(6, 1, 1, 3, generator=g)
    t = torch.tensor([0, 3, 7, 11, 15, 19])
    noisy = model.position_scheduler.add_noise(x0, eps, t)
    torch.testing.assert_close(
        model._epsilon_from_sample(model.position_scheduler, noisy, x0, t), eps, atol=1e-4, rtol=1e-4
    )


def test_epsilon_heads_train_and_sample():
    model = Policy3D(tiny(head_output="epsilon", loss_target="epsilon", position_pointer=False))
    batch = make_batch(b=2)
    loss, _ = model.loss(batch)
    loss.backward()
    assert torch.isfinite(loss) and model.position_head[2].weight.grad.abs().sum() > 0
    assert model.sample(batch, sampler="ddim", steps=5)["position"].shape == (2, 1, 1, 3)


def test_ddim_sampling_shapes_and_units():
    model = Policy3D(tiny(mode="trajectory", horizon=5, n_arms=2)).eval()
    batch = make_batch(b=2, horizon=5, n_arms=2)
    out = model.sample(batch, sampler="ddim", steps=10)
    assert out["position"].shape == (2, 5, 2, 3)
    assert out["rotation"].shape == (2, 5, 2, 4)
    assert out["gripper"].shape == (2, 5, 2)
    torch.testing.assert_close(out["rotation"].norm(dim=-1), torch.ones(2, 5, 2))
    assert bool(((out["gripper"] >= 0) & (out["gripper"] <= 1)).all())
    # metres: normalised samples of an untrained net stay within a few workspace widths
    assert float(out["position"].abs().max()) < 10.0
    loss, metrics = model.loss(batch)
    assert torch.isfinite(loss) and set(metrics) == {"loss_position", "loss_rotation", "loss_gripper"}


def test_no_latents_baseline_has_no_latent_parameters():
    base = Policy3D(tiny(no_latents=True))
    full = Policy3D(tiny())
    assert not [n for n, _ in base.named_parameters() if "latent" in n]
    assert [n for n, _ in full.named_parameters() if "latent" in n]
    batch = make_batch(b=2)
    del batch["latents"]
    loss, _ = base.loss(batch)
    assert torch.isfinite(loss)
    with pytest.raises(InputError, match="latents"):
        full.loss(batch)


def test_scene_tokens_drop_invalid_points_and_follow_fps_ratio():
    model = Policy3D(tiny(fps_ratio=0.5))
    batch = make_batch(b=2)
    batch["valid"][0, 0, :16] = False  # top half of item 0 has no depth
    feats, pos, valid = model.scene_tokens(batch["rgb"], batch["pointmap"], batch["valid"])
    n_all = (32 // 4) ** 2
    assert feats.shape == (2, n_all // 2, 48) and pos.shape == (2, n_all // 2, 3)
    assert bool(valid[0].all())  # exactly half the cells are valid: FPS picks all of them
    # lifted positions are the normalised averages of each 4x4 patch's points (z = 0.2 m everywhere)
    z = float(model.normalizer.normalize(torch.tensor([0.0, 0.0, 0.2]))[2])
    torch.testing.assert_close(pos[..., 2], torch.full_like(pos[..., 2], z), atol=1e-5, rtol=0)
    assert float(pos[0, :, 1].min()) > -0.01  # item 0 kept only the bottom (y > 0) half


def test_sample_loss_compares_the_clean_sample_with_every_step_alike():
    """loss_target="sample": the L1 terms are |head - x0|, whatever the step (known answer with zeroed heads)."""
    model = Policy3D(tiny(loss_target="sample", position_pointer=False))
    for head in (model.position_head, model.rotation_head):  # heads output exactly 0
        torch.nn.init.zeros_(head[2].weight)
        torch.nn.init.zeros_(head[2].bias)
    batch = make_batch(b=4)
    _, parts = model.loss(batch)
    pos0 = model.normalizer.normalize(batch["target_position"])
    rot0 = quat_to_6d(batch["target_rotation"])
    torch.testing.assert_close(parts["loss_position"], pos0.abs().mean(), atol=1e-6, rtol=0)
    torch.testing.assert_close(parts["loss_rotation"], rot0.abs().mean(), atol=1e-6, rtol=0)


def test_sample_loss_needs_sample_heads():
    from geomola.errors import ConfigError

    with pytest.raises(ConfigError, match="head_output 'sample'"):
        tiny(loss_target="sample", head_output="epsilon")
    with pytest.raises(ConfigError, match="loss_target"):
        tiny(loss_target="noise")


@pytest.mark.parametrize("embed", [False, True])
def test_scene_position_embedding_puts_positions_into_token_features(embed):
    """Without the embedding a token's features are the image's alone; with it they change with its 3D point."""
    model = Policy3D(tiny(scene_position_embedding=embed))
    batch = make_batch(b=1)
    feats, _, _ = model.scene_tokens(batch["rgb"], batch["pointmap"], batch["valid"])
    moved = batch["pointmap"] + torch.tensor([0.0, 0.0, 0.3])[None, None, :, None, None]
    feats_moved, _, _ = model.scene_tokens(batch["rgb"], moved, batch["valid"])
    assert torch.allclose(feats, feats_moved) != embed


def test_crop_to_workspace_keeps_only_tokens_inside_the_widened_bounds():
    """Tokens whose lifted point leaves the workspace (+5 cm) are dropped; FPS repeats are masked, not doubled."""
    batch = make_batch(b=1)
    pm = batch["pointmap"].clone()
    pm[:, :, 0, :, :16] -= 1.0  # left half of the image: x in [-1.5, -1.0) m, outside [-0.55, 0.55]
    kept = {}
    for crop in (False, True):
        model = Policy3D(tiny(crop_to_workspace=crop, fps_ratio=1.0))
        _, pos, valid = model.scene_tokens(batch["rgb"], pm, batch["valid"])
        kept[crop] = int(valid.sum())
        if crop:
            assert bool((pos[valid].abs() <= 1.0).all())
    assert kept == {False: 64, True: 32}  # 8 x 8 tokens; the right half lies inside
    model = Policy3D(tiny(crop_to_workspace=True, fps_ratio=0.75))  # 48 picks from 32 usable tokens
    _, _, valid = model.scene_tokens(batch["rgb"], pm, batch["valid"])
    assert valid.shape == (1, 48) and int(valid.sum()) == 32


# ----------------------------------------------------------------------------- condition (issue 15)
LANGUAGE_PARAMS = ("word_embed", "word_pos", "lang_proj")
LATENT_PARAMS = ("latent_proj", "latent_slot")


def _top_names(model: Policy3D) -> set[str]:
    """First components of the parameter and buffer names (module attributes)."""
    return {n.split(".")[0] for n, _ in [*model.named_parameters(), *model.named_buffers()]}


@pytest.mark.parametrize(
    "condition, language, latents",
    [("latents", False, True), ("language", True, False), ("both", True, True)],
)
def test_each_condition_has_exactly_its_parameters(condition, language, latents):
    names = _top_names(Policy3D(tiny(condition=condition, lang_dim=16)))
    assert {"null_cond", "blocks"} <= names
    assert all((p in names) == language for p in LANGUAGE_PARAMS), names
    assert all((p in names) == latents for p in (*LATENT_PARAMS, "latent_codebook")), names


@pytest.mark.parametrize(
    "condition, expected", [("latents", 1 + 4), ("language", 1 + 24 + 1), ("both", 1 + 24 + 1 + 4)]
)
def test_cross_attention_memory_holds_the_tokens_of_the_condition(condition, expected):
    """null token + n_s = 4 code tokens and/or max_instruction_tokens = 24 word tokens + 1 sentence token."""
    model = Policy3D(tiny(condition=condition, lang_dim=16))
    batch = make_batch(b=2)
    batch["lang_embedding"] = torch.randn(2, 16)
    if condition == "latents":  # it needs neither the instruction nor the sentence embedding
        del batch["instruction"], batch["lang_embedding"]
    if condition == "language":
        del batch["latents"]
    cond, valid = model.condition_tokens(batch)
    assert cond.shape == (2, expected, 48) and valid.shape == (2, expected)
    words = len("open the drawer".split())
    assert int(valid[0].sum()) == expected - (24 - words if condition != "latents" else 0)


def _heads_out(model: Policy3D, batch: dict) -> torch.Tensor:
    """All head outputs at fixed noisy inputs and step, as one vector."""
    g = torch.Generator().manual_seed(5)
    pos, rot = torch.randn(2, 1, 1, 3, generator=g), torch.randn(2, 1, 1, 6, generator=g)
    with torch.no_grad():
        out = model.heads(model.encode_context(batch), pos, rot, torch.tensor([3, 11]))
    return torch.cat([o.flatten() for o in out])


@pytest.mark.parametrize(
    "condition, reads_words, reads_codes", [("latents", False, True), ("language", True, False), ("both", True, True)]
)
def test_the_output_depends_on_what_the_condition_reads(condition, reads_words, reads_codes):
    torch.manual_seed(0)
    model = Policy3D(tiny(condition=condition, lang_dim=16)).eval()
    for p in model.parameters():  # the zero-ish init of the conditioning paths would hide small effects
        p.data.add_(torch.randn_like(p) * 0.05)
    batch = make_batch(b=2)
    batch["lang_embedding"] = torch.randn(2, 16)
    base = _heads_out(model, batch)
    other_words = {**batch, "instruction": ["stack the blocks", "push the button"]}
    other_sentence = {**batch, "lang_embedding": torch.randn(2, 16)}
    other_codes = {**batch, "latents": torch.randn(2, 4, 32)}
    for changed, reads in ((other_words, reads_words), (other_sentence, reads_words), (other_codes, reads_codes)):
        diff = float((_heads_out(model, changed) - base).abs().max())
        assert (diff > 1e-4) if reads else (diff == 0.0), (condition, diff)


def test_loss_falls_with_condition_latents_and_no_instruction():
    torch.manual_seed(0)
    batch = make_batch()
    del batch["instruction"]
    model = Policy3D(tiny(condition="latents"))
    before = fixed_loss(model, batch)
    train(model, batch, 60, lr=2e-3)
    after = fixed_loss(model, batch)
    assert after < 0.5 * before, (before, after)


def test_condition_and_no_latents_resolve_to_one_conditioning():
    from geomola.errors import ConfigError
    from geomola.models.policy_presets import PolicyConfig

    # configs saved before `condition` existed: both with latents, language with no_latents
    assert PolicyConfig.from_dict({"no_latents": False}).conditioning == "both"
    assert PolicyConfig.from_dict({"no_latents": True}).conditioning == "language"
    # a new run's default, and no_latents kept in step with the condition
    assert tiny().with_default_condition().conditioning == "latents"
    assert tiny(no_latents=True).with_default_condition().condition == "language"
    assert tiny(condition="language").no_latents is True and tiny(condition="both").no_latents is False
    with pytest.raises(ConfigError, match="contradicts"):
        tiny(no_latents=True, condition="latents")
    with pytest.raises(ConfigError, match="condition must be one of"):
        tiny(condition="words")


# ----------------------------------------------------------------------------- position pointer (issue 14)


def test_position_pointer_is_the_weighted_mean_of_valid_context_positions():
    """Equal scores average the valid tokens' positions and the origin; a dominant key picks its own position."""
    from geomola.models.policy import PositionPointer

    pointer = PositionPointer(6)
    for layer in (pointer.query, pointer.key):
        torch.nn.init.zeros_(layer.weight)
        torch.nn.init.zeros_(layer.bias)
    positions = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [9.0, 9.0, 9.0]]])
    valid = torch.tensor([[True, True, False]])  # the third token is masked out
    out = pointer(torch.ones(1, 1, 6), torch.randn(1, 3, 6), positions, valid)
    torch.testing.assert_close(out, torch.tensor([[[1.0 / 3, 2.0 / 3, 0.0]]]))  # (origin + t0 + t1) / 3
    with torch.no_grad():
        pointer.query.weight.copy_(torch.eye(6) * 10.0)
        pointer.key.weight.copy_(torch.eye(6) * 10.0)
    states = torch.zeros(1, 3, 6)
    states[0, 1, 0] = 1.0  # only token 1 aligns with the query e_0
    query = torch.zeros(1, 1, 6)
    query[0, 0, 0] = 1.0
    torch.testing.assert_close(pointer(query, states, positions, valid), positions[:, 1:2], atol=1e-4, rtol=0)


def test_position_pointer_needs_sample_heads_and_changes_only_the_position():
    from geomola.errors import ConfigError

    with pytest.raises(ConfigError, match="position_pointer"):
        tiny(position_pointer=True, head_output="epsilon", loss_target="epsilon")
    torch.manual_seed(0)
    model = Policy3D(tiny(position_pointer=True))
    batch = make_batch(b=2)
    ctx = model.encode_context(batch)
    noisy_p, noisy_r = torch.randn(2, 1, 1, 3), torch.randn(2, 1, 1, 6)
    t = torch.tensor([3, 7])
    pos_a, rot_a, grip_a = model.heads(ctx, noisy_p, noisy_r, t)
    with torch.no_grad():
        model.pointer.origin_key.add_(5.0)  # moves only the pointer's weights
    pos_b, rot_b, grip_b = model.heads(ctx, noisy_p, noisy_r, t)
    assert not torch.allclose(pos_a, pos_b)
    torch.testing.assert_close(rot_a, rot_b)
    torch.testing.assert_close(grip_a, grip_b)


# ------------------------------------------------------------------ what sampling computes once


def _perturbed(cfg) -> Policy3D:
    """A policy whose near-zero-initialised paths (conditions, modulation) are switched on by noise."""
    torch.manual_seed(0)
    model = Policy3D(cfg)
    for p in model.parameters():
        p.data.add_(torch.randn_like(p) * 0.05)
    return model


CACHE_CASES = {
    "tiny (pointer: every block returns all tokens)": dict(),
    "no pointer, two arms, horizon 3 (the last block returns the trajectory only)": dict(
        position_pointer=False, n_arms=2, mode="trajectory", horizon=3
    ),
}


@pytest.mark.parametrize("overrides", CACHE_CASES.values(), ids=list(CACHE_CASES))
def test_cached_context_changes_no_output_no_sample_and_no_gradient(overrides, monkeypatch):
    model = _perturbed(tiny(**overrides))
    cfg = model.config
    batch = make_batch(b=2, horizon=cfg.horizon, n_arms=cfg.n_arms, size=64)
    g = torch.Generator().manual_seed(5)
    shape = (2, cfg.horizon, cfg.n_arms)
    pos, rot, t = torch.randn(*shape, 3, generator=g), torch.randn(*shape, 6, generator=g), torch.tensor([3, 11])
    with torch.no_grad():
        cached = model.encode_context(batch)
        plain = model.encode_context(batch, cache=False)
        assert "ctx_rope" in cached and len(cached["cond_kv"]) == cfg.num_layers and "cond_kv" not in plain
        for a, b in zip(model.heads(cached, pos, rot, t), model.heads(plain, pos, rot, t)):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=0)

    def outputs() -> tuple[torch.Tensor, torch.Tensor]:
        model.eval()
        s = model.sample(batch, sampler="ddim", steps=5, generator=torch.Generator().manual_seed(1))
        model.train()
        model.zero_grad()
        torch.manual_seed(2)
        model.loss(batch)[0].backward()
        grads = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        return torch.cat([v.flatten() for v in s.values()]), grads

    sample_cached, grad_cached = outputs()
    uncached = Policy3D.encode_context
    monkeypatch.setattr(Policy3D, "encode_context", lambda self, b, cache=True: uncached(self, b, cache=False))
    sample_plain, grad_plain = outputs()
    torch.testing.assert_close(sample_cached, sample_plain, atol=1e-6, rtol=0)
    torch.testing.assert_close(grad_cached, grad_plain, atol=1e-6, rtol=1e-6)


def test_a_block_asked_for_the_first_tokens_returns_them_unchanged():
    model = _perturbed(tiny(position_pointer=False))
    block = model.blocks[0].eval()
    g = torch.Generator().manual_seed(3)
    x, pos = torch.randn(2, 9, 48, generator=g), torch.rand(2, 9, 3, generator=g)
    valid = torch.rand(2, 9, generator=g) > 0.3
    valid[:, 0] = True
    cond, cond_valid = torch.randn(2, 5, 48, generator=g), torch.ones(2, 5, dtype=torch.bool)
    temb = torch.randn(2, 48, generator=g)
    rope = model.rotary(pos)
    with torch.no_grad():
        full = block(x, valid, rope, cond, cond_valid, temb)
        first = block(x, valid, rope, cond, cond_valid, temb, block.cross_attn.project_kv(cond), n_out=2)
    assert first.shape == (2, 2, 48)
    torch.testing.assert_close(first, full[:, :2], atol=1e-6, rtol=0)
    assert (
        full[:, :2] - block(x[:, :2], valid[:, :2], model.rotary(pos[:, :2]), cond, cond_valid, temb)
    ).abs().max() > 1e-3
