"""Which version each episode runs: the run's deployment, :func:`assign` and the agent's plan.

:func:`assign` is ``qbatch_core::wire::assign`` (``docs/deployment.md``, "Assignments"): a pure
function of the run's :class:`Deployment`, the agent's slot and the agent's own episode counter,
computed with the same float64 operations, so the same inputs give the same assignment as on
the server and in the Rust agent. :func:`plan` is the Rust agent's ``assignment::plan``: the local
pin, the deployment, or (without one) exploring the newest version.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional

#: (√5 − 1) / 2, the additive golden-ratio step.
_STEP = 0.6180339887498949
#: √2 − 1, the offset per slot.
_OFFSET = math.sqrt(2.0) - 1.0

EXPLORE, EVALUATE, BASELINE = "explore", "evaluate", "baseline"
PURPOSES = (EXPLORE, EVALUATE, BASELINE)


@dataclass(frozen=True)
class DeploymentConfig:
    """A run's deployment settings (``"deployment"`` of ``POST /api/runs``)."""

    serving: str = "champion"
    challenger_share: float = 1.0 / 3.0
    explore_share: float = 1.0 / 3.0
    baseline_share: float = 0.1
    min_episodes: int = 20
    retire_episodes: int = 6
    max_episodes: int = 100
    confidence: float = 0.95

    @classmethod
    def from_json(cls, raw: Optional[Mapping[str, Any]]) -> "DeploymentConfig":
        raw = raw or {}
        d = cls()
        return cls(
            serving=str(raw.get("serving", d.serving)),
            challenger_share=float(raw.get("challenger_share", d.challenger_share)),
            explore_share=float(raw.get("explore_share", d.explore_share)),
            baseline_share=float(raw.get("baseline_share", d.baseline_share)),
            min_episodes=int(raw.get("min_episodes", d.min_episodes)),
            retire_episodes=int(raw.get("retire_episodes", d.retire_episodes)),
            max_episodes=int(raw.get("max_episodes", d.max_episodes)),
            confidence=float(raw.get("confidence", d.confidence)),
        )


def _version(raw: Mapping[str, Any], key: str) -> Optional[int]:
    v = raw.get(key)
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise ValueError(f"deployment.{key}: must be a version number or null, got {v!r}")
    return v


@dataclass(frozen=True)
class Deployment:
    """A run's deployment now: champion, challenger on trial, pin, newest version, settings;
    ``revision`` (the run's deployment events so far) orders two answers in time."""

    revision: int = 0
    champion: Optional[int] = None
    challenger: Optional[int] = None
    pinned: Optional[int] = None
    newest: Optional[int] = None
    config: DeploymentConfig = field(default_factory=DeploymentConfig)

    @classmethod
    def from_json(cls, raw: Mapping[str, Any]) -> "Deployment":
        if not isinstance(raw, Mapping):
            raise ValueError("a deployment must be a JSON object")
        return cls(
            revision=int(raw.get("revision", 0)),
            champion=_version(raw, "champion"),
            challenger=_version(raw, "challenger"),
            pinned=_version(raw, "pinned"),
            newest=_version(raw, "newest"),
            config=DeploymentConfig.from_json(raw.get("config")),
        )

    def is_not_older_than(self, other: "Deployment") -> bool:
        """Whether this deployment is at least as recent as ``other`` (a poll answered before
        a change can arrive after the change's push: keep the later)."""
        key = lambda d: (d.revision, -1 if d.newest is None else d.newest)  # noqa: E731
        return key(self) >= key(other)

    def versions(self) -> set:
        """The versions it names (champion, challenger, pin, newest)."""
        return {v for v in (self.champion, self.challenger, self.pinned, self.newest) if v is not None}


@dataclass(frozen=True)
class Assignment:
    """What one episode runs: a version (``None`` for the baseline, or before any) and why."""

    version: Optional[int]
    purpose: str
    role: str

    def to_json(self) -> dict:
        return {"version": self.version, "purpose": self.purpose, "role": self.role}

    def for_robot(self, d: "Deployment", has_baseline: bool) -> "Assignment":
        """This assignment on a robot with or without a baseline controller: a baseline
        episode that a robot without one cannot run explores with the newest version."""
        if self.purpose == BASELINE and not has_baseline:
            return Assignment(d.newest, EXPLORE, "explore")
        return self


