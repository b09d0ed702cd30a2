"""DDP with 2 gloo processes under torchrun: identical parameters on both ranks, equal step counts,
and the same result as one process with the same global batch (the ranks' shards union to it)."""

from __future__ import annotations

import os
import runpy
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

TORCHRUN = Path(sys.executable).with_name("torchrun")

SCRIPT = textwrap.dedent(
    """
    import sys
    from pathlib import Path
    import torch
    from torch import nn
    from torch.utils.data import TensorDataset
    from geomola.train import Trainer, cleanup, rank, all_reduce_sum
    from geomola.runs.config import RunConfig, TrainConfig

    torch.set_num_threads(1)
    out, steps, resume, noise = Path(sys.argv[1]), int(sys.argv[2]), sys.argv[3] == "resume", float(sys.argv[4])
    g = torch.Generator().manual_seed(0)
    x = torch.randn(24, 3, generator=g)
    y = x @ torch.tensor([1.0, -2.0, 0.5]) + 0.3
    data = TensorDataset(x, y)
    cfg = RunConfig(kind="ddptest", optim={"lr": 0.05}, train=TrainConfig(batch_size=4, steps=steps, log_every=1, ckpt_every=5))
    torch.manual_seed(1 + rank())  # different init per rank: DDP must broadcast rank 0's
    model = nn.Linear(3, 1)
    seen = torch.zeros(1)

    def loss_fn(batch, step):
        xb, yb = batch
        seen.add_(len(xb))
        xb = xb + noise * torch.randn_like(xb)  # per-rank RNG stream
        return ((model(xb).squeeze(-1) - yb) ** 2).mean(), {}

    def count(step, outputs):
        total = all_reduce_sum(torch.tensor([float(len(outputs["batch"][0]))]))
        assert total.item() == 4, total

    result = Trainer(model, loss_fn, data, cfg, out / "run", hooks=[count], resume=resume).fit()
    torch.save({"params": [p.detach().clone() for p in model.parameters()], "step": result.step,
                "samples": seen.item()}, out / f"rank{rank()}.pt")
    cleanup()
    """
)


def _env() -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
    }
    repo = str(Path(__file__).resolve().parents[2])
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=repo + os.pathsep + env.get("PYTHONPATH", ""))
    return env


def _run(tmp_path: Path, out: str, steps: int, resume: bool = False, noise: float = 0.0, nproc: int = 2) -> None:
    """Run the job script under torchrun (nproc > 1) or as a plain process, writing into tmp_path/out."""
    script = tmp_path / "ddp_job.py"
    script.write_text(SCRIPT)
    (tmp_path / out).mkdir(exist_ok=True)
    args = [str(script), str(tmp_path / out), str(steps), "resume" if resume else "fresh", str(noise)]
    if nproc == 1:  # in this process: saves a Python start-up
        old_argv, sys.argv = sys.argv, args
        try:
            runpy.run_path(str(script), run_name="__main__")
        finally:
            sys.argv = old_argv
        return
    launcher = [str(TORCHRUN), "--standalone", "--nproc_per_node", str(nproc)]
    proc = subprocess.run(launcher + args, env=_env(), capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


needs_torchrun = pytest.mark.skipif(not TORCHRUN.exists(), reason="torchrun not installed next to python")


@needs_torchrun
def test_two_process_gloo_ddp_matches_single_process(tmp_path):
    _run(tmp_path, "ddp", 9)
    _run(tmp_path, "one", 9, nproc=1)

    r0, r1 = (torch.load(tmp_path / "ddp" / f"rank{r}.pt") for r in (0, 1))
    ref = torch.load(tmp_path / "one" / "rank0.pt")
    assert r0["step"] == r1["step"] == ref["step"] == 9
    assert r0["samples"] == r1["samples"] == 9 * 2  # each rank took half of every global batch
    for a, b, c in zip(r0["params"], r1["params"], ref["params"], strict=True):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-6)
    ckpts = sorted(p.name for p in (tmp_path / "ddp" / "run" / "checkpoints").iterdir())
    assert ckpts == ["latest", "step-000005", "step-000009"]
    state = torch.load(tmp_path / "ddp" / "run" / "checkpoints" / "step-000009" / "state.pt", weights_only=True)
    assert len(state["rng"]) == 2 and state["world_size"] == 2


@needs_torchrun
@pytest.mark.slow
def test_ddp_resume_matches_uninterrupted(tmp_path):
    from geomola.train import read_metrics

    _run(tmp_path, "full", 9, noise=0.1)
    _run(tmp_path, "cut", 6, noise=0.1)  # 24 samples / 4 = 6 steps per epoch: checkpoint 5 and 6
    _run(tmp_path, "cut", 9, resume=True, noise=0.1)
    for r in (0, 1):
        a, b = (torch.load(tmp_path / run / f"rank{r}.pt") for run in ("full", "cut"))
        assert all(torch.equal(x, y) for x, y in zip(a["params"], b["params"], strict=True))
    full, cut = ([(m["step"], m["loss"]) for m in read_metrics(tmp_path / run / "run")] for run in ("full", "cut"))
    assert full == cut and [s for s, _ in cut] == list(range(1, 10))
