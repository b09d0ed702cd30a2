"""Policy speed and sampler trade-off: training step, achieved FLOP/s against a matmul, DDPM vs DDIM.

    python benchmarks/policy.py [--presets tiny,rlbench] [--batch 8] [--repeats 3] [--warmup 1]
                                [--threads 2] [--steps 200] [--policy RUN] [--data CONVERTED]
                                [--rlbench ../shared/data/rlbench/open_drawer] [--skip-offline]

Part 1, per preset (1 camera, the preset's image size and embedding): the time of one training
step (loss, backward, AdamW) on a batch of --batch keypose samples of a small synthetic dataset
(resized to the preset's image size), its FLOPs from torch's flop counter, and the achieved
FLOP/s beside a large matmul's measured in the same run; then the latency of one action (batch 1)
with DDPM over all the preset's diffusion steps and with DDIM-10. Goals (issue 5): the rlbench
step at >= 30 % of the matmul FLOP/s; DDIM-10 >= 8x faster than DDPM-100.

Part 2: the tiny preset (no latents) is trained for --steps on the real RLBench open_drawer demos
(or --policy RUN --data CONVERTED is reused) and evaluated offline on every keypose with DDPM and
DDIM-10; both position errors and their ratio are printed (goal: DDIM within 10 % of DDPM). The
part is skipped with a message when the real sample is absent. Timings are best of --repeats.
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the repository root instead of this folder, whose module names (e.g. inspect.py) shadow the stdlib's
sys.path[:] = [str(REPO)] + [p for p in sys.path if Path(p or ".").resolve() != REPO / "benchmarks"]

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402

from benchmarks._machine import machine_line  # noqa: E402
from benchmarks.matmul_flops import measure_matmul_flops, measure_step_flops  # noqa: E402
from benchmarks.timing import best_time  # noqa: E402

DEFAULT_RLBENCH = REPO.parent / "shared" / "data" / "rlbench" / "open_drawer"


def preset_batch(name: str, ds: Any, batch: int) -> tuple[Any, dict[str, Any]]:
    """A fresh policy of preset `name` (bounds from `ds`) and a batch of its keypose samples with latent codes."""
    from geomola.runs.config import load_config
    from geomola.runs.samples import fill_policy_from_dataset as fill_from_dataset
    from geomola.runs.samples import sample_dataset
    from geomola.train.policy import build_policy

    cfg = fill_from_dataset(load_config(f"policy/{name}"), ds, None)
    samples = sample_dataset(cfg, ds, list(range(len(ds))), augment=False)
    items = [samples[i % len(samples)] for i in range(batch)]
    data = torch.utils.data.default_collate(items)
    m = cfg.model
    data["latent_codes"] = torch.randint(
        0, m.codebook_size, (batch, m.n_latents), generator=torch.Generator().manual_seed(0)
    )
    torch.manual_seed(0)
    return build_policy(cfg), data


def first_item(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch's first sample as a batch of one (tensors sliced, lists cut)."""
    return {k: (v[:1] if isinstance(v, (torch.Tensor, list)) else v) for k, v in batch.items()}


def step_figures(name: str, ds: Any, args: argparse.Namespace, matmul: float) -> None:
    """Print the training step time, its FLOP/s against `matmul`, and the DDPM / DDIM-10 action latency."""
    model, batch = preset_batch(name, ds, args.batch)
    m = model.config
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    model.train()

    def step() -> None:
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    def fwd_bwd() -> None:
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()

    step_s = best_time(step, args.repeats, args.warmup)
    flops = measure_step_flops(fwd_bwd)
    achieved = flops / step_s
    n_params = sum(p.numel() for p in model.parameters()) / 1e6
    print(
        f"[{name}] {m.image_size}x{m.image_size}, {m.n_cameras} camera, embedding {m.embedding_dim}, "
        f"{m.num_layers} layers, {n_params:.2f} M parameters, batch {args.batch}"
    )
    print(
        f"[{name}] training step: {step_s * 1e3:.1f} ms ({args.batch / step_s:.1f} samples/s), "
        f"{flops / 1e9:.2f} GFLOP counted -> {achieved / 1e9:.2f} GFLOP/s = {100 * achieved / matmul:.1f} % "
        f"of the matmul's {matmul / 1e9:.1f} GFLOP/s"
    )

    model.eval()
    one = first_item(batch)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        ddpm = best_time(lambda: model.sample(one, sampler="ddpm", generator=g), args.repeats, args.warmup)
        ddim = best_time(lambda: model.sample(one, sampler="ddim", steps=10, generator=g), args.repeats, args.warmup)
    print(
        f"[{name}] one action: DDPM-{m.diffusion_steps} {ddpm * 1e3:.1f} ms, DDIM-10 {ddim * 1e3:.1f} ms, "
        f"speed-up {ddpm / ddim:.1f}x"
    )


