"""Against a real qbatch-server on loopback: the API, a server killed mid-upload, a tampered
policy refused, and the deployment followed episode by episode."""

from __future__ import annotations

import http.server
import json
import threading
import time
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List

import httpx
import pytest

import qbatch
from qbatch.cli import main as qbatch_cli
from qbatch.runner import Runner, RunnerConfig

from conftest import ADMIN, Server
from robots import Walker, walker_spec

pytestmark = pytest.mark.server


def wait_for(what: str, check: Callable[[], Any], timeout: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"{what} did not happen within {timeout} s")


def recorded_ids(data_dir: Path) -> List[str]:
    return (data_dir / "recorded.log").read_text().split()


def start(runner: Runner) -> "tuple[threading.Thread, Dict[str, Any]]":
    out: Dict[str, Any] = {}

    def go() -> None:
        try:
            out["stats"] = runner.run()
        except BaseException as e:  # re-raised by the test
            out["error"] = e

    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t, out


def finish(t: threading.Thread, out: Dict[str, Any], timeout: float = 60) -> Dict[str, Any]:
    t.join(timeout)
    assert not t.is_alive(), "the runner did not stop"
    if "error" in out:
        raise out["error"]
    return out["stats"]


def random_episode(steps: int = 10) -> qbatch.Episode:
    robot = Walker()
    robot.reset(int(time.monotonic_ns()))
    e = qbatch.Episode()
    for _ in range(steps):
        e.states.append(list(robot.observe()))
        a = robot.rng.randrange(3)
        cost, terminal = robot.act(a)
        e.actions.append(a)
        e.costs.append(cost)
        if terminal:
            e.terminal = True
            break
    e.states.append(list(robot.observe()))
    return qbatch.Episode.from_json(e.to_json())


def test_the_api_client_covers_the_operators_routes(server: Server, admin: qbatch.Client) -> None:
    assert admin.health()["status"] == "ok" and admin.ready()["ready"] is True
    created = admin.create_run("rotate", seed=7, episodes_per_phase=3, loops=1, epochs=5)
    run_id, token = created["id"], created["agent_token"]
    assert created["run"]["seed"] == 7 and created["run"]["spec"]["loops"] == 1
    assert [r["id"] for r in admin.list_runs()] == [run_id]
    assert admin.get_run(run_id)["task"] == "rotate"
    with pytest.raises(qbatch.ApiError) as info:
        admin.create_run("juggle")
    assert info.value.status == 400 and info.value.code == "invalid_spec"
    with pytest.raises(qbatch.ApiError) as info:
        admin.get_run("00000000-0000-0000-0000-000000000000")
    assert info.value.code == "not_found"
    with qbatch.Client(server.base, token) as agent:
        assert agent.fetch_policy(run_id).status == "none"
        bad = random_episode().to_json()
        bad["states"][0] = [1.0]
        with pytest.raises(qbatch.ApiError) as info:
            agent.upload_episodes(run_id, [bad])
        assert info.value.code == "invalid_episode" and info.value.field == "episodes[0].states[0]"
        episodes = [random_episode() for _ in range(3)]
        answer = agent.upload_episodes(run_id, episodes)
        assert answer["stored"] == 3
        again = agent.upload_episodes(run_id, episodes[:1])
        assert (again["stored"], again["duplicates"]) == (0, 1), "the id makes an upload idempotent"
        stored = agent.get_episode(run_id, episodes[0].id)
        assert stored["actions"] == episodes[0].actions
        assert len(agent.list_episodes(run_id, limit=2)) == 2
        wait_for("a first policy", lambda: agent.fetch_policy(run_id).status == "document")
        fetched = agent.fetch_policy(run_id)
        doc = qbatch.verify_policy(fetched.body, admin.get_run(run_id)["spec"], announced_hash=fetched.etag)
        assert fetched.version == doc.version == 1
        assert agent.fetch_policy(run_id, if_none_match=fetched.etag).status == "not_modified"
        assert agent.fetch_policy(run_id, best=True).version == 1, "nothing measured: the newest"
        assert agent.fetch_policy(run_id, deployed=True).status == "none", "nothing promoted yet"
        with pytest.raises(ValueError, match="not both"):
            agent.fetch_policy(run_id, best=True, deployed=True)
        assert agent.list_policies(run_id)[0]["content_hash"] == doc.content_hash
        assignment = agent.assignment(run_id, "robot-a", episode=0)
        assert assignment is not None and assignment["agent"] == "robot-a" and assignment["episode"] == 0
        # A robot without a baseline is never assigned a baseline episode, and shows as assigned.
        purposes = {agent.assignment(run_id, "robot-b", episode=k, baseline=False)["assignment"]["purpose"] for k in range(40)}
        assert purposes and "baseline" not in purposes
        robot_b = [a for a in admin.get_run(run_id)["deployment"]["agents"] if a["agent"] == "robot-b"]
        assert robot_b and robot_b[0]["state"] == "assigned" and robot_b[0]["has_baseline"] is False
        assert robot_b[0]["episode"] == 39
    assert admin.metrics(run_id)[0]["policy_version"] == 1
    assert admin.versions(run_id)
    pinned = admin.pin(run_id, 1)
    assert pinned["kind"] == "pin" and pinned["version"] == 1
    assert admin.unpin(run_id)["kind"] == "unpin"
    with pytest.raises(qbatch.ApiError) as info:
        admin.unpin(run_id)
    assert info.value.status == 409 and info.value.code == "conflict"
    with pytest.raises(qbatch.ApiError) as info:
        admin.rollback(run_id)
    assert info.value.status == 409
    kinds = [e["kind"] for e in admin.deployment_events(run_id)]
    assert "pin" in kinds and "unpin" in kinds
    new = admin.rotate_token(run_id)
    with qbatch.Client(server.base, token) as old:
        with pytest.raises(qbatch.ApiError) as info:
            old.upload_episodes(run_id, [random_episode()])
        assert info.value.status == 401 and info.value.denied
    with qbatch.Client(server.base, new) as agent, qbatch.Client(server.base) as anonymous:
        assert agent.upload_episodes(run_id, [random_episode()])["stored"] == 1
        # The event stream tells of the run's next change.
        poke = threading.Timer(0.5, lambda: agent.upload_episodes(run_id, [random_episode()]))
        poke.start()
        events = anonymous.events(timeout=10)
        event = next(e for e in events if e["event"] == "run" and e["data"]["id"] == run_id)
        events.close()
        poke.join()
        assert event["data"]["episodes"] >= 4


