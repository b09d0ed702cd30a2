"""Silent wrong results: fresh `train-policy` runs were not reproducible (issue 13, item 11).

The policy was built (its weights drawn) before the run's seed was set, so two fresh runs with
one seed trained different models. Now the seed comes first.
"""

from __future__ import annotations

import torch

from geomola.runs.checkpoint import seed_everything
from geomola.runs.config import load_config
from geomola.train import policy as tp


def _weights(dataset, out, seed: int) -> dict[str, torch.Tensor]:
    cfg = load_config(
        "policy/tiny",
        None,
        {"train.steps": 2, "train.seed": seed, "model.no_latents": True, "train.ckpt_every": 2, "train.log_every": 2},
    )
    tp.run_train_policy(cfg, dataset, out, log=lambda s: None)
    from geomola.eval.policy_api import Policy

    return {k: v.clone() for k, v in Policy.load(out, device="cpu").model.state_dict().items()}


def test_two_fresh_runs_with_one_seed_train_identical_weights(synthetic_dataset, tmp_path):
    torch.set_num_threads(1)
    a = _weights(synthetic_dataset, tmp_path / "a", seed=3)
    seed_everything(12345)  # whatever ran before in the process must not matter
    torch.rand(7)
    b = _weights(synthetic_dataset, tmp_path / "b", seed=3)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    c = _weights(synthetic_dataset, tmp_path / "c", seed=4)
    assert any(not torch.equal(a[k], c[k]) for k in a)
