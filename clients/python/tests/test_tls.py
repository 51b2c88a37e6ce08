"""TLS against a real qbatch-server serving its own certificate (``--tls-cert``,
``--tls-key``), made by trustme for 127.0.0.1: the robot runner sends its episodes over HTTPS
and WSS with the CA (``ca_cert``), and with another CA the client, the runner and the ``qbatch``
command are refused at once with :class:`qbatch.UntrustedCertificate` naming the fix."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any, Dict, Iterator

import pytest
import trustme

import qbatch
from qbatch.cli import main as qbatch_cli
from qbatch.runner import Runner, RunnerConfig

from conftest import ADMIN, Server, serve
from robots import Walker, walker_spec

pytestmark = pytest.mark.server


def write_ca(ca: trustme.CA, path: Path) -> Path:
    ca.cert_pem.write_to_path(str(path))
    return path


@pytest.fixture
def tls_server(server_binary: Path, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Server]:
    ca = trustme.CA()
    issued = ca.issue_cert("127.0.0.1", "localhost")
    cert, key = tmp_path / "server.pem", tmp_path / "server.key"
    issued.private_key_pem.write_to_path(str(key))
    for i, pem in enumerate(issued.cert_chain_pems):
        pem.write_to_path(str(cert), append=i > 0)
    args = ["--tls-cert", str(cert), "--tls-key", str(key)]
    yield from serve(Server(server_binary, tmp_path, args, ca_cert=write_ca(ca, tmp_path / "ca.pem")), request)


def walker_run(server: Server) -> Dict[str, Any]:
    with qbatch.Client(server.base, ADMIN, ca_cert=server.ca_cert) as admin:
        return admin.create_run(spec=walker_spec(), name="tls")


def test_the_runner_sends_its_episodes_over_https_and_wss_with_the_ca(tls_server: Server, tmp_path: Path) -> None:
    assert "listening on https://127.0.0.1:" in tls_server.logs()
    created = walker_run(tls_server)
    data_dir = tmp_path / "robot"
    config = RunnerConfig(
        server=tls_server.base, run_id=created["id"], token=created["agent_token"], data_dir=data_dir,
        episodes=3, transport="ws", poll_interval=0.2, seed=1, ca_cert=tls_server.ca_cert,
    )
    out: Dict[str, Any] = {}
    t = threading.Thread(target=lambda: out.update(stats=Runner(Walker(), config).run()), daemon=True)
    t.start()
    t.join(60)
    assert not t.is_alive(), "the runner did not finish within 60 s"
    stats = out["stats"]
    assert stats["episodes_acknowledged"] == 3 and stats["ws_sessions"] >= 1, stats
    recorded = set((data_dir / "recorded.log").read_text().split())
    with qbatch.Client(tls_server.base, ca_cert=tls_server.ca_cert) as reader:
        assert {e["id"] for e in reader.list_episodes(created["id"])} == recorded


def test_another_ca_is_refused_at_once_naming_the_fix(
    tls_server: Server, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    created = walker_run(tls_server)
    other = write_ca(trustme.CA(), tmp_path / "other-ca.pem")
    expected = f"cannot verify the server's TLS certificate for {tls_server.base} ("

    started = time.monotonic()
    with pytest.raises(qbatch.UntrustedCertificate) as refused:
        qbatch.Client(tls_server.base, ADMIN, ca_cert=other).list_runs()
    assert time.monotonic() - started < 5, "refused without retrying"
    assert str(refused.value).startswith(expected), refused.value
    assert "--ca-cert FILE" in str(refused.value)

    config = RunnerConfig(
        server=tls_server.base, run_id=created["id"], token=created["agent_token"],
        data_dir=tmp_path / "robot", episodes=3, ca_cert=other,
    )
    with pytest.raises(qbatch.UntrustedCertificate, match="cannot verify the server's TLS certificate"):
        Runner(Walker(), config).run()

    assert qbatch_cli(["--server", tls_server.base, "--ca-cert", str(other), "runs", "list"]) == 1
    assert expected in capsys.readouterr().err
    assert qbatch_cli(["--server", tls_server.base, "--ca-cert", str(tls_server.ca_cert), "runs", "list"]) == 0


def test_an_unreadable_ca_file_is_refused_by_name(tmp_path: Path) -> None:
    missing = tmp_path / "missing.pem"
    with pytest.raises(ValueError, match="missing.pem: cannot read"):
        qbatch.Client("https://127.0.0.1:9", ca_cert=missing)
    empty = tmp_path / "empty.pem"
    empty.write_text("no certificate here\n")
    with pytest.raises(ValueError, match="empty.pem: not a PEM certificate file"):
        qbatch.Client("https://127.0.0.1:9", ca_cert=empty)
