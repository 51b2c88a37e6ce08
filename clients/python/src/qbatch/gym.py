"""``qbatch-gym``: learn a Gymnasium environment with a discrete action space through the server.

The environment becomes a task spec (``docs/python.md``, "qbatch-gym"): the state is the
observation (a flat ``Box``); each state dimension's bounds come from the observation space
where they are finite, from ``--bound I=LOW:HIGH`` where given, and otherwise from random
rollouts (the range seen, widened by a quarter on each side). Each action index is one action,
its feature the index (two actions) or a one-hot vector (three or more). The cost of a cycle is
``step_cost · (high − r) / (high − low)`` for the reward ``r`` clipped to ``--reward-range``
``low:high``, plus ``--terminal-cost`` on the cycle that terminates the episode (gymnasium's
``terminated``; a truncation by the time limit costs nothing extra and is bootstrapped).

The command creates a run (with the admin token), or joins one (``--run``/``--token``), runs a
:class:`qbatch.runner.Runner` on the environment, which follows the run's deployment, and prints
one JSON line per training phase: the phase, the newest and the deployed version, and the mean
greedy return (the environment's own reward) of each over a fixed set of evaluation starts.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
import threading
import time
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from .client import Client
from .errors import QbatchError
from .policy import GreedyPolicy, HeldDecision, PolicyDocument, verify_policy
from .runner import Runner, RunnerConfig
from .tls import ssl_context


def _require_gymnasium() -> Any:
    try:
        import gymnasium
    except ImportError:
        raise SystemExit(
            "qbatch-gym needs gymnasium: pip install 'qbatch[gym]' (or pip install gymnasium)"
        ) from None
    return gymnasium


def _pair(text: str, what: str) -> Tuple[float, float]:
    try:
        low, high = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected LOW:HIGH, got {text!r}") from None
    if not (math.isfinite(low) and math.isfinite(high) and low < high):
        raise argparse.ArgumentTypeError(f"{what}: need finite LOW < HIGH, got {text!r}")
    return low, high


def _bound(text: str) -> Tuple[int, Tuple[float, float]]:
    index, sep, rest = text.partition("=")
    if not sep or not index.isdigit():
        raise argparse.ArgumentTypeError(f"--bound: expected I=LOW:HIGH, got {text!r}")
    return int(index), _pair(rest, "--bound")


class CostMap:
    """The documented cost of a cycle from the environment's reward."""

    def __init__(self, reward_range: Tuple[float, float], step_cost: float, terminal_cost: float) -> None:
        self.low, self.high = reward_range
        self.step_cost = step_cost
        self.terminal_cost = terminal_cost

    def __call__(self, reward: float, terminated: bool) -> float:
        r = min(max(float(reward), self.low), self.high)
        cost = self.step_cost * (self.high - r) / (self.high - self.low)
        return cost + (self.terminal_cost if terminated else 0.0)


class GymRobot:
    """A Gymnasium environment as a :class:`qbatch.runner.Robot`."""

    def __init__(self, env: Any, cost: CostMap) -> None:
        self.env = env
        self.cost = cost
        self._obs: Optional[np.ndarray] = None
        self.returns: List[float] = []
        self._return = 0.0

    def reset(self, seed: int) -> None:
        obs, _ = self.env.reset(seed=int(seed) % (2**32))
        self._obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        self._return = 0.0

    def observe(self) -> Sequence[float]:
        assert self._obs is not None, "reset() comes first"
        return self._obs.tolist()

    def act(self, action: int) -> Tuple[float, bool]:
        obs, reward, terminated, truncated, _ = self.env.step(int(action))
        self._obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        self._return += float(reward)
        if terminated or truncated:
            self.returns.append(self._return)
        # The spec's max_steps is at most the env's own limit, so a truncation is the step
        # limit: recorded as not terminal, the learner bootstraps it.
        return self.cost(reward, terminated), bool(terminated)


