"""A small robot and task for the integration tests: a point on a line, pushed left, not at
all, or right each cycle, paying its distance from 0; leaving [-1, 1] is a failure."""

from __future__ import annotations

import random
from typing import Any, Dict, Optional, Sequence, Tuple


def walker_spec(episodes_per_phase: int = 1000, max_steps: int = 20) -> Dict[str, Any]:
    return {
        "name": "walker",
        "state_bounds": [{"low": -1.2, "high": 1.2}, {"low": -0.5, "high": 0.5}],
        "actions": [[-1.0], [0.0], [1.0]],
        "network": {"hidden": [6], "hidden_activation": "tanh", "output_activation": "sigmoid", "init_scale": 1.0},
        "gamma": 0.95,
        "rule": "q-batch",
        "loops": 1,
        "epochs": 10,
        "episodes_per_phase": episodes_per_phase,
        "hints": [],
        "exploration": {"epsilon": 0.2, "hold_cycles": 1},
        "fit_start": "fresh",
        "target_range": {"low": 0.005, "high": 0.995},
        "max_steps": max_steps,
    }


class Walker:
    """The robot; ``baseline`` offers a hand-coded controller (push toward 0)."""

    def __init__(self, baseline: bool = False) -> None:
        self.x = 0.0
        self.v = 0.0
        self.rng = random.Random(0)
        if baseline:
            self.baseline_action = self._baseline  # type: ignore[method-assign]

    def reset(self, seed: int) -> None:
        self.rng = random.Random(seed)
        self.x = self.rng.uniform(-0.8, 0.8)
        self.v = 0.0

    def observe(self) -> Sequence[float]:
        return [self.x, self.v]

    def act(self, action: int) -> Tuple[float, bool]:
        self.v = max(-0.5, min(0.5, 0.8 * self.v + 0.05 * (action - 1)))
        self.x += self.v
        if abs(self.x) > 1.0:
            return 1.0, True
        return 0.01 * abs(self.x), False

    def success(self) -> Optional[bool]:
        return abs(self.x) < 0.2

    def _baseline(self) -> int:
        return 0 if self.x + 2 * self.v > 0 else 2

    def trace_row(self) -> Sequence[float]:
        return [self.x, 0.0, 0.0, 0.0, 0.0, 0.0]
