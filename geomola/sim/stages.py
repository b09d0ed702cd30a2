"""gym-aloha's reward stages (0-4, 4 = success) and the figures both the recorder and rollouts report."""

from __future__ import annotations

import math
from collections.abc import Iterable

SUCCESS_REWARD = 4
STAGES = tuple(range(SUCCESS_REWARD + 1))


def success_rate(best_rewards: Iterable[int]) -> float:
    """Fraction of episodes whose best reward reached SUCCESS_REWARD (0 for no episodes)."""
    best = list(best_rewards)
    return sum(r >= SUCCESS_REWARD for r in best) / max(1, len(best))


def stage_counts(best_rewards: Iterable[int]) -> dict[int, int]:
    """Episodes per best reward stage 0-4."""
    best = list(best_rewards)
    return {k: sum(r == k for r in best) for k in STAGES}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (low, high) of a success fraction; z = 1.96 gives 95 %. (0, 1) for n = 0.

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n successes,
    which matters for the few-dozen-episode rollouts reported here."""
    if n <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: successes {successes} outside 0..{n}")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)
