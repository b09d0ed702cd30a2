"""`select_action(observation)`: a keypose policy behind the per-step interface of gymnasium loops.

LeRobot-style evaluation loops call `policy.reset()` at an episode's start and
`policy.select_action(obs)` every control step. A GeoMoLa policy predicts the next keypose (or a
trajectory to it) from one observation; this adapter calls `act` when its queue of control-step
targets is empty and plans the queue exactly as `geomola rollout` does (`plan_targets`: speed
limits, gripper at the reached pose, a minimum hold), so a gymnasium loop and the built-in
rollout execute a prediction the same way (without the rollout's extra settling wait).
"""

from __future__ import annotations

from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from geomola.sim.rollout import (
    ClosedLoopPolicy,
    Execution,
    as_targets,
    load_policy,
    plan_targets,
)


class SelectActionPolicy:
    """Wraps anything with `act(observation)` (a `geomola.Policy`, a scripted or foreign policy)."""

    def __init__(self, policy: ClosedLoopPolicy, execution: Execution | None = None, instruction: str | None = None):
        self.policy = policy
        self.execution = execution or Execution()
        self.instruction = instruction
        self.calls = 0
        self._queue: deque[np.ndarray] = deque()
        self._current: np.ndarray | None = None

    @classmethod
    def load(cls, run_dir: str | Path, device: str | None = "cpu", **kwargs: Any) -> SelectActionPolicy:
        """The adapter around the policy of a `geomola train-policy` run folder."""
        return cls(load_policy(run_dir, device=device), **kwargs)

    def reset(self) -> None:
        """Forget the queue and the policy's keypose history (call at every episode start)."""
        self._queue.clear()
        self._current = None
        self.calls = 0
        if hasattr(self.policy, "reset"):
            self.policy.reset()

    def select_action(self, observation: dict[str, Any], instruction: str | None = None) -> np.ndarray:
        """The (n_arms, 8) target of this control step; a new prediction when the last one is executed."""
        if not self._queue:
            obs = dict(observation)
            obs.setdefault("instruction", instruction or self.instruction or "")
            state = np.asarray(obs["ee_state"], np.float64)
            current = state if self._current is None else self._current
            predicted = self.execution.commands(as_targets(self.policy.act(obs), n_arms=state.shape[0]))
            self.calls += 1
            self._queue.extend(plan_targets(current, predicted, self.execution))
        self._current = self._queue.popleft()
        return self._current.astype(np.float32)
