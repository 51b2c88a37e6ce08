"""The server's HTTP API (``docs/protocol.md``): one method per route a robot or an operator uses.

A :class:`Client` talks to one server with one token (the admin token for an operator, a run's
agent token for a robot; reads work with either, which a server with ``--private-reads``
needs). Every answer is the server's JSON as a ``dict`` (answers may gain fields; nothing here
drops them). A refusal raises :class:`~qbatch.errors.ApiError` with the envelope's ``code``,
``message`` and ``field``.

Retries follow the Rust robot agent's rules: a connection failure, ``408``, ``429``, ``5xx`` and
``507`` are retried with exponential backoff and jitter (:mod:`qbatch.retry`), waiting at least
the server's ``Retry-After``, for at most ``RetryPolicy.attempts`` attempts. Reads, episode
uploads and imports are idempotent (their episodes carry the ids chosen when they were recorded,
so a retry never stores one twice) and are retried on every such failure. The writes that are not
idempotent (creating a run, a new agent token, pin, unpin, rollback) are retried only when the
server certainly did nothing: the connection was never made, or the server answered ``429``
or ``503`` (refused before doing anything). A certificate the client cannot verify raises
:class:`~qbatch.errors.UntrustedCertificate` at once: no retry mends it.
"""

from __future__ import annotations

import json
import random
import time
from dataclasses import dataclass
from pathlib import Path
import tempfile
from typing import (
    IO,
    Any,
    Callable,
    Dict,
    Iterable,
    Iterator,
    List,
    Mapping,
    Optional,
    Sequence,
    Union,
)

import httpx

from .errors import ApiError, QbatchError, Unreachable
from .retry import RetryPolicy, parse_retry_after
from .tls import ssl_context, untrusted

JSON = Dict[str, Any]

#: Most bytes of a policy document accepted (as the Rust agent's ``MAX_POLICY_BYTES``).
MAX_POLICY_BYTES = 4 * 1024 * 1024

#: Statuses after which a request that is not idempotent was certainly not carried out.
_NOT_DONE_STATUSES = frozenset({429, 503})


@dataclass(frozen=True)
class PolicyFetch:
    """What ``GET .../policy`` or ``.../policies/{v}`` gave.

    ``status`` is ``"document"`` (``body`` holds the bytes as served, ``etag`` the content hash
    without quotes, ``version`` the ``X-Policy-Version``), ``"not_modified"`` (the document is
    the one named in ``If-None-Match``) or ``"none"`` (no policy published yet, or no such
    version).
    """

    status: str
    body: bytes = b""
    etag: Optional[str] = None
    version: Optional[int] = None


def _episode_json(episode: Any) -> Any:
    to_json = getattr(episode, "to_json", None)
    return to_json() if callable(to_json) else episode


