"""Policy cost: per preset and backbone, the training step, one action with DDPM and DDIM, the time of
one denoising step, peak memory and where the FLOPs go; then the DDPM vs DDIM offline trade-off.

    python benchmarks/policy.py [--presets tiny,rlbench] [--backbones cnn,clip-rn50] [--clip-weights FILE]
                                [--batch 8] [--repeats 3] [--warmup 1] [--threads 2] [--matmul-n 1024] [--profile ROWS]
                                [--steps 200] [--policy RUN] [--data CONVERTED]
                                [--rlbench ../shared/data/rlbench/open_drawer] [--skip-offline]

Part 1 runs each preset/backbone pair in a fresh process (`--one PRESET/BACKBONE`: memory figures of
one configuration are not disturbed by another's), at 1 camera, the preset's image size and
embedding, on a batch of --batch keypose samples of a small synthetic dataset. It prints:
- the FLOPs of a training step by part (benchmarks/policy_flops.py): the backbone, the scene encoding
  (the rest of encode_context), one denoising step (the denoiser on the batch) and the backward pass,
  counted by torch's counter plus the CPU attention kernels it lacks (rows measured before issue 16
  counted no attention);
- the training step's time (loss, backward, the training loop's optimiser) and its achieved FLOP/s
  beside a 1024^3 matmul's measured in the same process just after it; goal (issue 16): the rlbench
  step at >= 40 % of the matmul FLOP/s, printed as met or missed;
- one action (batch 1): the context encoding, one denoising step measured alone (time, FLOPs, FLOP/s),
  DDPM over all the preset's steps and DDIM-10 (goal, issue 5: DDIM-10 >= 8x faster than DDPM-100);
- peak memory (benchmarks/_memory.py): the resident memory the training step and a DDPM action add
  over the process's resident size before them (Linux high-water mark, reset before each phase),
  beside that resident size (libraries, weights, the batch);
- with --profile ROWS, the ROWS operators of one training step that took the most time of their own.
clip-rn50 is CLIP's ResNet-50 (frozen, layer2 features at stride 8); without --clip-weights it gets
random weights of the same architecture, which cost the same but mean nothing, and says so.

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
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import torch  # noqa: E402

from benchmarks._machine import machine_line  # noqa: E402
from benchmarks._memory import peak_mb, reset_peak, resident_mb  # noqa: E402
from benchmarks.matmul_flops import measure_matmul_flops  # noqa: E402
from benchmarks.policy_flops import noisy_inputs, sampling_flops, train_step_flops  # noqa: E402
from benchmarks.timing import best_time  # noqa: E402

DEFAULT_RLBENCH = REPO.parent / "shared" / "data" / "rlbench" / "open_drawer"
BACKBONES = ("cnn", "clip-rn50")
FLOP_GOAL = 0.40  # of the matmul's FLOP/s, for the rlbench training step (issue 16)
GOAL_PRESET = "rlbench"


def synthetic_dataset(folder: Path) -> Any:
    """A small synthetic dataset (2 episodes of 12 frames, one 64x64 camera) written into `folder`."""
    import geomola
    from tests.fixtures.synthetic import write_synthetic_dataset

    return geomola.open_dataset(write_synthetic_dataset(folder / "synthetic", n_episodes=2, length=12, size=(64, 64)))


def backbone_overrides(backbone: str, weights: Path | None, folder: Path) -> tuple[dict[str, Any], str]:
    """Config overrides for `backbone` and a note on its weights; clip-rn50 without `weights` gets a file
    of random weights of its architecture written into `folder`."""
    if backbone != "clip-rn50":
        return {"model.backbone": backbone}, ""
    if weights is None:
        from safetensors.torch import save_file

        from geomola.models.backbones import CLIPResNet50

        torch.manual_seed(0)
        weights = folder / "clip_rn50_random.safetensors"
        save_file(CLIPResNet50().state_dict(), str(weights))
        note = "random weights of CLIP RN50's architecture (no --clip-weights): the same cost, meaningless features"
    else:
        note = f"weights {weights}"
    return {"model.backbone": backbone, "model.backbone_weights": str(weights)}, note


def preset_batch(
    name: str, ds: Any, batch: int, overrides: dict[str, Any] | None = None
) -> tuple[Any, dict[str, Any], Any]:
    """A fresh policy of preset `name` (bounds from `ds`, `overrides` applied), a batch of its keypose
    samples with latent codes, and the run config."""
    from geomola.runs.config import load_config
    from geomola.runs.samples import fill_policy_from_dataset as fill_from_dataset
    from geomola.runs.samples import sample_dataset
    from geomola.train.policy import build_policy

    cfg = fill_from_dataset(load_config(f"policy/{name}", None, overrides), ds, None)
    samples = sample_dataset(cfg, ds, list(range(len(ds))), augment=False)
    items = [samples[i % len(samples)] for i in range(batch)]
    data = torch.utils.data.default_collate(items)
    m = cfg.model
    data["latent_codes"] = torch.randint(
        0, m.codebook_size, (batch, m.n_latents), generator=torch.Generator().manual_seed(0)
    )
    torch.manual_seed(0)
    return build_policy(cfg), data, cfg


def first_item(batch: dict[str, Any]) -> dict[str, Any]:
    """The batch's first sample as a batch of one (tensors sliced, lists cut)."""
    return {k: (v[:1] if isinstance(v, (torch.Tensor, list)) else v) for k, v in batch.items()}