def convert_rlbench(raw: Path, out: Path) -> Path:
    """Convert the real RLBench demos at `raw` into `out` (default options)."""
    from geomola.pipelines.driver import ConvertOptions, convert
    from geomola.pipelines.rlbench import RLBenchSource

    convert(RLBenchSource(), raw, out, ConvertOptions(show_progress=False))
    return out


def train_tiny(data: Path, out: Path, steps: int, batch: int) -> Path:
    """Overfit the tiny no-latents preset on every episode of `data` for `steps` steps into `out`."""
    from geomola.runs.config import load_config
    from geomola.train.policy import run_train_policy

    values = {
        "model.no_latents": True,
        "train.steps": steps,
        "train.batch_size": batch,
        "train.log_every": max(steps // 4, 1),
        "train.ckpt_every": steps,
        "data.val_episodes": 0,
        "options.augment": False,
    }
    run_train_policy(load_config("policy/tiny", None, values), data, out, log=lambda s: None)
    return out


def offline_figures(run: Path, data: Path) -> None:
    """Evaluate `run` on every keypose of `data` with DDPM (all steps) and DDIM-10; print errors, ratio, time."""
    import geomola
    from geomola.eval.offline import evaluate_offline, evaluation_samples
    from geomola.eval.policy_api import Policy

    ds = geomola.open_dataset(data)
    reports = {}
    for sampler, steps in (("ddpm", None), ("ddim", 10)):
        policy = Policy.load(run, device="cpu", sampler=sampler, steps=steps)
        samples = evaluation_samples(policy, ds, "all", show_progress=False)
        t = time.perf_counter()
        reports[sampler] = (
            evaluate_offline(policy, samples, batch_size=16, show_progress=False),
            time.perf_counter() - t,
            policy.model.config.diffusion_steps,
        )
    for sampler, (rep, secs, n) in reports.items():
        o = rep.overall
        label = f"DDPM-{n}" if sampler == "ddpm" else "DDIM-10"
        print(
            f"offline {label:>8}: position {o.position_error_cm:.2f} cm, rotation {o.rotation_error_deg:.1f} deg, "
            f"gripper {100 * o.gripper_accuracy:.0f} %, n={o.n}, {secs:.1f} s"
        )
    ddpm, ddim = reports["ddpm"][0].overall, reports["ddim"][0].overall
    print(
        f"offline DDIM-10 / DDPM position error: {ddim.position_error_cm / ddpm.position_error_cm:.2f} "
        f"(goal <= 1.10); evaluation time DDPM / DDIM: {reports['ddpm'][1] / reports['ddim'][1]:.1f}x"
    )


def main() -> None:
    """Parse the options, run part 1 per preset, then part 2 unless skipped or the sample is absent."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="tiny,rlbench")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (0: leave as is)")
    parser.add_argument("--matmul-n", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=200, help="training steps of the tiny policy in part 2")
    parser.add_argument("--policy", type=Path, help="a trained policy run to evaluate instead of training one")
    parser.add_argument("--data", type=Path, help="the converted dataset of --policy (default: convert --rlbench)")
    parser.add_argument("--rlbench", type=Path, default=DEFAULT_RLBENCH, help="raw RLBench demos (PerAct layout)")
    parser.add_argument("--skip-offline", action="store_true")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(machine_line(), flush=True)

    import geomola
    from tests.fixtures.synthetic import write_synthetic_dataset

    with tempfile.TemporaryDirectory() as tmp:
        ds = geomola.open_dataset(
            write_synthetic_dataset(Path(tmp) / "synthetic", n_episodes=2, length=12, size=(64, 64))
        )
        for name in [p for p in args.presets.split(",") if p]:
            matmul = measure_matmul_flops(args.matmul_n, torch.float32, "cpu")  # beside each preset: same load
            step_figures(name, ds, args, matmul)

        if args.skip_offline:
            return
        if args.policy is not None:
            if args.data is None:
                parser.error("--policy needs --data (the converted dataset it was trained on)")
            offline_figures(args.policy, args.data)
            return
        if not args.rlbench.exists():
            print(f"offline DDPM vs DDIM skipped: the real RLBench sample {args.rlbench} is absent")
            return
        t = time.perf_counter()
        data = args.data or convert_rlbench(args.rlbench, Path(tmp) / "open_drawer")
        t_conv = time.perf_counter() - t
        t = time.perf_counter()
        run = train_tiny(data, Path(tmp) / "policy", args.steps, args.batch)
        print(
            f"offline: converted {args.rlbench.name} in {t_conv:.1f} s, trained the tiny preset "
            f"{args.steps} steps (batch {args.batch}, no latents) in {time.perf_counter() - t:.1f} s"
        )
        offline_figures(run, data)


if __name__ == "__main__":
    main()
