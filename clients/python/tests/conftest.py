"""Test fixtures: a real ``qbatch-server`` on loopback, restartable on the same port and database.

The binary is ``$QBATCH_SERVER_BIN``; when unset, it is built once with
``cargo build -p server --bin qbatch-server`` in the repository and taken from
``target/debug/qbatch-server``. Each server gets a fresh SQLite file in a temporary directory
and a fixed admin token; its log goes to that directory and is printed when a test fails.
A server given ``ca_cert`` serves HTTPS (its ``args`` name ``--tls-cert`` and ``--tls-key``)
and is asked for ``/readyz`` through that CA.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import Iterator, List, Optional

import httpx
import pytest

import qbatch
from qbatch.tls import ssl_context

ADMIN = "qbatch_admin_python_tests_5d1e"
REPO = Path(__file__).resolve().parents[3]


def _server_binary() -> Path:
    given = os.environ.get("QBATCH_SERVER_BIN")
    if given:
        path = Path(given)
        if not path.is_file():
            pytest.fail(f"QBATCH_SERVER_BIN={given} is not a file")
        return path
    built = subprocess.run(
        ["cargo", "build", "-p", "server", "--bin", "qbatch-server"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    if built.returncode != 0:
        pytest.fail("building qbatch-server failed:\n" + built.stderr[-4000:])
    return REPO / "target" / "debug" / "qbatch-server"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """One ``qbatch-server`` process on a fixed port and database."""

    def __init__(
        self,
        binary: Path,
        workdir: Path,
        args: Optional[List[str]] = None,
        ca_cert: Optional[Path] = None,
    ) -> None:
        self.binary = binary
        self.ca_cert = ca_cert
        self.workdir = workdir
        self.db = workdir / "server.sqlite"
        self.port = free_port()
        self.args = args or []
        self.starts = 0
        self.process: Optional[subprocess.Popen] = None

    @property
    def base(self) -> str:
        scheme = "https" if self.ca_cert else "http"
        return f"{scheme}://127.0.0.1:{self.port}"

    def start(self) -> None:
        self.starts += 1
        log = open(self.workdir / f"server-{self.starts}.log", "wb")
        self.process = subprocess.Popen(
            [
                str(self.binary),
                "--db",
                str(self.db),
                "--bind",
                f"127.0.0.1:{self.port}",
                "--admin-token",
                ADMIN,
                *self.args,
            ],
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "RUST_LOG": "info"},
        )
        log.close()
        verify = ssl_context(self.ca_cert) if self.ca_cert else True
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"qbatch-server exited at start:\n{self.logs()[-3000:]}")
            try:
                if httpx.get(f"{self.base}/readyz", timeout=1, verify=verify).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.05)
        raise RuntimeError(f"qbatch-server was not ready within 60 s:\n{self.logs()[-3000:]}")

    def kill(self) -> None:
        """SIGKILL, and reap."""
        if self.process is not None:
            self.process.kill()
            self.process.wait()
            self.process = None

    def stop(self) -> None:
        """SIGTERM, a clean exit (SIGKILL after 20 s)."""
        if self.process is not None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self.process = None

    def restart(self) -> None:
        self.kill()
        self.start()

    def logs(self) -> str:
        return "".join(
            (self.workdir / f"server-{i}.log").read_text(errors="replace")
            for i in range(1, self.starts + 1)
            if (self.workdir / f"server-{i}.log").exists()
        )


@pytest.fixture(scope="session")
def server_binary() -> Path:
    return _server_binary()


def serve(s: Server, request: pytest.FixtureRequest) -> Iterator[Server]:
    """Starts ``s`` for one test, prints its log if the test failed, kills it."""
    s.start()
    yield s
    failed = getattr(request.node, "rep_call", None)
    if failed is not None and failed.failed:
        print(f"--- server log ---\n{s.logs()[-6000:]}")
    s.kill()


@pytest.fixture
def server(server_binary: Path, tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Server]:
    yield from serve(Server(server_binary, tmp_path), request)


@pytest.hookimpl(tryfirst=True, hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo) -> Iterator[None]:
    outcome = yield
    report = outcome.get_result()  # type: ignore[attr-defined]
    setattr(item, f"rep_{report.when}", report)


@pytest.fixture
def admin(server: Server) -> Iterator[qbatch.Client]:
    with qbatch.Client(server.base, ADMIN) as c:
        yield c
