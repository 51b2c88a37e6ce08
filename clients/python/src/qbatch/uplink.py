"""The uplink: empties the outbox into the server, over the WebSocket when it is available and
by whole-episode HTTP uploads when it is not, retrying with backoff and jitter while the server
is away (never giving up by itself, like the Rust agent's ``uplink.rs``).

Over the WebSocket (``docs/protocol.md``, section 5) one session is ``hello`` / ``welcome``
(this agent's open episodes with their committed step counts), then: the running episode's
``begin`` and steps as the control loop records them (:class:`LiveSender`, which never
waits: a full queue leaves the rest of the episode to the outbox), and the outbox's episodes,
oldest first, at most :data:`WS_WINDOW` unacknowledged, each ``begin``, its steps from the
committed count (or from where the live stream stopped), then ``end``. An episode leaves the
outbox when the ``ack`` covers its ``end``; one whose messages were refused as invalid moves to
``rejected/``. A transient refusal or a dropped connection ends the session and the uplink
reconnects, resuming from the server's committed counts. Open episodes of this agent that
nothing here can finish (a crash mid-episode) are ``abandon``-ed.

Over HTTP, batches of at most :data:`HTTP_BATCH` episodes are uploaded; a refused batch is
resent one episode at a time to find the refused one, which moves to ``rejected/``.
"""

from __future__ import annotations

import json
import logging
import queue
import random
import ssl
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, List, Optional, Set, Tuple

from .client import Client
from .deployment import KnownDeployment
from .errors import TRANSIENT_CODES, ApiError, QbatchError, Unreachable
from .outbox import Entry, Outbox
from .retry import Backoff, RetryPolicy
from .sources import Signal
from .stats import Stats
from .tls import untrusted

log = logging.getLogger("qbatch.runner")

#: Most episodes sent over the WebSocket and not yet acknowledged.
WS_WINDOW = 16
#: Most episodes in one HTTP upload.
HTTP_BATCH = 32
#: How long the uplink uploads over HTTP before it tries the WebSocket again.
HTTP_FALLBACK_SECONDS = 60.0
#: Live events the queue holds (a few seconds of a link that does not keep up).
LIVE_CAPACITY = 512
#: How long the server may take to answer ``hello``.
WELCOME_TIMEOUT = 10.0
#: The uplink's retry waits: the first at most 100 ms, doubling up to 5 s, without end.
UPLINK_RETRY = RetryPolicy(first=0.1, longest=5.0, attempts=None)


class Denied(QbatchError):
    """The server refuses this agent's token: no retry can succeed."""


class LiveSender:
    """The control loop's end of the live stream: hands each recorded step to the uplink and
    never waits. The first event that does not fit ends that episode's live stream, so what
    reaches the uplink is always a gapless prefix (``begin``, steps 0, 1, 2, ...)."""

    def __init__(self, capacity: int = LIVE_CAPACITY) -> None:
        self.queue: "queue.Queue[Tuple[Any, ...]]" = queue.Queue(maxsize=capacity)
        self._streaming: Optional[Tuple[str, int]] = None

    def begin(self, episode: str, policy_version: Optional[int], purpose: str) -> None:
        try:
            self.queue.put_nowait(("begin", episode, policy_version, purpose))
            self._streaming = (episode, 0)
        except queue.Full:
            self._streaming = None

    def step(self, episode: str, state: List[float], action: int, cost: float) -> None:
        if self._streaming is None or self._streaming[0] != episode:
            return
        index = self._streaming[1]
        try:
            self.queue.put_nowait(("step", episode, index, state, action, cost))
            self._streaming = (episode, index + 1)
        except queue.Full:
            self._streaming = None


@dataclass
class UplinkContext:
    """What the uplink shares with the rest of the runner."""

    run_id: str
    agent: str
    #: Whether the robot has a baseline controller (said in ``hello``).
    has_baseline: bool
    outbox: Outbox
    stats: Stats
    recorded: Signal
    announce: Callable[[int, str], None]
    deployment: Callable[[KnownDeployment], None]
    #: Episodes this process began streaming live, until their end is answered: open on the
    #: server, they are not abandoned although their outbox entry may not exist yet.
    begun_live: Set[str]
    begun_lock: threading.Lock


