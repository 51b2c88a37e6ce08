"""Where the runner's policies and deployment come from, each followed by a background thread.

:class:`DeploymentSource` keeps the agent's slot and the run's deployment: pushed by the
WebSocket's ``deployment`` messages (:meth:`DeploymentSource.offer`) and polled with
``GET /api/runs/{id}/assignment`` every poll interval, so a lost push only delays a change; a
poll answered before a change never replaces the change's push (``revision`` orders them).

:class:`PolicySource` keeps the verified policies: the newest version (announced over the
WebSocket, and polled with ``If-None-Match``) and every version the deployment names (fetched
by number). Every document passes :func:`qbatch.policy.verify_policy` first; a refused one is
logged and counted, and the versions held stay in use. The runner picks a version only between
episodes. This is the Rust agent's ``policy_source.rs`` and ``deployment.rs``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, Mapping, Optional, Set, Tuple

from .client import Client
from .deployment import KnownDeployment
from .errors import ApiError, QbatchError
from .policy import GreedyPolicy, PolicyDocument, PolicyError, verify_policy
from .stats import Stats

log = logging.getLogger("qbatch.runner")


class Signal:
    """A change counter to wait on: :meth:`notify` wakes every :meth:`wait`."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.generation = 0

    def notify(self) -> None:
        with self._cond:
            self.generation += 1
            self._cond.notify_all()

    def wait(self, seen: int, timeout: float) -> int:
        """Waits until the generation differs from ``seen`` or ``timeout`` seconds pass."""
        with self._cond:
            self._cond.wait_for(lambda: self.generation != seen, timeout)
            return self.generation


class DeploymentSource:
    """The run's deployment and the agent's slot, pushed and polled."""

    def __init__(
        self,
        client: Client,
        run_id: str,
        agent: str,
        poll_interval: float,
        changed: Signal,
        has_baseline: bool,
    ) -> None:
        self.client = client
        self.run_id = run_id
        self.agent = agent
        #: Told to the server with every poll.
        self.has_baseline = has_baseline
        self.poll_interval = poll_interval
        self.changed = changed
        self._lock = threading.Lock()
        self._known: Optional[KnownDeployment] = None
        self._told_unsupported = False
        #: Called after every change (the policy source fetches the versions it names).
        self.on_change: Optional[Callable[[], None]] = None

    @property
    def known(self) -> Optional[KnownDeployment]:
        with self._lock:
            return self._known

    def offer(self, heard: KnownDeployment) -> None:
        """A deployment heard from the server: kept unless an answer already held is later."""
        with self._lock:
            k = self._known
            newer = k is None or heard.deployment.is_not_older_than(k.deployment)
            if not newer or k == heard:
                return
            self._known = heard
        self.changed.notify()
        if self.on_change is not None:
            self.on_change()

    def ask(self) -> None:
        """Asks the server once; failures are left to the next poll."""
        try:
            answer = self.client.assignment(self.run_id, self.agent, baseline=self.has_baseline)
        except ApiError as e:
            if e.denied:
                log.warning("the assignment was refused: %s", e)
            else:
                log.debug("the assignment poll failed: %s", e)
            return
        except QbatchError as e:
            log.debug("the assignment poll failed: %s", e)
            return
        if answer is None:
            if not self._told_unsupported:
                log.info("the server assigns no episodes (no assignment endpoint): exploring with the newest version")
                self._told_unsupported = True
            return
        try:
            self.offer(KnownDeployment.from_json(answer))
        except ValueError as e:
            log.warning("an assignment answer that does not decode: %s", e)

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(self.poll_interval):
            try:
                self.ask()
            except Exception:  # a bug must not silently end the polls
                log.exception("the assignment poll failed")


@dataclass(frozen=True)
class VerifiedPolicy:
    """A policy that passed :func:`verify_policy`, ready to decide."""

    document: PolicyDocument
    policy: GreedyPolicy
    received: float


