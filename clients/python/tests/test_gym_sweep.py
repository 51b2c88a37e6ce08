"""The sweep script's bookkeeping: seed lists, and what counts as reaching and holding the level."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from conftest import REPO


def _load() -> ModuleType:
    path = REPO / "clients" / "python" / "scripts" / "gym_sweep.py"
    spec = importlib.util.spec_from_file_location("gym_sweep", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["gym_sweep"] = module
    spec.loader.exec_module(module)
    return module


sweep = _load()


def phase(n: int, deployed: object, newest: object) -> dict:
    return {"phase": n, "deployed_version": None if deployed is None else n, "deployed_return": deployed, "newest_return": newest}


def test_seed_lists() -> None:
    assert sweep.seed_list("1-5") == [1, 2, 3, 4, 5]
    assert sweep.seed_list("11-13,17") == [11, 12, 13, 17]


def test_the_first_phase_at_the_level_and_the_share_of_later_phases_holding_it() -> None:
    phases = [phase(1, None, 50.0), phase(2, 60.0, 200.0), phase(3, 195.0, 120.0), phase(4, 194.9, 500.0), phase(5, None, 500.0), phase(6, 500.0, 500.0)]
    row = sweep.summarise(7, phases, 195.0)
    # Reached at phase 3; of phases 4 to 6 only 6 holds (a phase without a deployed version does not).
    assert (row["first_phase"], row["later_phases"], row["held"]) == (3, 3, round(1 / 3, 3))
    assert (row["final_return"], row["best_deployed_return"]) == (500.0, 500.0)
    assert (row["newest_first_phase"], row["newest_held"]) == (2, 0.75)


def test_a_seed_that_never_reaches_the_level() -> None:
    row = sweep.summarise(1, [phase(1, -300.0, -250.0), phase(2, -150.0, -120.0)], -100.0)
    assert row["first_phase"] is None and row["held"] is None and row["newest_first_phase"] is None


def test_csv_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "x.csv"
    path.write_text("phase,episodes,deployed_version,deployed_return\n1,10,,\n2,20,1,-99.5\n")
    assert sweep.read_csv(path) == [
        {"phase": 1, "episodes": 10, "deployed_version": None, "deployed_return": None},
        {"phase": 2, "episodes": 20, "deployed_version": 1, "deployed_return": -99.5},
    ]
