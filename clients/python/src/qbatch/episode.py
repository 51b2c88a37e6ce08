"""One recorded episode, in the upload shape of ``POST /api/runs/{id}/episodes``.

``states`` are s_0 .. s_T, ``actions`` a_0 .. a_{T-1}, ``costs`` c_1 .. c_T (``costs[j]`` is paid
for the transition from ``s_j`` with ``a_j``), one transition per control cycle. Numbers are
stored as the f32 the wire means, so what the outbox keeps, what an HTTP upload sends and what
the WebSocket streams are the same values (and the server's digest of a resend is the same).
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field
from typing import Any, List, Mapping, Optional, Sequence

import numpy as np

from .deployment import PURPOSES


def f32(value: float, what: str) -> float:
    """``value`` rounded to f32; refused unless finite as an f32 (the wire's rule)."""
    try:
        v = float(np.float32(value))
    except (TypeError, ValueError):
        raise ValueError(f"{what}: must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{what}: must be a finite number (as an f32), got {value!r}")
    return v


def f32_row(values: Sequence[float], what: str) -> List[float]:
    return [f32(v, f"{what}[{i}]") for i, v in enumerate(values)]


@dataclass
class Episode:
    """A recorded episode; ``id`` (a UUID) is chosen when recording starts and is the
    idempotency key of every upload of it."""

    id: str = field(default_factory=lambda: str(uuid.uuid4()))
    states: List[List[float]] = field(default_factory=list)
    actions: List[int] = field(default_factory=list)
    costs: List[float] = field(default_factory=list)
    terminal: bool = False
    policy_version: Optional[int] = None
    success: Optional[bool] = None
    trace: Optional[List[List[float]]] = None
    purpose: str = "explore"

    @property
    def steps(self) -> int:
        return len(self.actions)

    def to_json(self) -> dict:
        """The upload shape (``purpose`` left out for ``explore``, as the Rust agent does)."""
        out: dict = {
            "id": self.id,
            "states": self.states,
            "actions": self.actions,
            "costs": self.costs,
            "terminal": self.terminal,
            "policy_version": self.policy_version,
            "success": self.success,
            "trace": self.trace,
        }
        if self.purpose != "explore":
            out["purpose"] = self.purpose
        return out

    @classmethod
    def from_json(cls, raw: Mapping[str, Any]) -> "Episode":
        """An episode from its upload shape (an outbox file); bad content raises ``ValueError``."""
        try:
            purpose = raw.get("purpose", "explore")
            if purpose not in PURPOSES:
                raise ValueError(f"purpose: unknown {purpose!r}")
            episode = cls(
                id=str(uuid.UUID(str(raw["id"]))),
                states=[f32_row(s, f"states[{i}]") for i, s in enumerate(raw["states"])],
                actions=[int(a) for a in raw["actions"]],
                costs=[f32(c, f"costs[{i}]") for i, c in enumerate(raw["costs"])],
                terminal=bool(raw["terminal"]),
                policy_version=None if raw.get("policy_version") is None else int(raw["policy_version"]),
                success=None if raw.get("success") is None else bool(raw["success"]),
                trace=None
                if raw.get("trace") is None
                else [f32_row(r, f"trace[{i}]") for i, r in enumerate(raw["trace"])],
                purpose=purpose,
            )
        except KeyError as e:
            raise ValueError(f"an episode needs the field {e.args[0]!r}") from None
        except TypeError as e:
            raise ValueError(f"not an episode: {e}") from None
        if len(episode.states) != len(episode.actions) + 1 or len(episode.costs) != len(episode.actions):
            raise ValueError(
                f"episode {episode.id}: states must be one longer than actions and costs "
                f"({len(episode.states)} states, {len(episode.actions)} actions, {len(episode.costs)} costs)"
            )
        return episode
