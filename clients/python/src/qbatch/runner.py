"""The robot runner: what ``robot-agent run`` is to a Rust robot, for a Python one.

You implement :class:`Robot` (``reset``, ``observe``, ``act``; optionally ``success``,
``baseline_action`` and ``trace_row``) and call :func:`run` (or :class:`Runner`). The runner
joins the run (reads its task spec), learns its slot and the run's deployment, and then loops:

1. at the start of each episode, never during one, it plans the episode from the deployment
   and its own episode counter (:func:`qbatch.deployment.plan`: ``assign(deployment, slot,
   k)``, with ``k`` the lines of ``recorded.log``, so the sequence continues after a restart);
2. it waits until it holds a verified document of the assigned version (running nothing else
   meanwhile);
3. it runs the episode at the robot's cycle: each cycle observes, decides on the first cycle of
   every ``decision_cycles`` (greedy for ``evaluate``, held ε-greedy for ``explore``, the
   robot's own controller for ``baseline``), holds the action in between, calls ``act``;
4. it writes the episode to the durable outbox (fsynced) and appends its id to
   ``recorded.log``; the uplink thread sends it and deletes it once the server acknowledged it.

Background threads follow the deployment and the policies (:mod:`qbatch.sources`) and run the
uplink (:mod:`qbatch.uplink`). Nothing in the control loop waits for the network.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Protocol, Sequence, Tuple, Union, runtime_checkable

import numpy as np

from .client import Client
from .deployment import BASELINE_RUNS, EXPLORE, NEWEST, Plan, plan
from .episode import Episode, f32, f32_row
from .errors import ApiError, QbatchError, Unreachable, UntrustedCertificate
from .outbox import Outbox, append_recorded, episodes_recorded
from .policy import Explorer, GreedyPolicy, HeldDecision, TaskShape
from .retry import RetryPolicy
from .sources import DeploymentSource, PolicySource, Signal, VerifiedPolicy
from .stats import Stats
from .uplink import LiveSender, Uplink, UplinkContext

log = logging.getLogger("qbatch.runner")


@runtime_checkable
class Robot(Protocol):
    """What the runner needs from a robot.

    - ``reset(seed)``: bring the robot to a start situation (a real robot may ignore the seed);
      called once per episode before its first observation.
    - ``observe()``: the state now, ``state_dim`` numbers as the task defines them.
    - ``act(action)``: run action ``action`` (an index into the spec's action set) for one
      cycle; return ``(cost, terminal)``: the cycle's cost and whether the new state is a goal
      or failure state. It must not block longer than a cycle.

    Optional methods, used when present:

    - ``success() -> bool | None``: whether the episode reached its goal, after it ended.
    - ``baseline_action() -> int | None``: the robot's own controller's action for the decision
      starting now (called after ``observe``, on the first cycle of each decision); having this
      method offers the run a baseline (the runner tells the server so; without it the run
      judges its first version alone and the robot's baseline episodes explore instead).
      ``None`` or an index outside the set is replaced by a random action with a warning.
    - ``trace_row() -> Sequence[float] | None``: a display row for the dashboard (1 to 16
      numbers, the same width every time).
    """

    def reset(self, seed: int) -> None: ...

    def observe(self) -> Sequence[float]: ...

    def act(self, action: int) -> Tuple[float, bool]: ...


@dataclass
class RunnerConfig:
    """The runner's settings (those of ``robot-agent run``).

    ``period``: seconds per control cycle (the paper's 0.033), or ``None`` to run as fast as
    the robot allows (a simulator). With a period, an overrun cycle is followed by the next
    tick on the grid, not a burst of catch-up cycles; skipped ticks are counted.
    ``episodes_per_version``: wait for a newer policy after this many episodes since the
    newest version held changed (``None``: the run's ``episodes_per_phase``; 0 never waits,
    what a real robot on a schedule usually wants). ``version``: a local pin, run greedily as
    ``evaluate``, ignoring the deployment. ``transport``: ``auto`` (the WebSocket, falling back
    to HTTP uploads for a minute when the server does not offer it), ``ws`` or ``http``.
    ``stream``: ``live`` (each cycle over the WebSocket as recorded) or ``episodes``.
    ``ca_cert``: CA certificates (PEM) trusted for an ``https://`` server besides the
    platform's roots, over HTTPS and WSS alike.
    """

    server: str
    run_id: str
    token: str
    data_dir: Union[str, Path]
    name: Optional[str] = None
    period: Optional[float] = None
    episodes: Optional[int] = None
    duration: Optional[float] = None
    version: Optional[int] = None
    poll_interval: float = 1.0
    episodes_per_version: Optional[int] = None
    transport: str = "auto"
    stream: str = "live"
    drain_timeout: float = 10.0
    seed: Optional[int] = None
    ca_cert: Optional[Union[str, Path]] = None

    def validate(self) -> None:
        if self.period is not None and not (self.period > 0 and math.isfinite(self.period)):
            raise ValueError(f"period: must be a positive number of seconds or None, got {self.period}")
        if self.episodes is not None and self.episodes < 0:
            raise ValueError(f"episodes: must be at least 0, got {self.episodes}")
        if self.duration is not None and not self.duration >= 0:
            raise ValueError(f"duration: must be at least 0 seconds, got {self.duration}")
        if not self.poll_interval > 0:
            raise ValueError(f"poll_interval: must be above 0 seconds, got {self.poll_interval}")
        if self.episodes_per_version is not None and self.episodes_per_version < 0:
            raise ValueError(f"episodes_per_version: must be at least 0, got {self.episodes_per_version}")
        if self.transport not in ("auto", "ws", "http"):
            raise ValueError(f"transport: must be auto, ws or http, got {self.transport!r}")
        if self.stream not in ("live", "episodes"):
            raise ValueError(f"stream: must be live or episodes, got {self.stream!r}")
        if not self.drain_timeout >= 0:
            raise ValueError(f"drain_timeout: must be at least 0 seconds, got {self.drain_timeout}")
        if self.name is not None and not (1 <= len(self.name) <= 64 and self.name.isprintable()):
            raise ValueError("name: must be 1 to 64 printable characters")


class Pacer:
    """Control cycles on a fixed grid of ``period`` seconds (``None``: unpaced)."""

    def __init__(self, period: Optional[float]) -> None:
        self.period = period
        self._next = 0.0

    def restart(self) -> None:
        self._next = time.monotonic()

    def next_cycle(self) -> int:
        """Waits for the next tick; returns how many ticks were skipped after an overrun."""
        if self.period is None:
            return 0
        now = time.monotonic()
        if now < self._next:
            time.sleep(self._next - now)
            missed = 0
        else:
            missed = int((now - self._next) / self.period)
        # The next tick is the first grid point after this one is served.
        self._next += (missed + 1) * self.period
        return missed


def _agent_name(data_dir: Path, name: Optional[str]) -> str:
    if name:
        return name
    path = data_dir / "agent-name"
    try:
        kept = path.read_text().strip()
        if kept:
            return kept
    except FileNotFoundError:
        pass
    generated = f"robot-{uuid.uuid4().hex[:12]}"
    path.write_text(generated)
    return generated


def _prepare_data_dir(path: Path) -> None:
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-check"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise QbatchError(
            f"cannot use {path} as the runner's data directory ({e}): pass a directory this "
            "user can write (it is created when missing)"
        ) from None


class Runner:
    """One robot on one run. :meth:`run` returns the statistics; :meth:`stop` (from another
    thread or a signal handler) ends it cleanly: the running episode ends, the backlog is sent
    (at most ``drain_timeout`` seconds)."""

    def __init__(self, robot: Robot, config: RunnerConfig) -> None:
        config.validate()
        for method in ("reset", "observe", "act"):
            if not callable(getattr(robot, method, None)):
                raise TypeError(f"the robot has no {method}() method (see qbatch.runner.Robot)")
        self.robot = robot
        #: Whether the robot offers a baseline (a ``baseline_action`` method): told to the
        #: server in ``hello`` and with every assignment poll.
        self.has_baseline = callable(getattr(robot, "baseline_action", None))
        self.config = config
        self.data_dir = Path(config.data_dir)
        self.stats = Stats()
        self._stop = threading.Event()
        self.spec: Optional[Dict[str, Any]] = None
        self.agent = ""

    def stop(self) -> None:
        self._stop.set()

    # -- the lifecycle -----------------------------------------------------------------

    def run(self) -> Dict[str, Any]:
        c = self.config
        started = time.monotonic()
        _prepare_data_dir(self.data_dir)
        self.agent = _agent_name(self.data_dir, c.name)
        outbox = Outbox(self.data_dir)
        self.stats.add("episodes_recovered", outbox.recovered)
        log.info("outbox open: %d pending, %d half-written removed", outbox.recovered, outbox.removed_partial)
        # Background requests are tried once: the next poll (or the uplink's backoff) retries.
        once = RetryPolicy.never()

        def client() -> Client:
            return Client(c.server, c.token, retry=once, ca_cert=c.ca_cert)

        join_client = client()
        spec = self._join(join_client)
        if spec is None:
            return self.stats.report(agent=self.agent, run_id=c.run_id, outbox_pending=len(outbox))
        self.spec = spec
        task = TaskShape.of(spec)
        per_version = 0 if c.version is not None else (
            c.episodes_per_version if c.episodes_per_version is not None else int(spec.get("episodes_per_phase", 0))
        )
        changed = Signal()
        recorded = Signal()
        background = threading.Event()
        deployments = DeploymentSource(client(), c.run_id, self.agent, c.poll_interval, changed, self.has_baseline)
        policies = PolicySource(
            client(), c.run_id, spec, deployments, c.poll_interval, self.stats, changed, c.version
        )
        deployments.on_change = policies.deployment_changed
        if c.version is None:
            deployments.ask()
        live = LiveSender() if c.stream == "live" and c.transport != "http" else None
        ctx = UplinkContext(
            run_id=c.run_id,
            agent=self.agent,
            has_baseline=self.has_baseline,
            outbox=outbox,
            stats=self.stats,
            recorded=recorded,
            announce=policies.announce if c.version is None else (lambda v, h: None),
            deployment=deployments.offer if c.version is None else (lambda k: None),
            begun_live=set(),
            begun_lock=threading.Lock(),
        )
        uplink = Uplink(client(), ctx, c.transport, live, c.seed)
        # The uplink stops only after the drain, the other threads with the recording.
        uplink_stop = threading.Event()
        threads = [
            threading.Thread(target=policies.run, args=(background,), name="qbatch-policies", daemon=True),
            threading.Thread(target=uplink.run, args=(uplink_stop,), name="qbatch-uplink", daemon=True),
        ]
        if c.version is None:
            threads.append(threading.Thread(target=deployments.run, args=(background,), name="qbatch-deployment", daemon=True))
        for t in threads:
            t.start()
        first_episode = episodes_recorded(self.data_dir)
        log.info("joined run %s as %s (task %s, episode counter %d)", c.run_id, self.agent, task.name, first_episode)
        try:
            self._record(task, policies, deployments, outbox, recorded, live, uplink, per_version, first_episode, started)
        finally:
            drain_until = time.monotonic() + c.drain_timeout
            while uplink.error is None and time.monotonic() < drain_until and len(outbox) > 0:
                time.sleep(0.05)
            uplink_stop.set()
            background.set()
            for t in threads:
                t.join(timeout=15)
        if isinstance(uplink.error, UntrustedCertificate):
            raise uplink.error
        if uplink.error is not None:
            raise QbatchError(f"the uplink stopped: {uplink.error}") from uplink.error
        return self.stats.report(agent=self.agent, run_id=c.run_id, outbox_pending=len(outbox))

    def _join(self, client: Client) -> Optional[Dict[str, Any]]:
        """The run's spec, retried while the server is unreachable or busy."""
        backoff = RetryPolicy(first=0.2, longest=5.0, attempts=None).delays()
        while not self._stop.is_set():
            try:
                return dict(client.get_run(self.config.run_id)["spec"])
            except ApiError as e:
                if not e.transient:
                    raise
                wait = backoff.wait(e.retry_after)
            except Unreachable:
                wait = backoff.wait()
            log.warning("the server is not reachable yet; retry in %.1f s", wait)
            self._stop.wait(wait)
        return None

    # -- the recording loop ------------------------------------------------------------

    def _record(
        self,
        task: TaskShape,
        policies: PolicySource,
        deployments: DeploymentSource,
        outbox: Outbox,
        recorded: Signal,
        live: Optional[LiveSender],
        uplink: Uplink,
        per_version: int,
        first_episode: int,
        started: float,
    ) -> None:
        c = self.config
        rng = np.random.default_rng(c.seed)
        pacer = Pacer(c.period)
        has_baseline = self.has_baseline
        deadline = started + c.duration if c.duration is not None else None
        newest_seen: Optional[int] = None
        with_this_version = 0
        recorded_here = 0
        counter = first_episode
        last_plan: Optional[Tuple[Optional[int], str]] = None
        warned_no_baseline = False
        seen = policies.changed.generation
        while True:
            if (
                self._stop.is_set()
                or (deadline is not None and time.monotonic() >= deadline)
                or uplink.error is not None
                or (c.episodes is not None and recorded_here >= c.episodes)
            ):
                return
            held = policies.snapshot()
            known = deployments.known
            newest = max(held) if held else None
            if newest != newest_seen:
                newest_seen, with_this_version = newest, 0
            p = plan(c.version, known, counter, has_baseline)
            chosen: Optional[VerifiedPolicy] = None
            ready = True
            if p.runs == NEWEST:
                chosen = held[newest] if newest is not None else None
            elif p.runs == BASELINE_RUNS:
                chosen = None
            else:
                chosen = held.get(p.version)  # type: ignore[arg-type]
                ready = chosen is not None
            if not ready or (per_version and with_this_version >= per_version):
                # An assigned version not verified yet, or the pacing: wait, run nothing else.
                timeout = 0.25
                if deadline is not None:
                    timeout = max(0.0, min(timeout, deadline - time.monotonic()))
                seen = policies.changed.wait(seen, timeout)
                continue
            if p.baseline_unavailable and not warned_no_baseline:
                log.warning("this robot has no baseline controller: its baseline episodes explore with the newest version instead")
                warned_no_baseline = True
            now_plan = (chosen.document.version if chosen else None, p.role)
            if now_plan != last_plan:
                log.info("assignment in use: version %s, role %s, purpose %s", now_plan[0], p.role, p.purpose)
                last_plan = now_plan
            episode = self.run_episode(task, p, chosen.policy if chosen else None, rng, pacer, live)
            outbox.put(episode)
            append_recorded(self.data_dir, episode.id)
            self.stats.add("episodes_recorded")
            self.stats.role_recorded(p.role)
            recorded_here += 1
            counter += 1
            with_this_version += 1
            recorded.notify()

    def run_episode(
        self,
        task: TaskShape,
        p: Plan,
        policy: Optional[GreedyPolicy],
        rng: np.random.Generator,
        pacer: Pacer,
        live: Optional[LiveSender],
    ) -> Episode:
        """One episode from a fresh start until a terminal state or the spec's step limit."""
        robot = self.robot
        count = task.actions.shape[0]
        exploring = p.purpose == EXPLORE
        explorer = Explorer(
            task.epsilon if exploring else 0.0,
            task.hold_cycles,
            task.ensemble_exploration if exploring else None,
        )
        held = HeldDecision(task.decision_cycles)
        baseline = p.runs == BASELINE_RUNS
        episode = Episode(
            policy_version=policy.version if policy is not None else None,
            purpose=p.purpose,
        )
        robot.reset(int(rng.integers(0, 2**63)))
        pacer.restart()
        if live is not None:
            live.begin(episode.id, episode.policy_version, episode.purpose)
        trace = []
        trace_row = getattr(robot, "trace_row", None)

        def observe() -> list:
            state = f32_row(list(robot.observe()), "observe()")
            if len(state) != task.state_dim:
                raise ValueError(
                    f"observe() gave {len(state)} values; the run's task {task.name} has state size {task.state_dim}"
                )
            return state

        def decide(state: list) -> int:
            if policy is not None:
                return explorer.decide(policy, state, rng)
            if baseline:
                answer = robot.baseline_action()  # type: ignore[attr-defined]
                if isinstance(answer, (int, np.integer)) and not isinstance(answer, bool) and 0 <= answer < count:
                    return int(answer)
                log.warning("the robot's baseline gave no valid action (%r of %d); a random one is used", answer, count)
            return int(rng.integers(count))

        for _ in range(task.max_steps):
            self.stats.add("missed_ticks", pacer.next_cycle())
            state = observe()
            action = held.action(lambda: decide(state))
            if callable(trace_row):
                row = trace_row()
                if row is not None:
                    trace.append(f32_row(list(row), "trace_row()"))
            outcome = robot.act(action)
            try:
                cost, terminal = outcome
            except (TypeError, ValueError):
                raise TypeError(f"act() must return (cost, terminal), got {outcome!r}") from None
            cost = f32(cost, "the cost act() returned")
            episode.states.append(state)
            episode.actions.append(action)
            episode.costs.append(cost)
            self.stats.add("cycles")
            if live is not None:
                live.step(episode.id, state, action, cost)
            if terminal:
                episode.terminal = True
                break
        episode.states.append(observe())
        if callable(trace_row):
            row = trace_row()
            if row is not None:
                trace.append(f32_row(list(row), "trace_row()"))
        if trace and len(trace) == len(episode.states):
            episode.trace = trace
        success = getattr(robot, "success", None)
        if callable(success):
            s = success()
            episode.success = None if s is None else bool(s)
        return episode


def run(robot: Robot, config: Optional[RunnerConfig] = None, **settings: Any) -> Dict[str, Any]:
    """Runs ``robot`` until ``episodes``, ``duration`` or Ctrl-C / SIGTERM (in the main thread),
    then sends the backlog and returns the statistics. Settings are :class:`RunnerConfig`'s,
    given as ``config`` or as keywords (``server``, ``run_id``, ``token``, ``data_dir``, ...);
    ``QBATCH_SERVER``, ``QBATCH_RUN``, ``QBATCH_AGENT_TOKEN``, ``QBATCH_DATA_DIR`` and
    ``QBATCH_CA_CERT`` fill the ones not given."""
    if config is None:
        env = {
            "server": "QBATCH_SERVER",
            "run_id": "QBATCH_RUN",
            "token": "QBATCH_AGENT_TOKEN",
            "data_dir": "QBATCH_DATA_DIR",
        }
        for key, var in env.items():
            if key not in settings and os.environ.get(var):
                settings[key] = os.environ[var]
        if "ca_cert" not in settings and os.environ.get("QBATCH_CA_CERT"):
            settings["ca_cert"] = os.environ["QBATCH_CA_CERT"]
        missing = [k for k in env if k not in settings]
        if missing:
            raise ValueError(
                "missing settings: " + ", ".join(f"{k} (or {env[k]})" for k in missing)
            )
        config = RunnerConfig(**settings)
    runner = Runner(robot, config)
    import signal

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: runner.stop())
    try:
        return runner.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
