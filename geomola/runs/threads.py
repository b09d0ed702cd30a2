"""Torch's CPU threads on a shared machine: a default count that leaves busy CPUs to the other jobs, the one
function that applies a count, and a one-line description of what torch runs with (benchmarks print it).

On a loaded 2-core machine OpenMP's default wait (each idle thread spins ~300,000 rounds before it sleeps)
took CPU from the other jobs and made torch steps several times slower; the thread count and the wait
policy (OMP_WAIT_POLICY, read once when torch starts) decide that. No torch import at module level.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

WAIT_POLICY = "OMP_WAIT_POLICY"


def usable_cpus() -> int:
    """CPUs this process may run on: its affinity mask (taskset, cgroup cpusets), else the machine's count."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no affinity call on this platform
        return os.cpu_count() or 1


def load_average() -> tuple[float, float, float] | None:
    """The 1-, 5- and 15-minute load averages (runnable processes), or None where the system has none."""
    try:
        return os.getloadavg()
    except (AttributeError, OSError):
        return None


def _positive_env(name: str) -> int | None:
    """The positive integer in environment variable NAME, else None (unset, empty or malformed)."""
    try:
        value = int(os.environ.get(name, "").split(",")[0])
    except ValueError:
        return None
    return value if value > 0 else None


def default_threads(most: int | None = None) -> int:
    """The thread count a command uses without --threads.

    OMP_NUM_THREADS when the user set it; otherwise the CPUs this process may use, less the CPUs the
    1-minute load average shows busy (rounded), shared among the ranks torchrun started on this machine
    (LOCAL_WORLD_SIZE), at most `most` (a run's `max_threads`: models too small for a second thread to
    speed up); at least 1. A quiet 2-core machine gives 2, the same machine beside one busy job 1.
    """
    chosen = _positive_env("OMP_NUM_THREADS")
    if chosen is not None:
        return chosen
    cpus = usable_cpus()
    load = load_average()
    if load is not None:
        idle = (os.cpu_count() or cpus) - load[0]
        cpus = min(cpus, int(idle + 0.5))
    ranks = _positive_env("LOCAL_WORLD_SIZE") or 1
    share = cpus // ranks
    return max(1, share if most is None else min(share, most))


def wait_policy() -> str:
    """OpenMP's wait policy as this process's environment says: 'passive', 'active' or 'default' (spin, then sleep)."""
    return os.environ.get(WAIT_POLICY, "").strip().lower() or "default"


@dataclass(frozen=True)
class ThreadSetting:
    """What a process runs torch with: intra- and inter-op threads, the wait policy, the load it started beside."""

    threads: int
    interop_threads: int
    wait_policy: str
    cpus: int
    load: tuple[float, float, float] | None

    def describe(self) -> str:
        """One line: 'torch 2 threads (inter-op 2), OpenMP wait passive, load average 1.81 1.88 1.76 on 2 usable CPUs'."""
        load = "no load average" if self.load is None else "load average " + " ".join(f"{v:.2f}" for v in self.load)
        return (
            f"torch {self.threads} thread{'s' if self.threads != 1 else ''} (inter-op {self.interop_threads}), "
            f"OpenMP wait {self.wait_policy}, {load} on {self.cpus} usable CPUs"
        )


def current_setting() -> ThreadSetting:
    """The thread setting torch runs with now in this process (imports torch)."""
    import torch

    return ThreadSetting(
        threads=torch.get_num_threads(),
        interop_threads=torch.get_num_interop_threads(),
        wait_policy=wait_policy(),
        cpus=usable_cpus(),
        load=load_average(),
    )


def set_threads(threads: int | None = None, most: int | None = None) -> ThreadSetting:
    """Run torch on THREADS CPU threads in this process (None: `default_threads(most)`); returns the setting.

    Sets the intra-op threads, and the inter-op threads while torch still allows it (once, before any
    inter-op work). The wait policy is the environment's: `geomola.cli.options.prefer_passive_wait` sets
    it before torch starts.
    """
    n = default_threads(most) if threads is None else int(threads)
    if n < 1:
        raise ValueError(f"threads must be at least 1, got {n}")
    import torch

    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # already set in this process, or inter-op work has begun: torch keeps its pool
        pass
    return current_setting()
