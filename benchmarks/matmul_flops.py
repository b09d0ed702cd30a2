"""FLOP helpers for the benchmarks: the device's achieved matmul rate and a step's FLOP count.

A training benchmark reports utilisation as `measure_step_flops(step) * steps_per_s /
measure_matmul_flops()`, both measured in the same run on the same device. The counter is torch's,
plus the formulas of the CPU flash-attention kernels it lacks (torch registers the CUDA ones only,
so on CPU every scaled_dot_product_attention counted zero).
Run `python benchmarks/matmul_flops.py` to print the matmul rate of this machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run as a script: the repository, for `benchmarks.`


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure_matmul_flops(
    n: int = 1024,
    dtype: torch.dtype = torch.float32,
    device: str | torch.device | None = None,
    min_time_s: float = 0.25,
) -> float:
    """Achieved FLOP/s of repeated n x n @ n x n matmuls (2 n^3 FLOPs each) on `device`."""
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    a = torch.randn(n, n, device=dev, dtype=dtype)
    b = torch.randn(n, n, device=dev, dtype=dtype)
    for _ in range(3):  # warm-up: kernels, caches, clocks
        a @ b
    _sync(dev)
    calls, start = 0, time.perf_counter()
    while True:
        for _ in range(4):
            a @ b
        calls += 4
        _sync(dev)
        elapsed = time.perf_counter() - start
        if elapsed >= min_time_s:
            return 2.0 * n**3 * calls / elapsed


def _cpu_attention(query: Any, key: Any, value: Any, *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
    return sdpa_flop_count(query, key, value)  # arguments arrive as shapes


def _cpu_attention_backward(grad: Any, query: Any, key: Any, value: Any, *args: Any, **kwargs: Any) -> int:
    return sdpa_backward_flop_count(grad, query, key, value)


def flop_counter() -> FlopCounterMode:
    """torch's FLOP counter (no display) that also counts CPU attention: the CPU flash kernel and its
    backward get the formulas torch gives the CUDA ones (two batched matmuls forward, five backward)."""
    aten = torch.ops.aten
    extra = {
        aten._scaled_dot_product_flash_attention_for_cpu: _cpu_attention,
        aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_attention_backward,
    }
    return FlopCounterMode(display=False, custom_mapping=extra)


def measure_step_flops(fn: Callable[[], Any]) -> float:
    """FLOPs of one call of `fn` (count forward and backward by calling both inside it)."""
    counter = flop_counter()
    with counter:
        fn()
    return float(counter.get_total_flops())


def main() -> None:
    """Print the matmul rate and a linear layer's counted vs. known FLOPs."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1024)
    parser.add_argument("--dtype", choices=["float32", "bfloat16", "float16"], default="float32")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: leave as is)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from benchmarks._machine import machine_line

    print(machine_line(), flush=True)
    dtype = getattr(torch, args.dtype)
    rate = measure_matmul_flops(args.n, dtype)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    print(f"matmul {args.n}x{args.n} {args.dtype} on {device}: {rate / 1e9:.1f} GFLOP/s")
    layer, x = torch.nn.Linear(512, 512), torch.randn(64, 512, requires_grad=True)
    counted = measure_step_flops(lambda: layer(x).sum().backward())
    print(
        f"Linear(512,512) fwd+bwd on batch 64: counted {counted / 1e6:.1f} MFLOP (known 3 x 2x64x512x512 = "
        f"{3 * 2 * 64 * 512 * 512 / 1e6:.1f} MFLOP)"
    )


if __name__ == "__main__":
    main()
