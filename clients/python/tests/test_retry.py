"""The client's retry rules: bounded backoff with jitter, Retry-After honoured, the envelope kept."""

from __future__ import annotations

import random
from typing import List

import httpx
import pytest

import qbatch
from qbatch.errors import ApiError, Unreachable
from qbatch.retry import RetryPolicy


def test_retry_delays_stay_within_a_doubling_cap() -> None:
    delays = RetryPolicy(first=0.1, longest=5.0).delays(random.Random(7))
    for cap in [0.1, 0.2, 0.4, 0.8, 1.6, 3.2, 5.0, 5.0, 5.0]:
        d = next(delays)
        assert cap / 2 <= d < cap, (d, cap)
    delays.reset()
    assert next(delays) < 0.1


def test_jitter_spreads_the_clients_retries() -> None:
    first = {RetryPolicy(first=5.0, longest=5.0).delays(random.Random(s)).wait() for s in range(20)}
    assert len(first) > 15


def test_a_retry_after_is_a_lower_bound_and_capped() -> None:
    delays = RetryPolicy(first=0.1, longest=0.1, max_retry_after=3.0).delays(random.Random(1))
    assert delays.wait(2.0) == 2.0
    assert delays.wait(100.0) == 3.0


@pytest.mark.parametrize("bad", [dict(first=0), dict(first=1, longest=0.5), dict(attempts=0)])
def test_a_bad_policy_is_refused_by_name(bad: dict) -> None:
    with pytest.raises(ValueError, match=list(bad)[-1]):
        RetryPolicy(**bad)


