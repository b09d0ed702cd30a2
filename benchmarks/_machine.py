"""What a benchmark ran under: torch's threads, OpenMP's wait policy and the load average, as one line
printed before its figures (and a dict for its JSON), so figures from a loaded machine are seen as such."""

from __future__ import annotations

from typing import Any

from geomola.runs.threads import current_setting


def machine_line() -> str:
    """E.g. 'machine: torch 2 threads (inter-op 2), OpenMP wait default, load average 1.81 1.88 1.76 on 2 usable CPUs'."""
    return "machine: " + current_setting().describe()


def machine_figures() -> dict[str, Any]:
    """The same as JSON-ready values (load average None where the system has none)."""
    s = current_setting()
    return {
        "threads": s.threads,
        "interop_threads": s.interop_threads,
        "omp_wait_policy": s.wait_policy,
        "usable_cpus": s.cpus,
        "load_average": None if s.load is None else list(s.load),
    }
