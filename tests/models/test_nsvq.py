"""NSVQ: noise substitution, exact codes at inference, dead-code re-seeding, DDP consistency."""

from __future__ import annotations

import math

import pytest
import torch
import torch.multiprocessing as mp

from geomola.models.nsvq import NSVQ, ReplacementSchedule, perplexity

torch.set_num_threads(1)


def test_gradients_reach_encoder_and_codebook():
    torch.manual_seed(0)
    enc = torch.nn.Linear(6, 8)
    vq = NSVQ(num_codes=5, dim=8)
    inp = torch.randn(4, 3, 6, requires_grad=True)
    out = vq(enc(inp), train=True)
    out.quantized.pow(2).sum().backward()  # L_vq left out: the substitution alone must carry gradients
    assert inp.grad is not None and inp.grad.abs().sum() > 0
    assert enc.weight.grad.abs().sum() > 0
    used = torch.unique(out.indices)
    grad_rows = vq.codebook.grad.abs().sum(1)
    assert (grad_rows[used] > 0).all()
    unused = torch.ones(5, dtype=torch.bool)
    unused[used] = False
    assert (grad_rows[unused] == 0).all()


def test_training_output_lies_at_the_code_distance():
    torch.manual_seed(1)
    vq = NSVQ(num_codes=7, dim=4)
    x = torch.randn(3, 2, 4)
    out = vq(x, train=True)
    code = vq.codebook[out.indices]
    torch.testing.assert_close((out.quantized - x).norm(dim=-1), (x - code).norm(dim=-1))


def test_eval_returns_exact_codebook_rows_of_the_nearest_code():
    torch.manual_seed(2)
    vq = NSVQ(num_codes=9, dim=5).eval()
    x = torch.randn(6, 4, 5)
    out = vq(x)
    brute = torch.cdist(x.reshape(-1, 5), vq.codebook.detach()).argmin(1).reshape(6, 4)
    assert torch.equal(out.indices, brute)
    for b in range(6):
        for j in range(4):
            assert torch.equal(out.quantized[b, j], vq.codebook[out.indices[b, j]])
    assert vq.usage.sum() == 0  # evaluation never counts usage


def test_vq_loss_hand_computed():
    vq = NSVQ(num_codes=2, dim=2, beta=0.25)
    with torch.no_grad():
        vq.codebook.copy_(torch.tensor([[0.0, 0.0], [3.0, 3.0]]))
    out = vq(torch.tensor([[[1.0, 0.0]]]), train=False)
    # nearest code (0, 0): mean squared error 0.5, times (1 + beta)
    assert out.indices.item() == 0
    assert out.loss.item() == pytest.approx(0.5 * 1.25)


def test_perplexity_of_known_distributions():
    assert perplexity(torch.tensor([5.0, 0, 0, 0])) == pytest.approx(1.0)
    assert perplexity(torch.tensor([3.0, 3, 3, 3, 0, 0])) == pytest.approx(4.0)
    assert perplexity(torch.tensor([1.0, 1.0, 2.0])) == pytest.approx(2**1.5)  # exp(1.5 ln 2)
    assert perplexity(torch.zeros(3)) == 0.0


def test_usage_counts_and_batch_metrics():
    vq = NSVQ(num_codes=4, dim=2)
    with torch.no_grad():
        vq.codebook.copy_(torch.tensor([[0.0, 0], [10, 0], [0, 10], [10, 10]]))
    x = torch.tensor([[[0.1, 0.0], [9.9, 0.1]], [[0.2, 0.1], [0.0, 0.3]]])
    out = vq(x, train=True)
    assert vq.usage.tolist() == [3.0, 1.0, 0.0, 0.0]
    m = out.metrics()
    assert m["utilisation"] == 0.5
    p = torch.tensor([0.75, 0.25])
    assert m["perplexity"] == pytest.approx(math.exp(-(p * p.log()).sum().item()))
    assert vq.dead_codes() == 2


def test_replaced_codes_never_duplicate_live_codes_and_sit_at_their_scale():
    torch.manual_seed(3)
    vq = NSVQ(num_codes=16, dim=8, jitter=0.1)
    live = torch.arange(6)
    vq.usage[live] = 1.0
    before = vq.codebook.detach().clone()
    # worst case: the batch's encoder outputs are exact copies of live codes
    cand = before[live].repeat(2, 1)
    n = vq.replace_dead_codes(cand)
    after = vq.codebook.detach()
    assert n == 10
    assert torch.equal(after[live], before[live])  # live codes untouched
    new = after[6:]
    assert torch.cdist(new, after[live]).min() > 0
    dn = torch.cdist(new, new) + torch.eye(10) * 1e9
    assert dn.min() > 0  # no two new codes equal either
    scale = before[live].std(0).mean()
    off = torch.cdist(new, cand).min(1).values  # distance to the candidate each came from
    assert (off > 0.01 * scale).all() and (off < 1.0 * scale).all()
    assert vq.usage.sum() == 0  # the window restarts


