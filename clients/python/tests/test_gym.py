"""qbatch-gym learns CartPole-v1 through a real server (skipped without gymnasium)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from conftest import ADMIN, Server

gymnasium = pytest.importorskip("gymnasium")
pytestmark = [pytest.mark.server, pytest.mark.gym]

#: What "learns" means here: a version whose mean greedy return over the 10 evaluation starts
#: reaches this (random actions average about 22 on CartPole-v1, whose limit is 500; 195 was
#: CartPole-v0's "solved" level). Seed 1 reaches it at phase 3, under 5 s.
THRESHOLD = 195.0

#: Each phase's episodes run the newest version, so the collected batch is the same from run to
#: run. Under champion serving it depends on when each trial decides, and on a loaded machine
#: seed 1 sometimes kept a 150-step version as champion for all 12 phases; champion serving's pace
#: is measured by scripts/deployment-sweep, not here.
SERVING = "newest"


def test_qbatch_gym_learns_cartpole_through_the_server(server: Server) -> None:
    started = time.monotonic()
    out = subprocess.run(
        [
            sys.executable, "-m", "qbatch.gym", "CartPole-v1",
            "--server", server.base, "--admin-token", ADMIN,
            "--phases", "12", "--timeout", "90", "--target-return", str(THRESHOLD),
            "--episodes-per-phase", "10", "--loops", "4", "--epochs", "80",
            "--hidden", "16,16", "--ensemble", "4", "--seed", "1", "--serving", SERVING,
        ],
        capture_output=True,
        text=True,
        timeout=150,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    lines = [json.loads(line) for line in out.stdout.splitlines()]
    header, phases = lines[0], lines[1:]
    assert header["actions"] == 2 and len(header["state_bounds"]) == 4
    assert header["bounds_from"] == {"0": "space", "1": "rollouts", "2": "space", "3": "rollouts"}
    assert phases, out.stderr[-3000:]
    assert [p["phase"] for p in phases] == sorted({p["phase"] for p in phases})
    for p in phases:
        assert set(p) >= {"phase", "newest_version", "deployed_version", "newest_return", "deployed_return"}
    best = max(p["best_return"] for p in phases)
    assert best >= THRESHOLD, f"best mean greedy return {best} after {time.monotonic() - started:.0f} s: {phases}"
