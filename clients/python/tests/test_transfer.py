"""Episodes out and in against a real qbatch-server: the export, the import retried after the
server is killed, the Minari round trip through ``qbatch export`` and ``qbatch import``, and
the arrays a d3rlpy example trains on."""

from __future__ import annotations

import json
import runpy
import sys
import threading
import types
import uuid
from pathlib import Path
from typing import Any, Dict, Iterator, List

import numpy as np
import pytest

import qbatch
from qbatch import minari_io
from qbatch.cli import main as qbatch_cli

from conftest import ADMIN, Server, serve
from robots import Walker, walker_spec

pytestmark = pytest.mark.server

minari = pytest.importorskip("minari")


def walk(seed: int, purpose: str = "explore", steps: int = 12) -> Dict[str, Any]:
    """An episode of the walker, with random pushes (or its controller for a baseline)."""
    robot = Walker(baseline=purpose == "baseline")
    robot.reset(seed)
    states: List[List[float]] = []
    actions: List[int] = []
    costs: List[float] = []
    terminal = False
    for _ in range(steps):
        states.append(list(robot.observe()))
        a = robot.baseline_action() if purpose == "baseline" else robot.rng.randrange(3)
        cost, terminal = robot.act(a)
        actions.append(int(a))
        costs.append(cost)
        if terminal:
            break
    states.append(list(robot.observe()))
    return {"id": str(uuid.uuid4()), "states": states, "actions": actions, "costs": costs,
            "terminal": terminal, "success": not terminal, "purpose": purpose}


def walks(n: int, start: int = 0) -> List[Dict[str, Any]]:
    return [walk(start + i, "baseline" if i % 4 == 3 else "explore") for i in range(n)]


def same_episodes(got: List[Dict[str, Any]], sent: List[Dict[str, Any]]) -> None:
    assert len(got) == len(sent)
    for g, s in zip(got, sent):
        for key in ("id", "actions", "terminal", "purpose", "success"):
            assert g[key] == s[key], (key, g, s)
        assert np.array_equal(np.float32(g["states"]), np.float32(s["states"]))
        assert np.array_equal(np.float32(g["costs"]), np.float32(s["costs"]))


@pytest.fixture
def other_server(server_binary: Path, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Server]:
    """A second server with a database of its own: the episode ids of the first are free there."""
    workdir = tmp_path / "other"
    workdir.mkdir()
    yield from serve(Server(server_binary, workdir), request)


@pytest.fixture
def datasets(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    path = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(path))
    return path


def new_run(admin: qbatch.Client) -> "tuple[str, str]":
    created = admin.create_run(spec=walker_spec(episodes_per_phase=10_000))
    return created["id"], created["agent_token"]


def test_the_export_is_the_runs_episodes_in_storage_order(server: Server, admin: qbatch.Client) -> None:
    run_id, token = new_run(admin)
    sent = walks(70)
    with qbatch.Client(server.base, token) as agent:
        agent.upload_episodes(run_id, sent)
    exported = list(admin.export_episodes(run_id))
    assert [e["index"] for e in exported] == list(range(70))
    assert exported == [admin.get_episode(run_id, e["id"]) for e in sent]
    assert [e["index"] for e in admin.export_episodes(run_id, after=64)] == list(range(65, 70))


def test_an_import_retried_after_the_server_is_killed_stores_each_episode_once(
    server: Server, admin: qbatch.Client
) -> None:
    run_id, _ = new_run(admin)
    sent = walks(3000)
    answers: Dict[str, Any] = {}

    def load() -> None:
        try:
            with qbatch.Client(server.base, ADMIN) as c:
                answers["first"] = c.import_episodes(run_id, sent)
        except BaseException as e:  # re-raised below
            answers["error"] = e

    t = threading.Thread(target=load, daemon=True)
    t.start()
    deadline = 30.0
    while t.is_alive() and admin.get_run(run_id)["episodes"] == 0 and deadline > 0:
        deadline -= 0.01
        threading.Event().wait(0.01)
    server.restart()  # SIGKILL mid-import: the client retries the whole body
    t.join(120)
    assert not t.is_alive(), "the import did not finish"
    if "error" in answers:
        raise answers["error"]
    first = answers["first"]
    assert first["imported"] + first["already_stored"] == len(sent)
    assert 0 < first["already_stored"] < len(sent), f"killed mid-import, then retried whole: {first}"
    again = admin.import_episodes(run_id, sent)
    assert again == {"imported": 0, "already_stored": len(sent), "transitions": 0}
    run = admin.get_run(run_id)
    assert run["episodes"] == len(sent)
    assert run["transitions"] == sum(len(e["actions"]) for e in sent)
    assert [e["id"] for e in admin.export_episodes(run_id)] == [e["id"] for e in sent]