def test_no_replacement_without_dead_codes():
    vq = NSVQ(num_codes=4, dim=3)
    vq.usage.fill_(2.0)
    before = vq.codebook.detach().clone()
    assert vq.replace_dead_codes(torch.randn(10, 3)) == 0
    assert torch.equal(before, vq.codebook.detach())


def test_schedule_shrinks_and_stops():
    s = ReplacementSchedule([(100, 10), (1000, 100)])
    fired = [k for k in range(1, 2001) if s.should_replace(k)]
    assert fired[:3] == [10, 20, 30]
    assert 90 in fired and 100 in fired and 110 not in fired and 200 in fired
    assert max(fired) == 900
    with pytest.raises(ValueError):
        ReplacementSchedule([(100, 0)])


def test_maybe_replace_uses_the_last_training_batch():
    torch.manual_seed(4)
    vq = NSVQ(num_codes=8, dim=4, schedule=[(100, 5)])
    x = torch.randn(2, 3, 4) * 5 + 20  # far from every initial code
    vq(x, train=True)
    assert vq.maybe_replace(4) == 0  # not a replacement step
    assert vq.maybe_replace(5) == 7
    # every re-seeded code lies near one of the batch's encoder outputs
    near = torch.cdist(vq.codebook.detach(), x.reshape(-1, 4)).min(1).values
    assert (near < 5.0).sum() >= 7


class _EncVQ(torch.nn.Module):
    """An encoder followed by NSVQ, the unit DDP wraps in the test."""

    def __init__(self):
        super().__init__()
        self.enc = torch.nn.Linear(6, 4)
        self.vq = NSVQ(num_codes=16, dim=4)

    def forward(self, x):
        out = self.vq(self.enc(x), train=True)
        return out.quantized.pow(2).mean() + out.loss, out.indices


def _ddp_step(rank: int, out_dir: str) -> None:
    """One DDP step and one dead-code replacement on this rank; saves what the test compares."""
    torch.manual_seed(0)  # same initial weights on every rank
    model = _EncVQ()
    ddp = torch.nn.parallel.DistributedDataParallel(model)
    opt = torch.optim.SGD(ddp.parameters(), lr=0.1)
    g = torch.Generator().manual_seed(100 + rank)  # different data per rank
    x = torch.randn(5, 2, 6, generator=g) * (1 + rank)
    loss, idx = ddp(x)
    loss.backward()
    opt.step()
    vq = model.vq
    local = torch.bincount(idx.reshape(-1), minlength=16).float()
    usage = vq.usage.clone()
    replaced = vq.replace_dead_codes(vq._last_inputs)  # each rank offers its own batch
    torch.save(
        {
            "codebook": vq.codebook.detach().clone(),
            "usage": usage,
            "total": vq.total_usage.clone(),
            "local": local,
            "replaced": replaced,
            "after_usage": vq.usage.clone(),
        },
        f"{out_dir}/rank{rank}.pt",
    )


def _ddp_worker(rank: int, world: int, init: str, out_dir: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        _ddp_step(rank, out_dir)  # returns with the DDP wrapper, and its hold on the group, released
    finally:
        dist.barrier()  # no rank tears gloo down while the other still talks to it
        dist.destroy_process_group()


def test_two_gloo_ranks_end_with_identical_codebook_and_counts(tmp_path):
    init = f"file://{tmp_path}/pg"
    mp.spawn(_ddp_worker, args=(2, init, str(tmp_path)), nprocs=2, join=True)
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt") for r in range(2))
    assert not torch.equal(r0["local"], r1["local"])  # the ranks really saw different codes
    assert torch.equal(r0["usage"], r1["usage"])
    assert torch.equal(r0["usage"], r0["local"] + r1["local"])  # counts summed over ranks
    assert torch.equal(r0["total"], r1["total"])
    assert r0["replaced"] == r1["replaced"] > 0
    assert torch.equal(r0["codebook"], r1["codebook"])
    assert r0["after_usage"].sum() == 0 and r1["after_usage"].sum() == 0