def observation_bounds(
    env: Any, given: Dict[int, Tuple[float, float]], rollouts: int, seed: int
) -> Tuple[List[Tuple[float, float]], Dict[int, str]]:
    """Each state dimension's bounds, and where each came from."""
    space = env.observation_space
    low = np.asarray(space.low, dtype=np.float64).reshape(-1)
    high = np.asarray(space.high, dtype=np.float64).reshape(-1)
    n = low.shape[0]
    for i in given:
        if i >= n:
            raise SystemExit(f"--bound {i}=...: the observation has {n} dimensions (0 to {n - 1})")
    bounds: List[Optional[Tuple[float, float]]] = [None] * n
    source: Dict[int, str] = {}
    f32max = float(np.finfo(np.float32).max) / 4
    for i in range(n):
        if i in given:
            bounds[i], source[i] = given[i], "flag"
        elif math.isfinite(low[i]) and math.isfinite(high[i]) and abs(low[i]) < f32max and abs(high[i]) < f32max and low[i] < high[i]:
            bounds[i], source[i] = (float(low[i]), float(high[i])), "space"
    missing = [i for i in range(n) if bounds[i] is None]
    if missing:
        seen = []
        env.action_space.seed(seed)
        for k in range(rollouts):
            obs, _ = env.reset(seed=seed + k)
            seen.append(np.asarray(obs, dtype=np.float64).reshape(-1))
            done = False
            while not done:
                obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
                seen.append(np.asarray(obs, dtype=np.float64).reshape(-1))
                done = terminated or truncated
        data = np.stack(seen)
        for i in missing:
            lo, hi = float(data[:, i].min()), float(data[:, i].max())
            span = max(hi - lo, 1e-3)
            bounds[i], source[i] = (lo - 0.25 * span, hi + 0.25 * span), "rollouts"
    return [b for b in bounds if b is not None], source


def task_spec(args: argparse.Namespace, env: Any) -> Tuple[Dict[str, Any], Dict[int, str]]:
    """The run's task spec for ``env``."""
    gymnasium = _require_gymnasium()
    if not isinstance(env.action_space, gymnasium.spaces.Discrete):
        raise SystemExit(f"{args.env}: the action space is {env.action_space}, qbatch-gym needs a Discrete one")
    if not isinstance(env.observation_space, gymnasium.spaces.Box) or len(env.observation_space.shape) != 1:
        raise SystemExit(f"{args.env}: the observation space is {env.observation_space}, qbatch-gym needs a flat Box")
    n = int(env.action_space.n)
    if n < 2 or n > 16:
        raise SystemExit(f"{args.env}: {n} actions; qbatch-gym handles 2 to 16")
    actions = [[float(a)] for a in range(n)] if n == 2 else [[1.0 if j == a else 0.0 for j in range(n)] for a in range(n)]
    bounds, source = observation_bounds(env, dict(args.bound), args.bound_rollouts, args.seed)
    limit = getattr(getattr(env, "spec", None), "max_episode_steps", None)
    max_steps = int(limit) if limit else 500
    if args.max_steps is not None:
        if args.max_steps < 1:
            raise SystemExit(f"--max-steps: must be at least 1, got {args.max_steps}")
        max_steps = min(max_steps, args.max_steps) if limit else args.max_steps
    hidden = [int(h) for h in args.hidden.split(",") if h.strip()]
    network: Dict[str, Any] = {
        "hidden": hidden,
        "hidden_activation": "tanh",
        "output_activation": "sigmoid",
        "init_scale": 1.0,
        "ensemble": args.ensemble,
    }
    if args.ensemble > 1:
        network["ensemble_fit"] = "rolling"
    spec = {
        "name": args.env[:64],
        "state_bounds": [{"low": lo, "high": hi} for lo, hi in bounds],
        "actions": actions,
        "network": network,
        "gamma": args.gamma,
        "rule": args.rule,
        "loops": args.loops,
        "epochs": args.epochs,
        "episodes_per_phase": args.episodes_per_phase,
        "hints": [],
        "exploration": {"epsilon": args.epsilon, "hold_cycles": 1},
        "fit_start": "fresh",
        "target_range": {"low": 0.005, "high": 0.995},
        "max_steps": min(max_steps, 10_000),
        "decision_cycles": args.decision_cycles,
    }
    return spec, source


