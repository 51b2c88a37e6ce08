"""A complete robot: a cart on a line that should stop at 0 (state: position, velocity)."""
import json
import os
import random

import qbatch

SPEC = {
    "name": "cart", "state_bounds": [{"low": -1.2, "high": 1.2}, {"low": -0.5, "high": 0.5}],
    "actions": [[-1.0], [0.0], [1.0]],
    "network": {"hidden": [10, 10], "hidden_activation": "tanh", "output_activation": "sigmoid",
                "init_scale": 1.0},
    "gamma": 0.95, "rule": "q-batch", "loops": 5, "epochs": 100, "episodes_per_phase": 10,
    "hints": [], "exploration": {"epsilon": 0.1, "hold_cycles": 1}, "fit_start": "fresh",
    "target_range": {"low": 0.005, "high": 0.995}, "max_steps": 60,
}


class Cart:
    def reset(self, seed):                    # once per episode: a start situation
        self.x, self.v = random.Random(seed).uniform(-0.8, 0.8), 0.0

    def observe(self):                        # the state now
        return [self.x, self.v]

    def act(self, action):                    # push left, nothing, right: one 33 ms cycle
        self.v = max(-0.5, min(0.5, 0.8 * self.v + 0.05 * (action - 1)))
        self.x += self.v
        if abs(self.x) > 1.0:
            return 1.0, True                  # off the track: a failure, terminal
        return 0.01 * abs(self.x), False      # pay the distance from 0

    def success(self):                        # optional: did the episode reach the goal
        return abs(self.x) < 0.1 and abs(self.v) < 0.05

    def baseline_action(self):                # optional: the robot's own controller
        return 0 if self.x + 2 * self.v > 0 else 2


if __name__ == "__main__":
    server = os.environ.get("QBATCH_SERVER", "http://127.0.0.1:8080")
    if "QBATCH_RUN" in os.environ:            # join a run (and $QBATCH_AGENT_TOKEN) ...
        run_id, token = os.environ["QBATCH_RUN"], os.environ["QBATCH_AGENT_TOKEN"]
    else:                                     # ... or create one with the admin token
        with qbatch.Client(server, os.environ["QBATCH_ADMIN_TOKEN"]) as admin:
            created = admin.create_run(spec=SPEC, name="cart")
        run_id, token = created["id"], created["agent_token"]
        print(json.dumps({"run": run_id}), flush=True)
    stats = qbatch.run(Cart(), server=server, run_id=run_id, token=token,
                       data_dir=os.environ.get("QBATCH_DATA_DIR", "cart-agent"),
                       period=0.033, episodes=int(os.environ.get("EPISODES", "200")))
    print(json.dumps(stats))