def test_a_refused_line_is_named_and_the_lines_before_it_are_stored(admin: qbatch.Client) -> None:
    run_id, _ = new_run(admin)
    sent = walks(5)
    sent[3]["actions"][0] = 7
    with pytest.raises(qbatch.ApiError) as refused:
        admin.import_episodes(run_id, sent)
    assert refused.value.status == 400 and refused.value.field == "line 4.actions[0]"
    assert admin.get_run(run_id)["episodes"] == 3


def test_the_minari_round_trip_keeps_every_step_and_comes_back_as_the_same_episodes(
    server: Server, other_server: Server, admin: qbatch.Client, datasets: Path,
    capsys: pytest.CaptureFixture,
) -> None:
    run_id, token = new_run(admin)
    sent = walks(40)
    with qbatch.Client(server.base, token) as agent:
        agent.upload_episodes(run_id, sent)
    exported = list(admin.export_episodes(run_id))

    out = ["--admin-token", ADMIN, "export", "--server", server.base, "--run", run_id,
           "--minari", "qbatch/walker-v0"]
    assert qbatch_cli(out) == 0, capsys.readouterr().err
    assert "40 episodes" in capsys.readouterr().out

    dataset = minari.load_dataset("qbatch/walker-v0")
    run = admin.get_run(run_id)
    assert dataset.total_steps == run["transitions"]
    assert dataset.total_episodes == run["episodes"] == 40
    assert dataset.storage.metadata["qbatch"] == {"spec": run["spec"], "run_id": run_id}
    assert dataset.action_space.n == 3 and dataset.observation_space.shape == (2,)
    for data, e in zip(dataset.iterate_episodes(), exported):
        assert np.array_equal(data.observations, np.float32(e["states"]))
        assert np.array_equal(data.actions, e["actions"])
        assert np.array_equal(data.rewards, -np.float64(np.float32(e["costs"])))
        assert bool(data.terminations[-1]) == e["terminal"]
        assert bool(data.truncations[-1]) != e["terminal"]
        assert not data.terminations[:-1].any() and not data.truncations[:-1].any()

    with qbatch.Client(other_server.base, ADMIN) as other:
        dest, _ = new_run(other)
        load = ["--admin-token", ADMIN, "import", "--server", other_server.base, "--run", dest,
                "--minari", "qbatch/walker-v0"]
        assert qbatch_cli(load) == 0, capsys.readouterr().err
        assert "imported 40 episodes" in capsys.readouterr().out
        assert qbatch_cli(load) == 0
        assert "40 were already stored" in capsys.readouterr().out
        same_episodes(list(other.export_episodes(dest)), exported)
        assert other.get_run(dest)["transitions"] == run["transitions"]


