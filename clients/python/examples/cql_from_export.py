"""Trains d3rlpy's DiscreteCQL offline on a qbatch run's episodes, exported as a Minari dataset.

    pip install './clients/python[minari]' 'd3rlpy>=2,<3'     # d3rlpy brings PyTorch
    qbatch export --server http://127.0.0.1:8080 --run RUN --minari qbatch/rotate-v0
    python clients/python/examples/cql_from_export.py qbatch/rotate-v0 [STEPS]

The arrays come from ``qbatch.minari_io.mdp_arrays``: one row per transition (s_t, a_t,
r_{t+1} = -c_{t+1}), with d3rlpy's terminal and timeout flags on each episode's last row.
The trained Q-function is saved as ``cql.d3`` and its greedy action printed for a few states.
"""

import sys

import d3rlpy

from qbatch.minari_io import from_minari, mdp_arrays


def main(dataset_id: str, steps: int = 10_000) -> None:
    arrays = mdp_arrays(from_minari(dataset_id))
    dataset = d3rlpy.dataset.MDPDataset(
        observations=arrays["observations"],
        actions=arrays["actions"],
        rewards=arrays["rewards"],
        terminals=arrays["terminals"],
        timeouts=arrays["timeouts"],
    )
    cql = d3rlpy.algos.DiscreteCQLConfig(batch_size=256, gamma=0.98).create(device=False)
    cql.fit(dataset, n_steps=steps, n_steps_per_epoch=min(steps, 1_000))
    cql.save("cql.d3")
    states = arrays["observations"][:5]
    print("greedy actions of the first states:", cql.predict(states).tolist())


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 10_000)
