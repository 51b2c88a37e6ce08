#!/usr/bin/env python3
"""Run ``qbatch-gym`` on one environment over several seeds and tabulate what the deployed version reaches.

Each seed gets its own ``qbatch-server`` on a free loopback port with a fresh SQLite file in a
temporary directory, and one ``qbatch-gym ENV --seed S --phases N --eval-starts E`` run against
it. Its per-phase JSON lines are written to ``OUT/ENV-seedS.csv``; the summary, one row per
seed, to ``OUT/ENV-summary.csv`` and as a Markdown table to ``OUT/ENV-summary.md`` (also
printed):

- ``first_phase``: the first phase whose deployed version's mean greedy return over the
  evaluation starts is at least ``--level`` (empty when none is);
- ``held``: the share of the later phases whose deployed version is still at the level (a
  phase without a deployed version counts as not holding);
- ``final_return``: the deployed version's mean return after the last phase;
- ``newest_first_phase``, ``newest_held``: the same for the newest version, what the learner
  produced whether or not it was deployed.

    gym_sweep.py CartPole-v1 --seeds 1-5 --phases 30 --level 195 --out docs/results/gym
    gym_sweep.py Acrobot-v1 --seeds 11-15 --level -100 -- --terminal-cost 0 --reward-range=-1:0

Arguments after ``--`` go to ``qbatch-gym`` (a value that starts with ``-`` takes the ``=``
form: ``--reward-range=-1:0``). ``--jobs`` runs that many seeds at once;
``--reuse`` takes a seed's phases from its CSV in ``--out`` when it holds all of them (a cut
sweep resumes; a summary is redrawn without running anything).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import httpx

ADMIN = "qbatch_admin_gym_sweep"
REPO = Path(__file__).resolve().parents[3]
COLUMNS = ["phase", "episodes", "newest_version", "deployed_version", "newest_return", "deployed_return", "best_return", "seconds"]


def seed_list(text: str) -> List[int]:
    """``1-5,11`` -> ``[1, 2, 3, 4, 5, 11]``."""
    seeds: List[int] = []
    for part in text.split(","):
        low, sep, high = part.partition("-")
        seeds.extend(range(int(low), int(high) + 1) if sep else [int(low)])
    return seeds


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(binary: Path, workdir: Path) -> "tuple[subprocess.Popen[bytes], str]":
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    with open(workdir / "server.log", "wb") as log:
        process = subprocess.Popen(
            [str(binary), "--db", str(workdir / "server.sqlite"), "--bind", f"127.0.0.1:{port}", "--admin-token", ADMIN],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"qbatch-server exited at start; see {workdir / 'server.log'}")
        try:
            if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                return process, base
        except httpx.TransportError:
            pass
        time.sleep(0.1)
    process.kill()
    raise RuntimeError("qbatch-server was not ready within 60 s")


def read_csv(path: Path) -> List[Dict[str, Any]]:
    """A seed's phases from its CSV (numbers as numbers, empty cells as None)."""
    with open(path, newline="") as f:
        return [{k: (float(v) if "." in v else int(v)) if v else None for k, v in row.items()} for row in csv.DictReader(f)]


def run_seed(args: argparse.Namespace, seed: int) -> List[Dict[str, Any]]:
    """One seed's phases, as printed by qbatch-gym (also written to its CSV)."""
    path = args.out / f"{args.env}-seed{seed}.csv"
    if args.reuse and path.is_file():
        phases = read_csv(path)
        if phases and int(phases[-1]["phase"]) >= args.phases:
            print(f"{args.env} seed {seed}: reusing {path}", file=sys.stderr, flush=True)
            return [p for p in phases if int(p["phase"]) <= args.phases]
    with tempfile.TemporaryDirectory(prefix="qbatch-gym-sweep-") as tmp:
        workdir = Path(tmp)
        server, base = start_server(args.server_bin, workdir)
        try:
            command = [
                sys.executable, "-m", "qbatch.gym", args.env,
                "--server", base, "--admin-token", ADMIN, "--seed", str(seed),
                "--phases", str(args.phases), "--eval-starts", str(args.eval_starts),
                "--data-dir", str(workdir / "agent"), *args.gym_args,
            ]
            phases = []
            # Written as the phases come, so a long sweep can be watched (and a cut one kept).
            with open(path, "w", newline="") as f, open(workdir / "gym.err", "w+") as err:
                writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
                writer.writeheader()
                gym = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=err, text=True)
                assert gym.stdout is not None
                for text in gym.stdout:
                    line = json.loads(text) if text.strip() else {}
                    if "phase" in line:
                        phases.append(line)
                        writer.writerow(line)
                        f.flush()
                code = gym.wait()
                err.seek(0)
                if code != 0:
                    raise RuntimeError(f"{args.env} seed {seed}: qbatch-gym exited {code}:\n{err.read()[-3000:]}")
        finally:
            server.terminate()
            server.wait(timeout=30)
    print(f"{args.env} seed {seed}: {len(phases)} phases in {phases[-1]['seconds'] if phases else 0} s -> {path}", file=sys.stderr, flush=True)
    return phases


def at_level(phase: Dict[str, Any], level: float, which: str = "deployed") -> bool:
    value = phase.get(f"{which}_return")
    return value is not None and float(value) >= level