class Uplink:
    """Sends the outbox (and the live steps) until stopped; :attr:`error` holds the reason
    when it gave up (a refused token, a failing outbox)."""

    def __init__(
        self,
        client: Client,
        ctx: UplinkContext,
        transport: str = "auto",
        live: Optional[LiveSender] = None,
        seed: Optional[int] = None,
    ) -> None:
        if transport not in ("auto", "ws", "http"):
            raise ValueError(f"transport: must be auto, ws or http, got {transport!r}")
        self.client = client
        self.ctx = ctx
        self.transport = transport
        self.live = live
        self.backoff: Backoff = UPLINK_RETRY.delays(random.Random(seed))
        self.http_until = 0.0
        self.error: Optional[BaseException] = None

    def run(self, stop: threading.Event) -> None:
        try:
            while not stop.is_set():
                use_http = self.transport == "http" or (
                    self.transport == "auto" and time.monotonic() < self.http_until
                )
                wait = self.http_round(stop) if use_http else self.ws_round(stop)
                if wait:
                    stop.wait(wait)
        except Exception as e:  # a refused token, a failing outbox: retrying cannot help
            self.error = e
            log.error("the uplink stopped: %s", e)

    # -- HTTP --------------------------------------------------------------------------

    def http_round(self, stop: threading.Event) -> Optional[float]:
        """One upload of the oldest waiting episodes, or a wait for new ones; returns how long
        to wait before the next round."""
        if self.live is not None:
            # Whole episodes only: the live steps waiting are dropped (the outbox has them).
            while True:
                try:
                    self.live.queue.get_nowait()
                except queue.Empty:
                    break
        pending = self.ctx.outbox.pending()
        if not pending:
            self.ctx.recorded.wait(self.ctx.recorded.generation, 1.0)
            return None
        return self.upload(pending[:HTTP_BATCH])

    def upload(self, batch: List[Entry]) -> Optional[float]:
        episodes = [self.ctx.outbox.load(e) for e in batch]
        try:
            result = self.client.upload_episodes(self.ctx.run_id, episodes)
        except ApiError as e:
            if e.denied:
                raise Denied(str(e)) from e
            if e.transient:
                delay = self.backoff.wait(e.retry_after)
                log.warning("upload failed, retry in %.0f ms: %s", delay * 1000, e)
                return delay
            if len(batch) > 1:
                log.warning("a batch was refused (%s); sending one by one", e.code)
                for entry in batch:
                    wait = self.upload([entry])
                    if wait:
                        return wait
                return None
            reason = f"{e.status} {e.code} ({e.field or ''}): {e.message}"
            log.error("the server refused episode %s; kept in rejected/: %s", batch[0].id, reason)
            self.ctx.outbox.reject(batch[0], reason)
            self.ctx.stats.add("episodes_rejected")
            return None
        except Unreachable as e:
            delay = self.backoff.wait()
            log.warning("upload failed, retry in %.0f ms: %s", delay * 1000, e)
            return delay
        answered = result.get("episodes", [])
        for entry, status in zip(batch, answered):
            if status.get("id") != entry.id:
                log.warning("upload answer out of order: expected %s, got %s", entry.id, status.get("id"))
                continue
            self.ctx.outbox.remove(entry)
            self.ctx.stats.add("episodes_acknowledged")
        self.ctx.stats.add("http_uploads")
        self.backoff.reset()
        return None

    # -- WebSocket ---------------------------------------------------------------------

    def ws_round(self, stop: threading.Event) -> Optional[float]:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake
        from websockets.sync.client import connect

        acked_before = self.ctx.stats.episodes_acknowledged
        url = self.client.ws_url(self.ctx.run_id)
        try:
            socket = connect(
                url,
                additional_headers={"Authorization": f"Bearer {self.client.token}"},
                open_timeout=10,
                max_size=1 << 20,
                compression=None,
                ssl=self.client.ssl_context if url.startswith("wss://") else None,
            )
        except InvalidHandshake as e:
            status = _handshake_status(e)
            if status in (401, 403):
                raise Denied(f"the WebSocket was refused: {status}") from e
            if status is not None and (status >= 500 or status == 429):
                return self._reconnect_delay(f"the WebSocket handshake got {status}")
            if self.transport == "auto":
                log.warning("the WebSocket is not available (%s); uploading whole episodes over HTTP", e)
                self.http_until = time.monotonic() + HTTP_FALLBACK_SECONDS
                return None
            return self._reconnect_delay(str(e))
        except ssl.SSLCertVerificationError as e:
            raise untrusted(self.client.base_url, e) or e from None
        except (OSError, TimeoutError) as e:
            return self._reconnect_delay(f"cannot reach the server: {e}")
        try:
            with socket:
                Session(socket, self.ctx, self.live).run(stop)
            return None
        except (ConnectionClosed, SessionEnded, OSError, TimeoutError) as e:
            if self.ctx.stats.episodes_acknowledged > acked_before:
                self.backoff.reset()
            return self._reconnect_delay(f"the WebSocket session ended: {e}")

    def _reconnect_delay(self, why: str) -> float:
        delay = self.backoff.wait()
        log.warning("%s; retry in %.0f ms", why, delay * 1000)
        return delay