class Script:
    """A scripted server: answers in order, and records what it was asked."""

    def __init__(self, answers: List[object]) -> None:
        self.answers = answers
        self.requests: List[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        assert isinstance(answer, httpx.Response)
        return answer


def client(script: Script, attempts: int = 5) -> qbatch.Client:
    return qbatch.Client(
        "http://127.0.0.1:1",
        "qbatch_agent_x",
        transport=httpx.MockTransport(script),
        retry=RetryPolicy(first=0.001, longest=0.002, attempts=attempts),
    )


def busy(status: int = 503, after: str = "0") -> httpx.Response:
    return httpx.Response(status, headers={"Retry-After": after}, json={"error": "overloaded", "detail": "queue full"})


UPLOAD_OK = {"stored": 1, "duplicates": 0, "episodes": [{"id": "x", "status": "stored", "index": 0}]}


def test_an_upload_is_retried_with_the_same_body_until_it_is_stored() -> None:
    script = Script([httpx.ConnectError("refused"), busy(503), busy(429), httpx.ReadError("reset"), httpx.Response(200, json=UPLOAD_OK)])
    e = qbatch.Episode(states=[[0.0], [1.0]], actions=[0], costs=[0.5])
    assert client(script).upload_episodes("run", [e])["stored"] == 1
    bodies = {r.content for r in script.requests}
    assert len(script.requests) == 5 and len(bodies) == 1, "every retry sends the same episode id"
    assert script.requests[0].headers["authorization"] == "Bearer qbatch_agent_x"


def test_retries_are_bounded_and_the_last_error_is_raised() -> None:
    script = Script([busy(503)] * 3)
    with pytest.raises(ApiError) as info:
        client(script, attempts=3).get_run("r")
    assert (info.value.status, info.value.code, info.value.message) == (503, "overloaded", "queue full")
    assert info.value.retry_after == 0.0
    script = Script([httpx.ConnectError("refused")] * 2)
    with pytest.raises(Unreachable):
        client(script, attempts=2).get_run("r")


def test_a_refusal_is_not_retried_and_carries_the_envelope() -> None:
    script = Script([httpx.Response(400, json={"error": "invalid_episode", "detail": "episodes[0].states[1][0]: must be a finite number", "field": "episodes[0].states[1][0]"})])
    with pytest.raises(ApiError) as info:
        client(script).upload_episodes("r", [{"id": "x"}])
    assert info.value.code == "invalid_episode"
    assert info.value.field == "episodes[0].states[1][0]"
    assert not info.value.transient and len(script.requests) == 1
    assert "invalid_episode" in str(info.value)


def test_a_write_that_is_not_idempotent_is_not_resent_after_a_dropped_answer() -> None:
    script = Script([httpx.ReadError("reset")])
    with pytest.raises(Unreachable):
        client(script).create_run("rotate")
    assert len(script.requests) == 1
    # ... but it is after a refusal that guarantees nothing was done.
    script = Script([busy(429), httpx.Response(201, json={"id": "r", "agent_token": "t", "run": {}})])
    assert client(script).create_run("rotate")["id"] == "r"


def test_a_policy_fetch_reports_not_modified_none_and_the_etag() -> None:
    script = Script(
        [
            httpx.Response(304),
            httpx.Response(404, json={"error": "not_found", "detail": "no policy"}),
            httpx.Response(200, content=b"{}", headers={"ETag": '"sha256:ab"', "X-Policy-Version": "4"}),
        ]
    )
    c = client(script)
    assert c.fetch_policy("r", if_none_match="sha256:ab").status == "not_modified"
    assert script.requests[0].headers["if-none-match"] == '"sha256:ab"'
    assert c.fetch_policy("r", 2).status == "none"
    assert script.requests[1].url.path == "/api/runs/r/policies/2"
    got = c.fetch_policy("r")
    assert (got.status, got.etag, got.version, got.body) == ("document", "sha256:ab", 4, b"{}")


def test_a_non_envelope_error_body_still_gives_a_clear_error() -> None:
    script = Script([httpx.Response(404, content=b"<html>gone</html>")])
    with pytest.raises(ApiError) as info:
        client(script).list_runs()
    assert info.value.code == "404" and "gone" in info.value.message


def test_bad_arguments_are_refused_before_any_request() -> None:
    with pytest.raises(ValueError, match="http"):
        qbatch.Client("127.0.0.1:8080")
    with pytest.raises(ValueError, match="path"):
        client(Script([])).get_run("../runs")
    with pytest.raises(ValueError, match="either"):
        client(Script([])).create_run()


class Broken(httpx.SyncByteStream):
    """A body that breaks after its first chunks, as a connection lost mid-export."""

    def __init__(self, chunks: List[bytes]) -> None:
        self.chunks = chunks

    def __iter__(self):  # type: ignore[no-untyped-def]
        yield from self.chunks
        raise httpx.ReadError("connection reset")


def line(index: int) -> bytes:
    return b'{"id": "e%d", "index": %d, "actions": []}\n' % (index, index)


def test_an_export_that_breaks_resumes_after_its_last_whole_line() -> None:
    script = Script(
        [
            httpx.Response(200, stream=Broken([line(0), line(1), b'{"id": "e2", "ind'])),
            busy(503),
            httpx.Response(200, content=line(2) + line(3)),
        ]
    )
    got = [e["index"] for e in client(script).export_episodes("r", after=None)]
    assert got == [0, 1, 2, 3], "every episode once, in order"
    assert "after" not in script.requests[0].url.params
    assert [r.url.params["after"] for r in script.requests[1:]] == ["1", "1"]


def test_an_import_is_resent_whole_after_a_dropped_answer_and_a_busy_server() -> None:
    bodies: List[bytes] = []
    script = Script([httpx.ReadError("reset"), busy(503), httpx.Response(200, json={"imported": 2, "already_stored": 0, "transitions": 2})])

    def record(request: httpx.Request) -> httpx.Response:
        bodies.append(request.read())
        return script(request)

    c = qbatch.Client(
        "http://127.0.0.1:1",
        "qbatch_admin_x",
        transport=httpx.MockTransport(record),
        retry=RetryPolicy(first=0.001, longest=0.002, attempts=5),
    )
    episodes = [qbatch.Episode(states=[[0.0], [1.0]], actions=[0], costs=[0.5]) for _ in range(2)]
    assert c.import_episodes("r", iter(episodes))["imported"] == 2
    assert len(bodies) == 3 and len(set(bodies)) == 1, "every attempt sends the same lines"
    assert bodies[0].count(b"\n") == 2
    assert script.requests[0].headers["content-type"] == "application/x-ndjson"