def reach_and_hold(phases: Sequence[Dict[str, Any]], level: float, which: str) -> "tuple[Optional[int], Optional[float], int]":
    """The first phase whose ``which`` version is at the level, the share of the later phases
    still at it, and how many later phases there are."""
    first: Optional[int] = next((int(p["phase"]) for p in phases if at_level(p, level, which)), None)
    later = [p for p in phases if first is not None and int(p["phase"]) > first]
    held = sum(at_level(p, level, which) for p in later) / len(later) if later else None
    return first, None if held is None else round(held, 3), len(later)


def summarise(seed: int, phases: Sequence[Dict[str, Any]], level: float) -> Dict[str, Any]:
    first, held, later = reach_and_hold(phases, level, "deployed")
    # The newest version's figures say what the learner produced, apart from what was deployed.
    newest_first, newest_held, _ = reach_and_hold(phases, level, "newest")
    return {
        "seed": seed,
        "phases": len(phases),
        "first_phase": first,
        "held": held,
        "later_phases": later,
        "final_version": phases[-1].get("deployed_version") if phases else None,
        "final_return": phases[-1].get("deployed_return") if phases else None,
        "best_deployed_return": max((p["deployed_return"] for p in phases if p.get("deployed_return") is not None), default=None),
        "newest_first_phase": newest_first,
        "newest_held": newest_held,
    }


def cell(value: Any) -> str:
    return "-" if value is None else str(value)


def main(argv: Optional[Sequence[str]] = None) -> int:
    raw = list(sys.argv[1:] if argv is None else argv)
    gym_args: List[str] = []
    if "--" in raw:
        gym_args = raw[raw.index("--") + 1:]
        raw = raw[: raw.index("--")]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="the Gymnasium environment id, e.g. CartPole-v1")
    p.add_argument("--seeds", type=seed_list, default=seed_list("1-5"), help="e.g. 1-5 or 11-15,17 (default 1-5)")
    p.add_argument("--phases", type=int, default=30)
    p.add_argument("--eval-starts", type=int, default=100)
    p.add_argument("--level", type=float, required=True, help="the deployed version's mean return that counts as reached")
    p.add_argument("--within", type=int, default=30, help="the goal: the level reached by this phase (default 30)")
    p.add_argument("--hold", type=float, default=0.9, help="the goal: this share of the later phases holding it (default 0.9)")
    p.add_argument("--jobs", type=int, default=1, help="seeds run at once (default 1)")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "results" / "gym")
    p.add_argument("--reuse", action="store_true", help="take a seed's phases from its CSV in --out when it has all of them")
    p.add_argument("--tag", default="", help="appended to the summary's file name, e.g. --tag=-confirm")
    p.add_argument("--server-bin", type=Path, default=Path(os.environ.get("QBATCH_SERVER_BIN", REPO / "target" / "debug" / "qbatch-server")))
    args = p.parse_args(raw)
    args.gym_args = gym_args
    if not args.server_bin.is_file():
        p.error(f"no qbatch-server at {args.server_bin} (cargo build -p server --bin qbatch-server, or QBATCH_SERVER_BIN)")
    args.out.mkdir(parents=True, exist_ok=True)

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = list(pool.map(lambda s: (s, run_seed(args, s)), args.seeds))
    rows = [summarise(seed, phases, args.level) for seed, phases in results]

    summary = args.out / f"{args.env}-summary{args.tag}.csv"
    with open(summary, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)

    met = [r for r in rows if r["first_phase"] is not None and r["first_phase"] <= args.within and (r["held"] is None or r["held"] >= args.hold)]
    firsts = [r["first_phase"] for r in rows if r["first_phase"] is not None]
    helds = [r["held"] for r in rows if r["held"] is not None]
    out: List[str] = []
    out.append(f"{args.env}, level {args.level:g} (deployed version's mean return over {args.eval_starts} evaluation starts), {args.phases} phases; qbatch-gym {' '.join(gym_args) or '(defaults)'}")
    out.append("")
    out.append("| seed | first phase at level | later phases holding | final deployed version | its return | newest version: first phase, holding |")
    out.append("|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        held = "-" if r["held"] is None else f"{r['held']:.2f} ({round(r['held'] * r['later_phases'])}/{r['later_phases']})"
        newest = f"{cell(r['newest_first_phase'])}, {'-' if r['newest_held'] is None else format(r['newest_held'], '.2f')}"
        out.append(f"| {r['seed']} | {cell(r['first_phase'])} | {held} | {cell(r['final_version'])} | {cell(r['final_return'])} | {newest} |")
    out.append("")
    reached = f"{len(firsts)}/{len(rows)} seeds reach the level"
    if firsts:
        reached += f" (median phase {statistics.median(firsts):g}, worst {max(firsts)})"
    if helds:
        reached += f"; held in a median {statistics.median(helds):.2f} of later phases (worst {min(helds):.2f})"
    out.append(f"{reached}; goal (by phase {args.within}, held >= {args.hold:.0%}) met on {len(met)}/{len(rows)}.")
    text = "\n".join(out) + "\n"
    summary.with_suffix(".md").write_text(text)
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
