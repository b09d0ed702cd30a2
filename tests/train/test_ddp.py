"""DDP with 2 gloo processes under torchrun: identical parameters on both ranks, equal step counts,
and the same result as one process with the same global batch (the ranks' shards union to it)."""

from __future__ import annotations

import os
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
    from geomola.train.config import RunConfig, TrainConfig

    torch.set_num_threads(1)
    out = Path(sys.argv[1])
    g = torch.Generator().manual_seed(0)
    x = torch.randn(24, 3, generator=g)
    y = x @ torch.tensor([1.0, -2.0, 0.5]) + 0.3
    data = TensorDataset(x, y)
    cfg = RunConfig(kind="ddptest", optim={"lr": 0.05}, train=TrainConfig(batch_size=4, steps=9, log_every=3, ckpt_every=5))
    torch.manual_seed(1 + rank())  # different init per rank: DDP must broadcast rank 0's
    model = nn.Linear(3, 1)
    seen = torch.zeros(1)

    def loss_fn(batch, step):
        xb, yb = batch
        seen.add_(len(xb))
        return ((model(xb).squeeze(-1) - yb) ** 2).mean(), {}

    def count(step, outputs):
        total = all_reduce_sum(torch.tensor([float(len(outputs["batch"][0]))]))
        assert total.item() == 4, total

    result = Trainer(model, loss_fn, data, cfg, out / "run", hooks=[count]).fit()
    torch.save({"params": [p.detach().clone() for p in model.parameters()], "step": result.step,
                "samples": seen.item()}, out / f"rank{rank()}.pt")
    cleanup()
    """
)


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")}
    repo = str(Path(__file__).resolve().parents[2])
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=repo + os.pathsep + env.get("PYTHONPATH", ""))
    return env


@pytest.mark.skipif(not TORCHRUN.exists(), reason="torchrun not installed next to python")
def test_two_process_gloo_ddp_matches_single_process(tmp_path):
    script = tmp_path / "ddp_job.py"
    script.write_text(SCRIPT)
    (tmp_path / "ddp").mkdir()
    (tmp_path / "one").mkdir()
    cmd = [str(TORCHRUN), "--standalone", "--nproc_per_node", "2", str(script), str(tmp_path / "ddp")]
    ddp = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=180)
    assert ddp.returncode == 0, ddp.stdout[-3000:] + ddp.stderr[-3000:]
    single = subprocess.run([sys.executable, str(script), str(tmp_path / "one")], env=_env(),
                            capture_output=True, text=True, timeout=120)
    assert single.returncode == 0, single.stderr[-3000:]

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