def greedy_return(env_id: str, document: PolicyDocument, seeds: Sequence[int], max_steps: int) -> float:
    """The mean return of the document's greedy policy (held decisions) from each seed's start."""
    gymnasium = _require_gymnasium()
    env = gymnasium.make(env_id)
    policy = GreedyPolicy(document)
    total = 0.0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        held = HeldDecision(policy.decision_cycles)
        for _ in range(max_steps):
            state = np.asarray(obs, dtype=np.float64).reshape(-1).tolist()
            action = held.action(lambda: policy.decide(state))
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
    env.close()
    return total / len(seeds)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="qbatch-gym",
        description="Learn a Gymnasium environment with a discrete action space through a qbatch server.",
    )
    p.add_argument("env", help="the environment id, e.g. CartPole-v1")
    p.add_argument("--server", default="http://127.0.0.1:8080", help="the server's URL")
    p.add_argument("--ca-cert", metavar="FILE", help="CA certificates (PEM) to trust for an https:// server (or $QBATCH_CA_CERT)")
    p.add_argument("--admin-token", help="create a run with this admin token (or $QBATCH_ADMIN_TOKEN)")
    p.add_argument("--run", help="join this run instead of creating one (with --token)")
    p.add_argument("--token", help="the run's agent token (or $QBATCH_AGENT_TOKEN)")
    p.add_argument("--phases", type=int, default=20, help="stop after this many training phases (default 20)")
    p.add_argument("--timeout", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--target-return", type=float, default=None, help="stop once the deployed or newest version's mean greedy return reaches this")
    p.add_argument("--episodes-per-phase", type=int, default=10)
    p.add_argument("--loops", type=int, default=10)
    p.add_argument("--epochs", type=int, default=300)
    p.add_argument("--hidden", default="20,20", help="units per hidden layer, comma-separated (default 20,20)")
    p.add_argument("--ensemble", type=int, default=5, help="networks in the Q-function (rolling ensemble; default 5)")
    p.add_argument("--gamma", type=float, default=0.98)
    p.add_argument("--rule", default="q-batch", choices=["q-batch", "q-learning"])
    p.add_argument("--epsilon", type=float, default=0.1, help="exploration ε per decision (default 0.1)")
    p.add_argument("--decision-cycles", type=int, default=1)
    p.add_argument("--max-steps", type=int, default=None, help="the episode limit (default: the env's)")
    p.add_argument("--bound", type=_bound, action="append", default=[], metavar="I=LOW:HIGH", help="bounds of state dimension I (repeatable)")
    p.add_argument("--bound-rollouts", type=int, default=20, help="random episodes to estimate the other infinite bounds")
    p.add_argument("--reward-range", type=lambda t: _pair(t, "--reward-range"), default=(0.0, 1.0), metavar="LOW:HIGH")
    p.add_argument("--step-cost", type=float, default=0.01, help="the cost of a cycle at the lowest reward (default 0.01)")
    p.add_argument("--terminal-cost", type=float, default=1.0, help="added on a terminating cycle (default 1; 0 when termination is the goal)")
    p.add_argument("--serving", default="champion", choices=["champion", "newest"])
    p.add_argument("--min-episodes", type=int, default=10, help="evaluation episodes per side before a promotion (default 10)")
    p.add_argument("--eval-starts", type=int, default=10, help="evaluation starts per phase (default 10)")
    p.add_argument("--eval-seed", type=int, default=10_000, help="the first evaluation start's seed")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data-dir", default=None, help="the runner's data directory (default: a temporary one)")
    p.add_argument("--transport", default="auto", choices=["auto", "ws", "http"])
    p.add_argument("-v", "--verbose", action="store_true", help="log the runner's lines to stderr")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    import os

    args = parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr, format="%(asctime)s %(levelname)s %(message)s")
    gymnasium = _require_gymnasium()
    try:
        env = gymnasium.make(args.env)
    except Exception as e:  # gymnasium raises several kinds for an unknown or broken id
        raise SystemExit(f"cannot make {args.env}: {e}") from None
    try:
        return _learn(args, env, os.environ)
    except QbatchError as e:
        print(f"qbatch-gym: {e}", file=sys.stderr)
        return 1
    finally:
        env.close()