class Client:
    """A client of one qbatch server.

    ``base_url``: ``http://HOST:PORT`` (``https://`` too). ``token``: sent as
    ``Authorization: Bearer`` on every request when given. ``timeout``: seconds per attempt.
    ``retry``: the bound on retries of each request. ``ca_cert``: a PEM file of CA certificates
    trusted for an ``https://`` server besides the platform's roots (:attr:`ssl_context`, which
    the runner's WebSocket uses too). ``transport``: an ``httpx`` transport (tests pass
    ``httpx.MockTransport``).
    """

    def __init__(
        self,
        base_url: str,
        token: Optional[str] = None,
        *,
        timeout: float = 30.0,
        retry: Optional[RetryPolicy] = None,
        ca_cert: Optional[Union[str, Path]] = None,
        transport: Optional[httpx.BaseTransport] = None,
        rng: Optional[random.Random] = None,
    ) -> None:
        base = base_url.rstrip("/")
        if not (base.startswith("http://") or base.startswith("https://")):
            raise ValueError(f"the server must be an http:// or https:// URL, got {base_url!r}")
        if token is not None and (not token.strip() or any(c in token for c in "\r\n")):
            raise ValueError("the token must be a non-empty single line")
        self.base_url = base
        self.token = token
        self.retry = retry or RetryPolicy()
        self.ssl_context = ssl_context(ca_cert)
        self._rng = rng or random.Random()
        headers = {"User-Agent": "qbatch-python/0.1"}
        if token:
            headers["Authorization"] = f"Bearer {token}"
        self._http = httpx.Client(
            base_url=base,
            headers=headers,
            timeout=httpx.Timeout(timeout, connect=min(timeout, 5.0)),
            verify=self.ssl_context,
            transport=transport,
        )

    # -- plumbing ----------------------------------------------------------------------

    def close(self) -> None:
        """Closes the connections."""
        self._http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def ws_url(self, run_id: str) -> str:
        """The WebSocket URL of a run."""
        if self.base_url.startswith("https://"):
            rest = "wss://" + self.base_url[len("https://") :]
        else:
            rest = "ws://" + self.base_url[len("http://") :]
        return f"{rest}/api/runs/{_segment(run_id)}/ws"

    def request(
        self,
        method: str,
        path: str,
        *,
        json_body: Any = None,
        params: Optional[Mapping[str, Any]] = None,
        headers: Optional[Mapping[str, str]] = None,
        idempotent: bool = True,
        ok: Sequence[int] = (),
        stream_body: Optional[Callable[[], Iterator[bytes]]] = None,
        timeout: Optional[httpx.Timeout] = None,
    ) -> httpx.Response:
        """Sends one request with the retry rules above; returns a ``2xx`` response (or one
        whose status is in ``ok``), raises :class:`ApiError` for any other answer and
        :class:`Unreachable` when the server cannot be reached within the retries.
        ``stream_body`` gives the body's chunks afresh for every attempt (give the
        ``Content-Type`` in ``headers``); ``timeout`` replaces the client's for this request."""
        content: Any = None
        all_headers = dict(headers or {})
        if json_body is not None:
            content = json.dumps(json_body, allow_nan=False, separators=(",", ":")).encode()
            all_headers["Content-Type"] = "application/json"
        backoff = self.retry.delays(self._rng)
        attempt = 0
        while True:
            attempt += 1
            last = self.retry.attempts is not None and attempt >= self.retry.attempts
            if stream_body is not None:
                content = stream_body()
            try:
                response = self._http.request(
                    method,
                    path,
                    content=content,
                    params=params,
                    headers=all_headers,
                    timeout=timeout if timeout is not None else httpx.USE_CLIENT_DEFAULT,
                )
            except (httpx.ConnectError, httpx.ConnectTimeout) as e:
                refused = untrusted(self.base_url, e)
                if refused is not None:
                    raise refused from None
                # Never sent: safe to retry whatever the request.
                if last:
                    raise Unreachable(f"cannot connect: {e}", method, path) from e
                time.sleep(backoff.wait())
                continue
            except httpx.TransportError as e:
                if last or not idempotent:
                    raise Unreachable(f"the connection failed: {e}", method, path) from e
                time.sleep(backoff.wait())
                continue
            status = response.status_code
            if 200 <= status < 300 or status in ok:
                return response
            error = ApiError.from_response(
                status,
                response.content,
                parse_retry_after(response.headers.get("retry-after")),
                method,
                path,
            )
            retryable = error.transient and (idempotent or status in _NOT_DONE_STATUSES)
            if last or not retryable:
                raise error
            time.sleep(backoff.wait(error.retry_after))

    def _json(self, response: httpx.Response) -> Any:
        try:
            return response.json()
        except ValueError as e:
            raise QbatchError(
                f"the server's answer to {response.request.method} {response.request.url.path} "
                f"is not JSON: {response.content[:120]!r}"
            ) from e

    def get(self, path: str, params: Optional[Mapping[str, Any]] = None) -> Any:
        """``GET path`` and its JSON answer."""
        return self._json(self.request("GET", path, params=params))

    # -- health ------------------------------------------------------------------------

    def health(self) -> JSON:
        """``GET /healthz``: ``{"status": "ok", "version", ...}`` while the process serves."""
        return self.get("/healthz")

    def ready(self) -> JSON:
        """``GET /readyz``: ``{"ready": true}``, or ``{"ready": false, "reason"}`` (``503``,
        returned rather than raised, and not retried)."""
        response = self.request("GET", "/readyz", ok=(503,))
        return self._json(response)

    # -- runs --------------------------------------------------------------------------

    def create_run(
        self,
        task: Optional[str] = None,
        *,
        spec: Optional[Mapping[str, Any]] = None,
        name: Optional[str] = None,
        rule: Optional[str] = None,
        preset: Optional[str] = None,
        seed: Optional[int] = None,
        deployment: Optional[Mapping[str, Any]] = None,
        **overrides: Any,
    ) -> JSON:
        """``POST /api/runs`` (admin): a built-in ``task`` with top-level spec ``overrides``,
        or a full ``spec``. Returns ``{"id", "agent_token", "run"}``; the agent token is shown
        only here."""
        if (task is None) == (spec is None):
            raise ValueError("give either a built-in task or a full spec")
        body: JSON = dict(overrides)
        for key, value in (
            ("task", task),
            ("spec", spec),
            ("name", name),
            ("rule", rule),
            ("preset", preset),
            ("seed", seed),
            ("deployment", deployment),
        ):
            if value is not None:
                body[key] = value
        return self._json(self.request("POST", "/api/runs", json_body=body, idempotent=False))

    def list_runs(self) -> List[JSON]:
        """``GET /api/runs``: every run's summary, oldest first."""
        return list(self.get("/api/runs")["runs"])

    def get_run(self, run_id: str) -> JSON:
        """``GET /api/runs/{id}``: the run's summary with its full spec and deployment."""
        return self.get(f"/api/runs/{_segment(run_id)}")

    def rotate_token(self, run_id: str) -> str:
        """``POST /api/runs/{id}/token`` (admin): a new agent token; the old one stops at once."""
        response = self.request(
            "POST", f"/api/runs/{_segment(run_id)}/token", idempotent=False
        )
        return str(self._json(response)["agent_token"])

    # -- episodes ----------------------------------------------------------------------

    def upload_episodes(self, run_id: str, episodes: Sequence[Any]) -> JSON:
        """``POST /api/runs/{id}/episodes`` (the run's agent token): answered after the
        commit, ``{"stored", "duplicates", "episodes": [{"id", "status", "index"}]}``.
        Each episode is a ``dict`` in the upload shape or an :class:`~qbatch.episode.Episode`;
        its ``id`` makes the retries idempotent."""
        if not episodes:
            raise ValueError("an upload needs at least one episode")
        body = {"episodes": [_episode_json(e) for e in episodes]}
        return self._json(
            self.request("POST", f"/api/runs/{_segment(run_id)}/episodes", json_body=body)
        )

    def list_episodes(
        self, run_id: str, *, limit: Optional[int] = None, before: Optional[int] = None
    ) -> List[JSON]:
        """``GET /api/runs/{id}/episodes``: summaries, newest first (``limit`` 1 to 1000)."""
        params: Dict[str, Any] = {}
        if limit is not None:
            params["limit"] = limit
        if before is not None:
            params["before"] = before
        return list(self.get(f"/api/runs/{_segment(run_id)}/episodes", params)["episodes"])

    def get_episode(self, run_id: str, episode_id: str) -> JSON:
        """``GET /api/runs/{id}/episodes/{episode_id}``: the stored episode."""
        return self.get(f"/api/runs/{_segment(run_id)}/episodes/{_segment(episode_id)}")

    def export_episodes(self, run_id: str, after: Optional[int] = None) -> Iterator[JSON]:
        """``GET /api/runs/{id}/export``: every stored episode (as :meth:`get_episode` shows
        it) from index ``after`` on, in storage order, read as it arrives (gzip). A stream
        that fails is resumed after the last whole line received, with the retry rules of a
        read; the episodes come out once each."""
        path = f"/api/runs/{_segment(run_id)}/export"
        backoff = self.retry.delays(self._rng)
        attempt = 0
        while True:
            attempt += 1
            last = self.retry.attempts is not None and attempt >= self.retry.attempts
            params = {"after": after} if after is not None else None
            try:
                with self._http.stream(
                    "GET", path, params=params, headers={"Accept-Encoding": "gzip"}
                ) as response:
                    if response.status_code != 200:
                        response.read()
                        error = ApiError.from_response(
                            response.status_code,
                            response.content,
                            parse_retry_after(response.headers.get("retry-after")),
                            "GET",
                            path,
                        )
                        if last or not error.transient:
                            raise error
                        wait = backoff.wait(error.retry_after)
                    else:
                        for line in response.iter_lines():
                            if line.strip():
                                episode = json.loads(line)
                                yield episode
                                after = int(episode["index"])
                        return
            except httpx.TransportError as e:
                refused = untrusted(self.base_url, e)
                if refused is not None:
                    raise refused from None
                if last:
                    raise Unreachable(f"the export failed: {e}", "GET", path) from e
                wait = backoff.wait()
            time.sleep(wait)

    def import_episodes(self, run_id: str, episodes: Iterable[Any]) -> JSON:
        """``POST /api/runs/{id}/import`` (admin): stores ``episodes`` (dicts as the export or
        an upload has them, or :class:`~qbatch.episode.Episode`), streamed as NDJSON; answered
        after the last commit, ``{"imported", "already_stored", "transitions"}``. The lines
        are written to a temporary file first (in memory up to 8 MiB), so that a retry sends
        the same body again: the import is idempotent by episode id, and retried like an
        upload; each attempt waits up to 10 minutes for the answer. A refused line raises
        :class:`ApiError` naming it (``line N``); the lines before it are stored."""
        with tempfile.SpooledTemporaryFile(max_size=_SPOOL_BYTES) as body:
            for episode in episodes:
                line = json.dumps(_episode_json(episode), allow_nan=False, separators=(",", ":"))
                body.write(line.encode() + b"\n")
            response = self.request(
                "POST",
                f"/api/runs/{_segment(run_id)}/import",
                headers={"Content-Type": "application/x-ndjson"},
                stream_body=lambda: _chunks(body),
                timeout=httpx.Timeout(_IMPORT_WAIT, connect=5.0),
            )
            return self._json(response)

    # -- policies ----------------------------------------------------------------------

    def fetch_policy(
        self,
        run_id: str,
        version: Optional[int] = None,
        *,
        best: bool = False,
        deployed: bool = False,
        if_none_match: Optional[str] = None,
    ) -> PolicyFetch:
        """``GET /api/runs/{id}/policy`` (the newest; with ``best`` the best by measurement, with
        ``deployed`` the deployed version) or ``.../policies/{version}``, conditional on
        ``if_none_match`` (a content hash). The body is returned as received: check it with
        :func:`qbatch.policy.verify_policy`."""
        if best and deployed:
            raise ValueError("ask for best or deployed, not both")
        if version is not None:
            path = f"/api/runs/{_segment(run_id)}/policies/{int(version)}"
            params = None
        else:
            path = f"/api/runs/{_segment(run_id)}/policy"
            params = {"best": "true"} if best else {"deployed": "true"} if deployed else None
        headers = {"If-None-Match": f'"{if_none_match}"'} if if_none_match else None
        response = self.request("GET", path, params=params, headers=headers, ok=(304, 404))
        if response.status_code == 304:
            return PolicyFetch("not_modified")
        if response.status_code == 404:
            return PolicyFetch("none")
        body = response.content
        if len(body) > MAX_POLICY_BYTES:
            raise QbatchError(
                f"the policy document has {len(body)} bytes, more than the {MAX_POLICY_BYTES} allowed"
            )
        etag = response.headers.get("etag")
        if etag is not None:
            etag = etag.strip()
            if etag.startswith("W/"):
                etag = etag[2:]
            etag = etag.strip('"')
        header_version = response.headers.get("x-policy-version")
        try:
            parsed_version = int(header_version) if header_version is not None else None
        except ValueError:
            parsed_version = None
        return PolicyFetch("document", body, etag, parsed_version)

    def list_policies(self, run_id: str) -> List[JSON]:
        """``GET /api/runs/{id}/policies``: every version with its hash and measurements."""
        return list(self.get(f"/api/runs/{_segment(run_id)}/policies")["policies"])

    # -- deployment --------------------------------------------------------------------

    def assignment(
        self,
        run_id: str,
        agent: str,
        episode: Optional[int] = None,
        baseline: Optional[bool] = None,
    ) -> Optional[JSON]:
        """``GET /api/runs/{id}/assignment?agent=NAME[&episode=K][&baseline=B]`` (the run's
        agent token): ``{"agent", "slot", "deployment", "episode", "assignment"}``; ``None``
        on ``404`` (a server without deployments). ``baseline`` says whether the robot has a
        baseline controller: without one, its baseline episodes are assigned exploration."""
        params: Dict[str, Any] = {"agent": agent}
        if episode is not None:
            params["episode"] = episode
        if baseline is not None:
            params["baseline"] = "true" if baseline else "false"
        response = self.request(
            "GET", f"/api/runs/{_segment(run_id)}/assignment", params=params, ok=(404,)
        )
        if response.status_code == 404:
            return None
        return self._json(response)

    def deployment_events(self, run_id: str) -> List[JSON]:
        """``GET /api/runs/{id}/deployment/events``: trials, promotions, pins..., oldest first."""
        return list(self.get(f"/api/runs/{_segment(run_id)}/deployment/events")["events"])

    def pin(self, run_id: str, version: int) -> JSON:
        """``POST /api/runs/{id}/deployment/pin`` (admin): every agent runs ``version``."""
        return self._json(
            self.request(
                "POST",
                f"/api/runs/{_segment(run_id)}/deployment/pin",
                json_body={"version": int(version)},
                idempotent=False,
            )
        )

    def unpin(self, run_id: str) -> JSON:
        """``POST /api/runs/{id}/deployment/unpin`` (admin; ``409`` when nothing is pinned)."""
        return self._json(
            self.request(
                "POST", f"/api/runs/{_segment(run_id)}/deployment/unpin", idempotent=False
            )
        )

    def rollback(self, run_id: str) -> JSON:
        """``POST /api/runs/{id}/deployment/rollback`` (admin; ``409`` without a previous
        champion): the previous champion is the champion again."""
        return self._json(
            self.request(
                "POST", f"/api/runs/{_segment(run_id)}/deployment/rollback", idempotent=False
            )
        )

    # -- measurements ------------------------------------------------------------------

    def metrics(self, run_id: str) -> List[JSON]:
        """``GET /api/runs/{id}/metrics``: one entry per training iteration."""
        return list(self.get(f"/api/runs/{_segment(run_id)}/metrics")["metrics"])

    def versions(self, run_id: str) -> List[JSON]:
        """``GET /api/runs/{id}/versions``: every version measured per purpose."""
        return list(self.get(f"/api/runs/{_segment(run_id)}/versions")["versions"])

    def events(self, *, timeout: Optional[float] = None) -> Iterator[JSON]:
        """``GET /api/events``: the Server-Sent Events as ``{"event", "data"}`` (``data``
        decoded from JSON), until the server closes the stream or ``timeout`` seconds pass
        without a byte. Not retried: reconnect by calling again."""
        try:
            with self._http.stream(
                "GET", "/api/events", timeout=httpx.Timeout(timeout, connect=5.0)
            ) as response:
                if response.status_code != 200:
                    response.read()
                    raise ApiError.from_response(
                        response.status_code, response.content, None, "GET", "/api/events"
                    )
                yield from _server_sent_events(response.iter_lines())
        except httpx.TransportError as e:
            refused = untrusted(self.base_url, e)
            if refused is not None:
                raise refused from None
            raise Unreachable(f"the event stream failed: {e}", "GET", "/api/events") from e