def _handshake_status(e: BaseException) -> Optional[int]:
    response = getattr(e, "response", None)
    status = getattr(response, "status_code", None)
    if status is None:
        status = getattr(e, "status_code", None)
    return int(status) if status is not None else None


class SessionEnded(QbatchError):
    """The server ended the session or asked to retry later."""


@dataclass
class _InFlight:
    entry: Entry
    end_seq: int
    refused: Optional[str]


@dataclass
class _Live:
    steps: int = 0
    refused: Optional[str] = None


class Session:
    """One WebSocket session (the Rust agent's ``ws.rs``)."""

    def __init__(self, socket: Any, ctx: UplinkContext, live: Optional[LiveSender]) -> None:
        self.socket = socket
        self.ctx = ctx
        self.live_sender = live
        self.seq = 0
        self.committed: Dict[str, int] = {}
        self.in_flight: Deque[_InFlight] = deque()
        self.sent: Set[str] = set()
        self.live: Dict[str, _Live] = {}
        # The first seq of each run of consecutive messages about one episode.
        self.owners: "OrderedDict[int, str]" = OrderedDict()
        self._last_owner: Optional[str] = None

    # -- the loop ----------------------------------------------------------------------

    def run(self, stop: threading.Event) -> None:
        self.greet()
        self.ctx.stats.add("ws_sessions")
        self.abandon_orphans()
        seen = self.ctx.recorded.generation
        more = True
        while not stop.is_set():
            if more and len(self.in_flight) < WS_WINDOW:
                self.take_live()
                self.fill()
                more = False
            self.take_live()
            now = self.ctx.recorded.generation
            if now != seen:
                seen, more = now, True
            try:
                text = self.socket.recv(timeout=0.02)
            except TimeoutError:
                continue
            message = self.decode(text)
            try:
                more |= self.handle(message)
            except (KeyError, TypeError, ValueError) as e:
                raise SessionEnded(f"a server message that does not decode ({e}): {message}") from None
        self.socket.close()

    def decode(self, text: Any) -> Dict[str, Any]:
        if not isinstance(text, str):
            raise SessionEnded("the server sent a binary frame")
        try:
            message = json.loads(text)
        except ValueError as e:
            raise SessionEnded(f"an undecodable server message: {e}") from None
        if not isinstance(message, dict):
            raise SessionEnded("a server message that is not an object")
        return message

    def handle(self, m: Dict[str, Any]) -> bool:
        """Acts on one server message; whether the window has room again."""
        kind = m.get("type")
        if kind == "ack":
            return self.acknowledged(int(m["seq"]))
        if kind == "error":
            code, detail = str(m.get("error")), str(m.get("detail"))
            if code in TRANSIENT_CODES:
                raise SessionEnded(f"{code}: {detail}")
            if m.get("seq") is None:
                raise SessionEnded(f"the server refused the session: {code}: {detail}")
            return self.refused(int(m["seq"]), f"{code} ({m.get('field') or ''}): {detail}")
        if kind == "policy":
            self.ctx.announce(int(m["version"]), str(m["content_hash"]))
        elif kind == "deployment":
            try:
                self.ctx.deployment(KnownDeployment.from_json(m))
            except ValueError as e:
                log.warning("a deployment message that does not decode: %s", e)
        elif kind == "welcome":
            raise SessionEnded("a second welcome")
        return False

    def greet(self) -> None:
        self.socket.send(json.dumps({"type": "hello", "protocol": 1, "agent": self.ctx.agent, "baseline": self.ctx.has_baseline}))
        try:
            welcome = self.decode(self.socket.recv(timeout=WELCOME_TIMEOUT))
        except TimeoutError:
            raise SessionEnded("no welcome in time") from None
        if welcome.get("type") == "error":
            raise SessionEnded(f"{welcome.get('error')}: {welcome.get('detail')}")
        if welcome.get("type") != "welcome":
            raise SessionEnded(f"expected welcome, got {welcome.get('type')!r}")
        if welcome.get("protocol") != 1:
            raise SessionEnded(f"the server speaks protocol {welcome.get('protocol')}, this client 1")
        policy = welcome.get("policy")
        if isinstance(policy, dict):
            self.ctx.announce(int(policy["version"]), str(policy["content_hash"]))
        for o in welcome.get("open_episodes") or []:
            self.committed[str(o["episode"])] = int(o["committed_steps"])

    # -- sending -----------------------------------------------------------------------

    def feed(self, episode: str, message: Dict[str, Any]) -> int:
        self.seq += 1
        if self._last_owner != episode:
            self.owners[self.seq] = episode
            self._last_owner = episode
        message["seq"] = self.seq
        self.socket.send(json.dumps(message, allow_nan=False, separators=(",", ":")))
        return self.seq

    def take_live(self) -> None:
        if self.live_sender is None:
            return
        while True:
            try:
                event = self.live_sender.queue.get_nowait()
            except queue.Empty:
                return
            self.live_event(event)

    def live_event(self, event: Tuple[Any, ...]) -> None:
        if event[0] == "begin":
            _, episode, policy_version, purpose = event
            if episode in self.committed or episode in self.sent or episode in self.live:
                return
            m: Dict[str, Any] = {"type": "begin", "episode": episode, "policy_version": policy_version}
            if purpose != "explore":
                m["purpose"] = purpose
            self.feed(episode, m)
            self.live[episode] = _Live()
            with self.ctx.begun_lock:
                self.ctx.begun_live.add(episode)
        else:
            _, episode, index, state, action, cost = event
            live = self.live.get(episode)
            if live is None or live.steps != index:
                return
            self.feed(
                episode,
                {"type": "step", "episode": episode, "index": index, "state": state, "action": action, "cost": cost},
            )
            live.steps += 1
            self.ctx.stats.add("live_steps")

    def fill(self) -> None:
        for entry in self.ctx.outbox.pending():
            if len(self.in_flight) >= WS_WINDOW:
                break
            if entry.id not in self.sent:
                self.send_episode(entry)

    def send_episode(self, entry: Entry) -> None:
        episode = self.ctx.outbox.load(entry)
        eid = episode.id
        live = self.live.pop(eid, None)
        if live is not None:
            start, refused = live.steps, live.refused
        else:
            start, refused = self.committed.pop(eid, 0), None
            m: Dict[str, Any] = {"type": "begin", "episode": eid, "policy_version": episode.policy_version}
            if episode.purpose != "explore":
                m["purpose"] = episode.purpose
            self.feed(eid, m)
        for index in range(min(start, episode.steps), episode.steps):
            self.feed(
                eid,
                {
                    "type": "step",
                    "episode": eid,
                    "index": index,
                    "state": episode.states[index],
                    "action": episode.actions[index],
                    "cost": episode.costs[index],
                },
            )
        end_seq = self.feed(
            eid,
            {
                "type": "end",
                "episode": eid,
                "final_state": episode.states[-1],
                "terminal": episode.terminal,
                "success": episode.success,
                "trace": episode.trace,
            },
        )
        self.sent.add(eid)
        self.in_flight.append(_InFlight(entry, end_seq, refused))

    # -- answers -----------------------------------------------------------------------

    def acknowledged(self, acked: int) -> bool:
        freed = False
        while self.in_flight and self.in_flight[0].end_seq <= acked:
            done = self.in_flight.popleft()
            if done.refused is None:
                self.ctx.outbox.remove(done.entry)
                self.ctx.stats.add("episodes_acknowledged")
            else:
                self.reject(done.entry, done.refused)
            self.forget(done.entry.id)
            freed = True
        return freed

    def refused(self, seq: int, reason: str) -> bool:
        owner = None
        for first, episode in self.owners.items():
            if first <= seq:
                owner = episode
            else:
                break
        for i, f in enumerate(self.in_flight):
            if f.entry.id == owner:
                if f.refused is None:
                    f.refused = reason
                if seq == f.end_seq:
                    del self.in_flight[i]
                    self.reject(f.entry, f.refused)
                    self.forget(f.entry.id)
                    return True
                return False
        if owner is not None and owner in self.live:
            live = self.live[owner]
            if live.refused is None:
                live.refused = reason
        else:
            log.warning("refusal of an unknown message %d: %s", seq, reason)
        return False

    def reject(self, entry: Entry, reason: str) -> None:
        log.error("the server refused episode %s; kept in rejected/: %s", entry.id, reason)
        self.ctx.outbox.reject(entry, reason)
        self.ctx.stats.add("episodes_rejected")

    def forget(self, episode: str) -> None:
        self.sent.discard(episode)
        for k in [k for k, v in self.owners.items() if v == episode]:
            del self.owners[k]
        if self._last_owner == episode:
            self._last_owner = None
        with self.ctx.begun_lock:
            self.ctx.begun_live.discard(episode)

    def abandon_orphans(self) -> None:
        kept = {e.id for e in self.ctx.outbox.pending()}
        with self.ctx.begun_lock:
            begun = set(self.ctx.begun_live)
        for episode in [e for e in self.committed if e not in kept and e not in begun]:
            log.warning("abandoning open episode %s, which this agent cannot finish", episode)
            del self.committed[episode]
            self.feed(episode, {"type": "abandon", "episode": episode})