class PolicySource:
    """The verified policies the runner holds, by version."""

    def __init__(
        self,
        client: Client,
        run_id: str,
        spec: Mapping[str, Any],
        deployments: DeploymentSource,
        poll_interval: float,
        stats: Stats,
        changed: Signal,
        pinned: Optional[int] = None,
    ) -> None:
        self.client = client
        self.run_id = run_id
        self.spec = spec
        self.deployments = deployments
        self.poll_interval = poll_interval
        self.stats = stats
        self.changed = changed
        self.pinned = pinned
        self._lock = threading.Lock()
        self._versions: Dict[int, VerifiedPolicy] = {}
        self._announcements: "queue.Queue[Tuple[int, str]]" = queue.Queue(maxsize=16)
        self._wake = threading.Event()

    # -- what the runner reads ----------------------------------------------------------

    def snapshot(self) -> Dict[int, VerifiedPolicy]:
        with self._lock:
            return dict(self._versions)

    def newest(self) -> Optional[VerifiedPolicy]:
        with self._lock:
            return self._versions[max(self._versions)] if self._versions else None

    # -- what the uplink and the deployment tell ------------------------------------------

    def announce(self, version: int, content_hash: str) -> None:
        """A version the server announced (``welcome`` or ``policy``)."""
        try:
            self._announcements.put_nowait((version, content_hash))
        except queue.Full:
            pass
        self._wake.set()

    def deployment_changed(self) -> None:
        self._wake.set()

    # -- the thread ---------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        next_poll = time.monotonic()
        while not stop.is_set():
            self._wake.wait(max(0.0, next_poll - time.monotonic()))
            self._wake.clear()
            if stop.is_set():
                return
            try:
                self.step(poll=time.monotonic() >= next_poll)
            except Exception:  # a bug must not silently end the polls
                log.exception("the policy poll failed")
            if time.monotonic() >= next_poll:
                next_poll = time.monotonic() + self.poll_interval

    def step(self, poll: bool) -> None:
        """One round: the announced or polled newest version, then every version the
        deployment names that is not held; versions named by neither are dropped."""
        if self.pinned is not None:
            if not self._holds(self.pinned):
                self._fetch_version(self.pinned)
            return
        while True:
            try:
                version, content_hash = self._announcements.get_nowait()
            except queue.Empty:
                break
            newest = self._newest_ref()
            if newest is None or version > newest[0]:
                self._fetch_newest((version, content_hash), newest)
        if poll:
            self._fetch_newest(None, self._newest_ref())
        known = self.deployments.known
        wanted: Set[int] = known.deployment.versions() if known else set()
        for v in sorted(wanted):
            if not self._holds(v):
                self._fetch_version(v)
        self._keep_only(wanted)

    def _holds(self, version: int) -> bool:
        with self._lock:
            return version in self._versions

    def _newest_ref(self) -> Optional[Tuple[int, str]]:
        p = self.newest()
        return (p.document.version, p.document.content_hash) if p else None

    def _keep_only(self, wanted: Set[int]) -> None:
        with self._lock:
            newest = max(self._versions) if self._versions else None
            for v in [v for v in self._versions if v not in wanted and v != newest]:
                del self._versions[v]

    def _accept(self, document: PolicyDocument, why: str) -> None:
        log.info(
            "policy verified; usable from the next episode (version %d, %s, %s)",
            document.version,
            document.content_hash,
            why,
        )
        verified = VerifiedPolicy(document, GreedyPolicy(document), time.time())
        with self._lock:
            self._versions[document.version] = verified
        self.changed.notify()

    def _refuse(self, error: PolicyError, version: Optional[int]) -> None:
        with self._lock:
            held = sorted(self._versions)
        log.warning(
            "policy refused; the versions held stay in use (asked %s, held %s): %s",
            version,
            held,
            error,
        )
        self.stats.policy_refused(str(error))

    def _fetch_newest(
        self, announced: Optional[Tuple[int, str]], current: Optional[Tuple[int, str]]
    ) -> None:
        version = announced[0] if announced else None
        try:
            fetched = self.client.fetch_policy(
                self.run_id, version, if_none_match=current[1] if current else None
            )
        except QbatchError as e:
            log.debug("policy fetch failed; the next poll retries: %s", e)
            return
        if fetched.status != "document":
            return
        expected = announced[1] if announced else fetched.etag
        try:
            document = verify_policy(fetched.body, self.spec, current, expected)
        except PolicyError as e:
            self._refuse(e, version)
            return
        if current is not None and current[0] == document.version:
            return
        self._accept(document, "newest")

    def _fetch_version(self, version: int) -> None:
        """A version by number (pinned or deployed; maybe older than the newest: no age check)."""
        try:
            fetched = self.client.fetch_policy(self.run_id, version)
        except QbatchError as e:
            log.debug("policy fetch of version %d failed; the next poll retries: %s", version, e)
            return
        if fetched.status != "document":
            log.debug("version %d is not published yet", version)
            return
        try:
            document = verify_policy(fetched.body, self.spec, None, fetched.etag)
        except PolicyError as e:
            self._refuse(e, version)
            return
        if document.version != version:
            self._refuse(
                PolicyError("wrong_version", f"version {document.version} was sent for version {version}"),
                version,
            )
            return
        self._accept(document, "assigned")