def _learn(args: argparse.Namespace, env: Any, environ: Mapping[str, str]) -> int:
    spec, source = task_spec(args, env)
    ca_cert = args.ca_cert or environ.get("QBATCH_CA_CERT")
    if ca_cert:
        try:
            ssl_context(ca_cert)
        except ValueError as e:
            raise SystemExit(f"qbatch-gym: --ca-cert: {e}") from None
    if args.run:
        token = args.token or environ.get("QBATCH_AGENT_TOKEN")
        if not token:
            raise SystemExit("--run needs --token (or $QBATCH_AGENT_TOKEN)")
        run_id = args.run
    else:
        admin_token = args.admin_token or environ.get("QBATCH_ADMIN_TOKEN")
        if not admin_token:
            raise SystemExit("creating a run needs --admin-token (or $QBATCH_ADMIN_TOKEN); or join one with --run and --token")
        with Client(args.server, admin_token, ca_cert=ca_cert) as admin:
            created = admin.create_run(
                spec=spec,
                name=f"gym {args.env}",
                seed=args.seed,
                deployment={"serving": args.serving, "baseline_share": 0.0, "min_episodes": args.min_episodes, "retire_episodes": min(6, args.min_episodes), "max_episodes": max(100, args.min_episodes)},
            )
        run_id, token = created["id"], created["agent_token"]
    print(json.dumps({"run": run_id, "env": args.env, "state_bounds": spec["state_bounds"], "bounds_from": {str(k): v for k, v in source.items()}, "actions": len(spec["actions"])}), flush=True)

    data_dir = args.data_dir or tempfile.mkdtemp(prefix="qbatch-gym-")
    robot = GymRobot(env, CostMap(args.reward_range, args.step_cost, args.terminal_cost))
    runner = Runner(
        robot,
        RunnerConfig(server=args.server, run_id=run_id, token=token, data_dir=data_dir, seed=args.seed, transport=args.transport, poll_interval=0.5, ca_cert=ca_cert),
    )
    outcome: Dict[str, Any] = {}

    def drive() -> None:
        try:
            outcome["stats"] = runner.run()
        except BaseException as e:  # reported by the main thread
            outcome["error"] = e

    thread = threading.Thread(target=drive, name="qbatch-gym-runner", daemon=True)
    thread.start()
    seeds = [args.eval_seed + i for i in range(args.eval_starts)]
    reader = Client(args.server, token, ca_cert=ca_cert)
    started = time.monotonic()
    seen_iterations = 0
    cache: Dict[int, Tuple[PolicyDocument, float]] = {}
    best = -math.inf
    try:
        while thread.is_alive():
            if args.timeout is not None and time.monotonic() - started > args.timeout:
                break
            time.sleep(0.25)
            run = reader.get_run(run_id)
            iterations = int(run.get("iterations") or 0)
            if iterations <= seen_iterations:
                continue
            seen_iterations = iterations
            line: Dict[str, Any] = {"phase": iterations, "episodes": run.get("episodes"), "newest_version": run.get("policy_version"), "deployed_version": run.get("deployed_version"), "seconds": round(time.monotonic() - started, 1)}
            for key in ("newest_version", "deployed_version"):
                v = line[key]
                if v is None:
                    line[key.replace("version", "return")] = None
                    continue
                if v not in cache:
                    fetched = reader.fetch_policy(run_id, v)
                    if fetched.status != "document":
                        continue
                    doc = verify_policy(fetched.body, run["spec"], announced_hash=fetched.etag)
                    cache[v] = (doc, greedy_return(args.env, doc, seeds, int(spec["max_steps"])))
                line[key.replace("version", "return")] = round(cache[v][1], 2)
                best = max(best, cache[v][1])
            line["best_return"] = round(best, 2) if best > -math.inf else None
            print(json.dumps(line), flush=True)
            if iterations >= args.phases or (args.target_return is not None and best >= args.target_return):
                break
    finally:
        runner.stop()
        thread.join(timeout=30)
        reader.close()
    if "error" in outcome:
        raise outcome["error"]
    return 0


if __name__ == "__main__":
    sys.exit(main())
