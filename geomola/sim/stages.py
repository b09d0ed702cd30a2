"""gym-aloha's reward stages (0-4, 4 = success) and the figures both the recorder and rollouts report."""

from __future__ import annotations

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