def _g(flops: float) -> str:
    return f"{flops / 1e9:.3g} G"  # 3 significant digits: a denoising step of the tiny preset is ~0.01 G


def added_memory(peak: float | None, base: float | None) -> str:
    """'+812 MB over 410 MB': what a phase added to the resident memory it started from."""
    return "n/a" if peak is None or base is None else f"+{peak - base:.0f} MB over {base:.0f} MB"


def train_figures(tag: str, model: Any, batch: dict[str, Any], cfg: Any, args: argparse.Namespace) -> str:
    """Print the training step's FLOP breakdown, time and FLOP/s against the matmul; return the peak
    resident memory it added, as text."""
    from geomola.train.loop import build_optimizer

    f = train_step_flops(model, batch)
    print(
        f"{tag} FLOPs of a training step: backbone {_g(f.backbone)}, scene encoding {_g(f.scene)}, one denoising "
        f"step {_g(f.denoise_step)}, rest of the forward {_g(f.forward_other)}, backward {_g(f.backward)}; "
        f"total {_g(f.total)}",
        flush=True,
    )
    opt = build_optimizer([p for p in model.parameters() if p.requires_grad], cfg.optim)  # as train-policy's
    model.train()

    def step() -> None:
        loss, _ = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()

    reset_peak()
    base = resident_mb()
    step_s = best_time(step, args.repeats, args.warmup)
    peak = peak_mb()
    matmul = measure_matmul_flops(args.matmul_n, torch.float32, "cpu")  # just after: the same load
    share = f.total / step_s / matmul
    goal = ""
    if tag.startswith(f"[{GOAL_PRESET}/"):
        goal = f" (goal >= {FLOP_GOAL:.0%}: {'met' if share >= FLOP_GOAL else 'missed'})"
    print(
        f"{tag} training step: {step_s * 1e3:.1f} ms ({args.batch / step_s:.1f} samples/s), "
        f"{f.total / step_s / 1e9:.1f} GFLOP/s = {100 * share:.1f} % of the matmul's {matmul / 1e9:.1f} GFLOP/s{goal}",
        flush=True,
    )
    if args.profile:
        from torch.profiler import profile

        with profile() as prof:
            step()
        n = torch.get_num_threads()
        print(f"{tag} one training step's operators by own time (torch.profiler, {n} thread{'s' if n != 1 else ''}):")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.profile), flush=True)
    model.zero_grad(set_to_none=True)
    return added_memory(peak, base)


def action_figures(tag: str, model: Any, one: dict[str, Any], args: argparse.Namespace) -> str:
    """Print one action's latency: the context, one denoising step alone, DDPM and DDIM-10; return the peak
    resident memory a DDPM action added, as text."""
    model.eval()
    encode_flops, step_flops = sampling_flops(model, one)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        encode_s = best_time(lambda: model.encode_context(one), args.repeats, args.warmup)
        ctx = model.encode_context(one)
        pos, rot, t = noisy_inputs(model, 1)
        denoise_s = best_time(lambda: model.denoise(ctx, pos, rot, t), 5 * args.repeats, args.warmup)
        ddim = best_time(lambda: model.sample(one, sampler="ddim", steps=10, generator=g), args.repeats, args.warmup)
        reset_peak()
        base = resident_mb()
        ddpm = best_time(lambda: model.sample(one, sampler="ddpm", generator=g), args.repeats, args.warmup)
        peak = peak_mb()
    n = model.config.diffusion_steps
    print(
        f"{tag} one action (batch 1): context {encode_s * 1e3:.1f} ms ({_g(encode_flops)}FLOP), one denoising step "
        f"{denoise_s * 1e3:.2f} ms ({_g(step_flops)}FLOP, {step_flops / denoise_s / 1e9:.1f} GFLOP/s); "
        f"DDPM-{n} {ddpm * 1e3:.1f} ms ({(ddpm - encode_s) / n * 1e3:.2f} ms a step with the scheduler's update), "
        f"DDIM-10 {ddim * 1e3:.1f} ms, speed-up {ddpm / ddim:.1f}x",
        flush=True,
    )
    return added_memory(peak, base)