def _server_sent_events(lines: Iterator[str]) -> Iterator[JSON]:
    event, data = "message", []  # type: str, List[str]
    for line in lines:
        if line == "":
            if data:
                text = "\n".join(data)
                try:
                    value: Any = json.loads(text)
                except ValueError:
                    value = text
                yield {"event": event, "data": value}
            event, data = "message", []
        elif line.startswith(":"):
            continue
        else:
            key, _, value_text = line.partition(":")
            value_text = value_text[1:] if value_text.startswith(" ") else value_text
            if key == "event":
                event = value_text
            elif key == "data":
                data.append(value_text)


#: Bytes of an import's body kept in memory before it goes to a temporary file.
_SPOOL_BYTES = 8 * 1024 * 1024

#: Seconds an import waits for each read, the answer included: the server answers only after
#: storing every line.
_IMPORT_WAIT = 600.0


def _chunks(body: IO[bytes], size: int = 64 * 1024) -> Iterator[bytes]:
    """The file's bytes from its start, a chunk at a time."""
    body.seek(0)
    while True:
        chunk = body.read(size)
        if not chunk:
            return
        yield chunk


def _segment(value: Union[str, int]) -> str:
    """A path segment: refused if it could change the path."""
    text = str(value)
    if not text or any(c in text for c in "/?#%") or text in (".", ".."):
        raise ValueError(f"not a valid identifier for a URL path: {text!r}")
    return text