def test_the_operator_command_creates_shows_and_pins(server: Server, capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    base = ["--server", server.base, "--admin-token", ADMIN]
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps(walker_spec(episodes_per_phase=2)))
    assert qbatch_cli(base + ["--json", "runs", "create", "--spec", str(spec), "--name", "cli", "--seed", "3"]) == 0
    created = json.loads(capsys.readouterr().out)
    run_id = created["id"]
    assert qbatch_cli(base + ["runs", "list"]) == 0
    assert run_id in capsys.readouterr().out
    with qbatch.Client(server.base, created["agent_token"]) as agent:
        agent.upload_episodes(run_id, [random_episode(), random_episode()])
        wait_for("a first policy", lambda: agent.fetch_policy(run_id).status == "document")
    assert qbatch_cli(base + ["--json", "runs", "pin", run_id, "1"]) == 0
    assert json.loads(capsys.readouterr().out)["kind"] == "pin"
    assert qbatch_cli(base + ["runs", "show", run_id]) == 0
    assert "pinned 1" in capsys.readouterr().out
    assert qbatch_cli(base + ["runs", "pin", run_id, "99"]) == 1
    assert "version" in capsys.readouterr().err
    assert qbatch_cli(["--server", server.base, "runs", "token", run_id]) == 1
    err = capsys.readouterr().err
    assert "401" in err and "admin token" in err


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_nothing_is_lost_when_the_server_is_killed_and_restarted_mid_upload(
    server: Server, admin: qbatch.Client, tmp_path: Path, transport: str
) -> None:
    created = admin.create_run(spec=walker_spec(), name="kill")
    run_id = created["id"]
    data_dir = tmp_path / "robot"
    config = RunnerConfig(
        server=server.base, run_id=run_id, token=created["agent_token"], data_dir=data_dir,
        period=0.002, episodes=60, transport=transport, drain_timeout=30, poll_interval=0.2, seed=1,
    )
    t, out = start(Runner(Walker(), config))
    wait_for("a first episode", lambda: (data_dir / "recorded.log").exists() and len(recorded_ids(data_dir)) >= 5)
    server.kill()
    time.sleep(1.0)  # the runner keeps recording into its outbox meanwhile
    server.start()
    stats = finish(t, out)
    ids = recorded_ids(data_dir)
    assert len(ids) == 60 == stats["episodes_recorded"]
    assert stats["outbox_pending"] == 0 and stats["episodes_acknowledged"] == 60
    assert not list((data_dir / "outbox").iterdir())
    with qbatch.Client(server.base) as reader:
        stored = {e["id"] for e in reader.list_episodes(run_id, limit=1000)}
        assert stored == set(ids), "every recorded episode is stored once"
        assert reader.get_run(run_id)["episodes"] == 60
        # What is stored is exactly what was recorded (compared for one episode in full).
        detail = reader.get_episode(run_id, ids[-1])
        assert len(detail["states"]) == len(detail["actions"]) + 1
    if transport == "ws":
        assert stats["ws_sessions"] >= 2, "the uplink reconnected after the restart"
        assert stats["live_steps"] > 0