def draw(slot: int, episode: int) -> float:
    """The point of [0, 1) of the agent's ``episode``: the golden-ratio sequence from an
    offset of √2 − 1 per slot (the counter reduced first, so large ones keep precision)."""
    e = float(episode % 1_000_000_007)
    x = e * _STEP + float(slot) * _OFFSET
    return x - math.trunc(x)


def assign(d: Deployment, slot: int, episode: int) -> Assignment:
    """The assignment of episode ``episode`` (the agent's counter from 0) of the agent in
    ``slot``: newest serving explores with the newest version; a pin runs it greedily;
    otherwise the role whose share holds :func:`draw`: challenger (the champion without a
    trial), exploration, baseline, or champion (before the first champion: the baseline, or
    without a baseline share the challenger on trial, else exploration)."""
    c = d.config
    if c.serving == "newest":
        return Assignment(d.newest, EXPLORE, "explore")
    if d.pinned is not None:
        return Assignment(d.pinned, EVALUATE, "pinned")
    u = draw(slot, episode)

    def champion() -> Assignment:
        if d.champion is not None:
            return Assignment(d.champion, EVALUATE, "champion")
        if c.baseline_share > 0.0:
            return Assignment(None, BASELINE, "baseline")
        if d.challenger is not None:
            return Assignment(d.challenger, EVALUATE, "challenger")
        return Assignment(d.newest, EXPLORE, "explore")

    if u < c.challenger_share:
        if d.challenger is not None:
            return Assignment(d.challenger, EVALUATE, "challenger")
        return champion()
    if u < c.challenger_share + c.explore_share:
        return Assignment(d.newest, EXPLORE, "explore")
    if u < c.challenger_share + c.explore_share + c.baseline_share:
        return Assignment(None, BASELINE, "baseline")
    return champion()


@dataclass(frozen=True)
class KnownDeployment:
    """The agent's slot and the run's deployment, as last heard from the server."""

    slot: int
    deployment: Deployment

    @classmethod
    def from_json(cls, raw: Mapping[str, Any]) -> "KnownDeployment":
        """From an assignment answer or a WebSocket ``deployment`` message."""
        slot = raw.get("slot")
        if isinstance(slot, bool) or not isinstance(slot, int) or slot < 0:
            raise ValueError(f"slot: must be a non-negative integer, got {slot!r}")
        return cls(slot, Deployment.from_json(raw.get("deployment") or {}))


#: What chooses an episode's actions in a :class:`Plan`.
NEWEST, VERSION, BASELINE_RUNS = "newest", "version", "baseline"


@dataclass(frozen=True)
class Plan:
    """One episode's plan: ``runs`` is ``"newest"`` (the newest verified version held, random
    actions before any), ``"version"`` (``version``, waited for until verified) or
    ``"baseline"`` (the robot's own controller); ``purpose`` and ``role`` are recorded."""

    runs: str
    version: Optional[int]
    purpose: str
    role: str
    baseline_unavailable: bool = False


def plan(
    local_pin: Optional[int],
    known: Optional[KnownDeployment],
    episode: int,
    has_baseline: bool,
) -> Plan:
    """The plan of episode ``episode`` (the agent's counter): a local pin runs it greedily; a
    known deployment runs :func:`assign`, a baseline episode of a robot without one exploring
    the newest version instead (:meth:`Assignment.for_robot`); without a deployment the agent
    explores the newest version."""
    if local_pin is not None:
        return Plan(VERSION, local_pin, EVALUATE, "pinned")
    if known is None:
        return Plan(NEWEST, None, EXPLORE, "explore")
    assigned = assign(known.deployment, known.slot, episode)
    a = assigned.for_robot(known.deployment, has_baseline)
    unavailable = a != assigned
    if a.purpose == BASELINE:
        return Plan(BASELINE_RUNS, None, BASELINE, a.role)
    if a.version is not None:
        return Plan(VERSION, a.version, a.purpose, a.role, baseline_unavailable=unavailable)
    # No version published yet: explore with whatever the agent holds (random actions).
    return Plan(NEWEST, None, EXPLORE, a.role, baseline_unavailable=unavailable)