def configuration_figures(name: str, backbone: str, args: argparse.Namespace) -> None:
    """Print the FLOP breakdown, training step, one action's latency and peak memory of one preset/backbone."""
    tag = f"[{name}/{backbone}]"
    with tempfile.TemporaryDirectory() as tmp:
        overrides, note = backbone_overrides(backbone, args.clip_weights, Path(tmp))
        model, batch, cfg = preset_batch(name, synthetic_dataset(Path(tmp)), args.batch, overrides)
    m = model.config
    print(f"{tag} {machine_line()}", flush=True)
    if note:
        print(f"{tag} backbone: {note}")
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad) / 1e6
    frozen = sum(p.numel() for p in model.parameters() if not p.requires_grad) / 1e6
    one = first_item(batch)
    with torch.no_grad():
        n_ctx = model.encode_context(one)["ctx_tok"].shape[1]
    print(
        f"{tag} {m.image_size}x{m.image_size}, {m.n_cameras} camera, embedding {m.embedding_dim}, {m.num_layers} layers, "
        f"{n_ctx} context tokens, {trainable:.2f} M trainable parameters (+ {frozen:.2f} M frozen), batch {args.batch}"
    )
    train_mb = train_figures(tag, model, batch, cfg, args)
    action_mb = action_figures(tag, model, one, args)
    print(
        f"{tag} peak resident memory: training step {train_mb} (activations, gradients, optimiser state), "
        f"DDPM action {action_mb} (the resident before: libraries, weights, the batch)",
        flush=True,
    )


def child_command(name: str, backbone: str, args: argparse.Namespace) -> list[str]:
    """The command measuring one preset/backbone pair in a fresh process."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", f"{name}/{backbone}", "--skip-offline"]
    cmd += ["--batch", str(args.batch), "--repeats", str(args.repeats), "--warmup", str(args.warmup)]
    cmd += ["--threads", str(args.threads), "--matmul-n", str(args.matmul_n), "--profile", str(args.profile)]
    return cmd + (["--clip-weights", str(args.clip_weights)] if args.clip_weights else [])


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
    """Parse the options, run part 1 per preset and backbone in child processes, then part 2 unless
    skipped or the sample is absent."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default="tiny,rlbench")
    parser.add_argument("--backbones", default="cnn,clip-rn50", help=f"comma-separated, of {', '.join(BACKBONES)}")
    parser.add_argument("--clip-weights", type=Path, help="CLIP RN50 weights for clip-rn50 (default: random ones)")
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (0: leave as is)")
    parser.add_argument("--matmul-n", type=int, default=1024)
    parser.add_argument("--profile", type=int, default=0, metavar="ROWS", help="print a step's top ROWS operators")
    parser.add_argument("--steps", type=int, default=200, help="training steps of the tiny policy in part 2")
    parser.add_argument("--policy", type=Path, help="a trained policy run to evaluate instead of training one")
    parser.add_argument("--data", type=Path, help="the converted dataset of --policy (default: convert --rlbench)")
    parser.add_argument("--rlbench", type=Path, default=DEFAULT_RLBENCH, help="raw RLBench demos (PerAct layout)")
    parser.add_argument("--skip-offline", action="store_true")
    parser.add_argument("--one", metavar="PRESET/BACKBONE", help=argparse.SUPPRESS)  # a child of part 1
    args = parser.parse_args()
    backbones = [b for b in args.backbones.split(",") if b]
    unknown = sorted(set(backbones) - set(BACKBONES))
    if unknown:
        parser.error(f"--backbones: unknown {', '.join(unknown)}; use {', '.join(BACKBONES)}")
    if args.clip_weights is not None and not args.clip_weights.is_file():
        parser.error(f"--clip-weights: {args.clip_weights} is not a file")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.one:
        name, _, backbone = args.one.partition("/")
        configuration_figures(name, backbone, args)
        return
    print(machine_line(), flush=True)

    failed = []
    for name in [p for p in args.presets.split(",") if p]:
        for backbone in backbones:
            if subprocess.run(child_command(name, backbone, args), check=False).returncode:
                failed.append(f"{name}/{backbone}")
    if failed:
        print(f"part 1 failed for {', '.join(failed)} (see above)")

    if args.skip_offline:
        sys.exit(1 if failed else 0)
    with tempfile.TemporaryDirectory() as tmp:
        if args.policy is not None:
            if args.data is None:
                parser.error("--policy needs --data (the converted dataset it was trained on)")
            offline_figures(args.policy, args.data)
        elif not args.rlbench.exists():
            print(f"offline DDPM vs DDIM skipped: the real RLBench sample {args.rlbench} is absent")
        else:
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
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