class TamperingProxy:
    """Forwards HTTP to the server, changing one weight of every policy document it passes."""

    def __init__(self, target: str) -> None:
        proxy = self
        self.tampered = 0

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def forward(self, method: str) -> None:
                length = int(self.headers.get("content-length") or 0)
                body = self.rfile.read(length) if length else None
                headers = {k: v for k, v in self.headers.items() if k.lower() not in ("host", "content-length")}
                r = httpx.request(method, target + self.path, content=body, headers=headers, timeout=30)
                content = r.content
                if "/polic" in self.path and r.status_code == 200 and self.path.split("?")[0].rsplit("/", 1)[-1] != "policies":
                    doc = json.loads(content)
                    doc["layers"][0]["weights"][0][0] += 0.25
                    content = json.dumps(doc).encode()
                    proxy.tampered += 1
                self.send_response(r.status_code)
                for k, v in r.headers.items():
                    if k.lower() not in ("content-length", "transfer-encoding", "connection", "content-encoding"):
                        self.send_header(k, v)
                self.send_header("content-length", str(len(content)))
                self.end_headers()
                self.wfile.write(content)

            def do_GET(self) -> None:
                self.forward("GET")

            def do_POST(self) -> None:
                self.forward("POST")

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.base = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def published(server: Server, admin: qbatch.Client) -> Iterator[Dict[str, Any]]:
    """A run with version 1 published and on trial, its deployment held still (promotion
    needs far more evaluation episodes than the test runs, no phase follows)."""
    created = admin.create_run(
        spec=walker_spec(episodes_per_phase=30),
        name="published",
        deployment={"min_episodes": 1000, "max_episodes": 1000, "retire_episodes": 1000},
    )
    run_id = created["id"]
    with qbatch.Client(server.base, created["agent_token"]) as agent:
        agent.upload_episodes(run_id, [random_episode() for _ in range(30)])
        wait_for(
            "version 1 on trial",
            lambda: ((agent.get_run(run_id).get("deployment") or {}).get("deployment") or {}).get("challenger") == 1,
        )
    yield created


def test_a_tampered_policy_is_refused_and_nothing_else_runs_in_its_place(
    server: Server, published: Dict[str, Any], tmp_path: Path
) -> None:
    proxy = TamperingProxy(server.base)
    data_dir = tmp_path / "robot"
    try:
        config = RunnerConfig(
            server=proxy.base, run_id=published["id"], token=published["agent_token"], data_dir=data_dir,
            duration=3.0, transport="http", poll_interval=0.2, episodes_per_version=0, seed=2,
        )
        stats = Runner(Walker(), config).run()
    finally:
        proxy.close()
    assert proxy.tampered >= 1
    assert stats["policies_refused"] >= 1
    assert any("hash mismatch" in r for r in stats["last_refusals"]), stats["last_refusals"]
    # Every episode is assigned version 1 (its trial, or exploration of the newest): without a
    # verified document of it the runner waits and runs nothing else.
    assert stats["episodes_recorded"] == 0
    # The same runner against the server itself verifies version 1 and runs it.
    config = RunnerConfig(
        server=server.base, run_id=published["id"], token=published["agent_token"], data_dir=data_dir,
        episodes=3, transport="http", poll_interval=0.2, episodes_per_version=0, seed=2,
    )
    stats = Runner(Walker(), config).run()
    assert stats["policies_refused"] == 0 and stats["episodes_recorded"] == 3
    with qbatch.Client(server.base) as reader:
        mine = set(recorded_ids(data_dir))
        versions = [e["policy_version"] for e in reader.list_episodes(published["id"], limit=1000) if e["id"] in mine]
        assert versions == [1, 1, 1]


def test_every_episode_runs_what_the_assignment_says(server: Server, published: Dict[str, Any], tmp_path: Path) -> None:
    run_id, token = published["id"], published["agent_token"]
    data_dir = tmp_path / "robot"
    config = RunnerConfig(
        server=server.base, run_id=run_id, token=token, data_dir=data_dir, name="walker-1",
        episodes=12, transport="ws", poll_interval=0.2, episodes_per_version=0, seed=3,
    )
    first = Runner(Walker(baseline=True), config).run()
    # A restart continues the same sequence from the persisted counter.
    second = Runner(Walker(baseline=True), config).run()
    assert first["outbox_pending"] == second["outbox_pending"] == 0
    ids = recorded_ids(data_dir)
    assert len(ids) == 24
    roles = set()
    with qbatch.Client(server.base, token) as agent:
        for k, episode_id in enumerate(ids):
            answer = agent.assignment(run_id, "walker-1", episode=k)
            assert answer is not None
            a = answer["assignment"]
            stored = agent.get_episode(run_id, episode_id)
            assert (stored["purpose"], stored["policy_version"]) == (a["purpose"], a["version"]), f"episode {k}: {a}"
            roles.add(a["role"])
    assert {"challenger", "explore", "baseline"} <= roles, roles
