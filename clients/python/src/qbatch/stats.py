"""The runner's counters, shared by its threads; :meth:`Stats.report` is what ``run`` returns."""

from __future__ import annotations

import threading
from collections import Counter
from typing import Any, Dict, List


class Stats:
    """Counters of one runner (thread-safe)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.episodes_recorded = 0
        self.episodes_acknowledged = 0
        self.episodes_rejected = 0
        self.episodes_recovered = 0
        self.policies_refused = 0
        self.refusals: List[str] = []
        self.http_uploads = 0
        self.ws_sessions = 0
        self.live_steps = 0
        self.cycles = 0
        self.missed_ticks = 0
        self.episodes_by_role: Counter = Counter()

    def add(self, name: str, n: int = 1) -> None:
        with self._lock:
            setattr(self, name, getattr(self, name) + n)

    def role_recorded(self, role: str) -> None:
        with self._lock:
            self.episodes_by_role[role] += 1

    def policy_refused(self, reason: str) -> None:
        with self._lock:
            self.policies_refused += 1
            self.refusals = (self.refusals + [reason])[-10:]

    def report(self, **extra: Any) -> Dict[str, Any]:
        with self._lock:
            out: Dict[str, Any] = {
                "episodes_recorded": self.episodes_recorded,
                "episodes_acknowledged": self.episodes_acknowledged,
                "episodes_rejected": self.episodes_rejected,
                "episodes_recovered": self.episodes_recovered,
                "policies_refused": self.policies_refused,
                "last_refusals": list(self.refusals),
                "http_uploads": self.http_uploads,
                "ws_sessions": self.ws_sessions,
                "live_steps": self.live_steps,
                "cycles": self.cycles,
                "missed_ticks": self.missed_ticks,
                "episodes_by_role": dict(self.episodes_by_role),
            }
        out.update(extra)
        return out
