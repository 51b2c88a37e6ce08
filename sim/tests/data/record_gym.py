#!/usr/bin/env python3
"""Records trajectories of Gymnasium's CartPole-v1 and Acrobot-v1 for `sim/tests/gymnasium.rs`.

The Rust test starts the simulator's cart-pole and acrobot from each recorded start state,
replays the recorded actions and compares every next state, termination and truncation.
Run once, with Gymnasium from PyPI (the files in this directory were written by
gymnasium 1.4.0 and numpy 2.4.6):

    python3 -m venv /tmp/gym && /tmp/gym/bin/pip install gymnasium numpy
    /tmp/gym/bin/python sim/tests/data/record_gym.py

It writes `cartpole_v1.json` and `acrobot_v1.json` next to itself. Each holds the versions,
then per trajectory: a name, the seed of `reset`, the start state (Gymnasium's internal
float64 state, `env.unwrapped.state`, also as IEEE-754 bit patterns so that it is read back
exactly) and one line per step: the action `a`, the next internal state `s`, the reward `r`
and the `terminated` and `truncated` flags. The actions come from simple controllers with
random actions mixed in, so that trajectories fail, balance to the 500-step limit and reach
the acrobot's goal.
"""

import json
import struct
from pathlib import Path

import gymnasium as gym
import numpy as np

HERE = Path(__file__).resolve().parent


def bits(values):
    return [struct.unpack("<Q", struct.pack("<d", float(v)))[0] for v in values]


def record(env_id, name, seed, policy, random_share, rng_seed):
    env = gym.make(env_id)
    env.reset(seed=seed)
    rng = np.random.default_rng(rng_seed)
    start = [float(v) for v in env.unwrapped.state]
    steps = []
    while True:
        state = env.unwrapped.state
        if rng.random() < random_share:
            action = int(rng.integers(env.action_space.n))
        else:
            action = policy(state)
        _, reward, terminated, truncated, _ = env.step(action)
        steps.append(
            {
                "a": action,
                "s": [float(v) for v in env.unwrapped.state],
                "r": float(reward),
                "terminated": bool(terminated),
                "truncated": bool(truncated),
            }
        )
        if terminated or truncated:
            break
    env.close()
    return {"name": name, "seed": seed, "start": start, "start_bits": bits(start), "steps": steps}


def cartpole_feedback(kx, kv, ktheta, komega):
    return lambda s: int(kx * s[0] + kv * s[1] + ktheta * s[2] + komega * s[3] > 0)


def acrobot_pump(s):
    """Torque against the first link's swing: action 0 (-1 N·m) while it swings forward."""
    return 0 if s[2] > 0 else 2


def write(path, env_id, trajectories):
    head = {
        "gymnasium": gym.__version__,
        "numpy": np.__version__,
        "env": env_id,
    }
    lines = [json.dumps(head)[:-1] + ', "trajectories": [']
    for i, t in enumerate(trajectories):
        steps = t.pop("steps")
        lines.append(("  " if i == 0 else "  ,") + json.dumps(t)[:-1] + ', "steps": [')
        lines.extend(("    " if j == 0 else "    ,") + json.dumps(s) for j, s in enumerate(steps))
        lines.append("  ]}")
    lines.append("]}")
    path.write_text("\n".join(lines) + "\n")


def main():
    cartpole = "CartPole-v1"
    write(
        HERE / "cartpole_v1.json",
        cartpole,
        [
            record(cartpole, "random actions until the pole falls", 0, None, 1.0, 10),
            record(cartpole, "balanced to the 500-step limit", 1,
                   cartpole_feedback(0.5, 1.0, 10.0, 1.5), 0.1, 11),
            record(cartpole, "the pole held leaning right, the cart off the track", 2,
                   lambda s: int(10.0 * (s[2] - 0.04) + 1.5 * s[3] > 0), 0.05, 12),
        ],
    )
    acrobot = "Acrobot-v1"
    write(
        HERE / "acrobot_v1.json",
        acrobot,
        [
            record(acrobot, "random actions to the 500-step limit", 0, None, 1.0, 20),
            record(acrobot, "pumped up to the goal", 1, acrobot_pump, 0.2, 21),
        ],
    )


if __name__ == "__main__":
    main()