def test_a_robots_logs_import_as_baseline_episodes_under_new_ids(
    admin: qbatch.Client, tmp_path: Path, capsys: pytest.CaptureFixture, server: Server
) -> None:
    source, token = new_run(admin)
    with qbatch.Client(server.base, token) as agent:
        agent.upload_episodes(source, walks(6))
    logs = tmp_path / "logs.ndjson"
    base = ["--server", server.base, "--admin-token", ADMIN]
    assert qbatch_cli(base + ["export", "--run", source, "--out", str(logs)]) == 0
    assert "exported 6 episodes" in capsys.readouterr().out
    assert len(logs.read_text().splitlines()) == 6

    dest, _ = new_run(admin)
    load = base + ["import", "--run", dest, str(logs), "--purpose", "baseline", "--new-ids"]
    assert qbatch_cli(load) == 0, capsys.readouterr().err
    assert qbatch_cli(load) == 0
    assert "0 episodes" in capsys.readouterr().out.splitlines()[-1]
    imported = list(admin.export_episodes(dest))
    assert {e["purpose"] for e in imported} == {"baseline"}
    originals = [json.loads(line) for line in logs.read_text().splitlines()]
    assert not {e["id"] for e in imported} & {e["id"] for e in originals}
    assert [e["states"] for e in imported] == [e["states"] for e in originals]

    # Without new ids the same episodes are another run's: refused, naming the first line.
    assert qbatch_cli(base + ["import", "--run", dest, str(logs)]) == 1
    assert "line 1" in capsys.readouterr().err
    assert qbatch_cli(base + ["import", "--run", dest, str(tmp_path / "none.ndjson")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_the_d3rlpy_arrays_are_one_row_per_transition(datasets: Path) -> None:
    sent = walks(9)
    spec = walker_spec()
    minari_io.to_minari(sent, spec, "qbatch/arrays-v0")
    back = list(minari_io.from_minari("qbatch/arrays-v0"))
    same_episodes(back, sent)
    arrays = minari_io.mdp_arrays(back)
    steps = sum(len(e["actions"]) for e in sent)
    assert {k: v.shape[0] for k, v in arrays.items()} == dict.fromkeys(arrays, steps)
    first = len(sent[0]["actions"])
    assert np.array_equal(arrays["observations"][:first], np.float32(sent[0]["states"][:-1]))
    assert np.array_equal(arrays["rewards"][:first], -np.float32(sent[0]["costs"]))
    ends = np.cumsum([len(e["actions"]) for e in sent]) - 1
    assert arrays["terminals"].sum() + arrays["timeouts"].sum() == len(sent)
    assert np.array_equal(arrays["terminals"][ends], [float(e["terminal"]) for e in sent])
    assert np.array_equal(arrays["timeouts"][ends], [float(not e["terminal"]) for e in sent])


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_a_dataset_without_qbatch_ids_gets_the_same_derived_ids_every_time(datasets: Path) -> None:
    from minari.data_collector import EpisodeBuffer

    observation_space, action_space = minari_io.spaces(walker_spec())
    rng = np.random.default_rng(0)
    buffers = [
        EpisodeBuffer(id=i, observations=rng.uniform(-1, 1, (4, 2)).astype(np.float32),
                      actions=np.array([0, 1, 2]), rewards=np.array([-0.1, -0.2, -0.3]),
                      terminations=np.array([False, False, True]), truncations=np.zeros(3, bool))
        for i in range(2)
    ]
    minari.create_dataset_from_buffers("other/logs-v0", buffers, observation_space=observation_space,
                                       action_space=action_space, data_format="hdf5")
    first = list(minari_io.from_minari("other/logs-v0", purpose="baseline"))
    assert [e["id"] for e in first] == [e["id"] for e in minari_io.from_minari("other/logs-v0")]
    assert len({e["id"] for e in first}) == 2
    assert first[0]["purpose"] == "baseline" and first[0]["terminal"] is True
    assert np.allclose(first[1]["costs"], [0.1, 0.2, 0.3])


def test_without_minari_the_error_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(qbatch.QbatchError, match=r"pip install 'qbatch\[minari\]'"):
        minari_io.to_minari(walks(1), walker_spec(), "qbatch/none-v0")


CQL_EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "cql_from_export.py"


def test_docs_python_md_shows_the_cql_example_verbatim() -> None:
    docs = (CQL_EXAMPLE.parents[3] / "docs" / "python.md").read_text()
    assert f"```python\n{CQL_EXAMPLE.read_text()}```\n" in docs


def test_the_cql_example_gives_d3rlpy_the_arrays_of_mdp_arrays(
    datasets: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    # d3rlpy needs PyTorch, too big to install here: a stand-in records what the example calls.
    sent = walks(7)
    minari_io.to_minari(sent, walker_spec(), "qbatch/cql-v0")
    calls: Dict[str, Any] = {}

    class MDPDataset:
        def __init__(self, **arrays: np.ndarray) -> None:
            calls["arrays"] = arrays

    class Learner:
        def fit(self, dataset: MDPDataset, n_steps: int, n_steps_per_epoch: int) -> None:
            calls["fit"] = (dataset, n_steps, n_steps_per_epoch)

        def save(self, path: str) -> None:
            calls["saved"] = path

        def predict(self, x: np.ndarray) -> np.ndarray:
            return np.zeros(len(x), dtype=np.int64)

    class DiscreteCQLConfig:
        def __init__(self, **config: Any) -> None:
            calls["config"] = config

        def create(self, device: Any) -> Learner:
            calls["device"] = device
            return Learner()

    d3rlpy = types.ModuleType("d3rlpy")
    d3rlpy.dataset = types.SimpleNamespace(MDPDataset=MDPDataset)  # type: ignore[attr-defined]
    d3rlpy.algos = types.SimpleNamespace(DiscreteCQLConfig=DiscreteCQLConfig)  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "d3rlpy", d3rlpy)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [str(CQL_EXAMPLE), "qbatch/cql-v0", "500"])

    runpy.run_path(str(CQL_EXAMPLE), run_name="__main__")

    expected = minari_io.mdp_arrays(sent)
    assert calls["arrays"].keys() == expected.keys()
    for key, value in expected.items():
        assert np.array_equal(calls["arrays"][key], value), key
    assert calls["arrays"]["actions"].dtype.kind == "i", "integer actions: d3rlpy's discrete case"
    assert calls["fit"][1:] == (500, 500) and calls["device"] is False
    assert calls["saved"] == "cql.d3"
    assert "greedy actions" in capsys.readouterr().out
