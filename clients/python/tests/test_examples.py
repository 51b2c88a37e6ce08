"""The example robot of docs/real-robot.md and docs/python.md runs as written against a real server."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import qbatch
from conftest import ADMIN, REPO, Server

EXAMPLE = REPO / "clients" / "python" / "examples" / "robot.py"


@pytest.mark.parametrize("doc", ["docs/real-robot.md", "docs/python.md"])
def test_the_docs_show_the_example_file_verbatim(doc: str) -> None:
    text = (REPO / doc).read_text()
    assert f"```python\n{EXAMPLE.read_text()}```\n" in text, f"{doc} no longer shows {EXAMPLE.name} as it is"


def test_the_example_file_is_under_60_lines() -> None:
    assert len(EXAMPLE.read_text().splitlines()) < 60


@pytest.mark.server
def test_the_example_robot_records_its_episodes_on_a_real_server(server: Server, admin: qbatch.Client, tmp_path: Path) -> None:
    env = {
        **os.environ,
        "QBATCH_SERVER": server.base,
        "QBATCH_ADMIN_TOKEN": ADMIN,
        "QBATCH_DATA_DIR": str(tmp_path / "cart-agent"),
        "EPISODES": "3",
    }
    env.pop("QBATCH_RUN", None)
    out = subprocess.run([sys.executable, str(EXAMPLE)], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    run_id, stats = lines[0]["run"], lines[-1]
    assert stats["episodes_recorded"] == 3 and stats["episodes_acknowledged"] == 3, stats
    episodes = admin.list_episodes(run_id)
    assert len(episodes) == 3
    assert admin.get_run(run_id)["spec"]["name"] == "cart"
