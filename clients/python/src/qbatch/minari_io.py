"""Episodes to and from `Minari <https://minari.farama.org>`_ datasets, the Farama Foundation's
offline-RL format, and to the arrays of d3rlpy's ``MDPDataset``.

An episode here is a dict as the export writes it (or an upload has it): ``states`` s_0..s_T,
``actions`` a_0..a_{T-1} (indices into the spec's action set), ``costs`` c_1..c_T, ``terminal``.
In Minari the same episode has the observations s_0..s_T, the actions, the rewards −c_1..−c_T
(a reward is a negated cost), ``terminations`` true only at the last step of a terminal episode
and ``truncations`` true only at the last step of one that is not. The dataset's observation
space is a ``Box`` of the spec's ``state_bounds``, its action space ``Discrete(len(actions))``;
its metadata keeps the run's spec and id under ``"qbatch"``, and each episode's metadata its
qbatch ``id``, ``purpose`` and ``success``, so :func:`from_minari` gives the episodes back
with the same ids. A display ``trace`` is not kept.

Minari is an optional extra (``pip install 'qbatch[minari]'``), imported when first used.
Datasets are written under ``$MINARI_DATASETS_PATH`` (``~/.minari/datasets`` by default).
"""

from __future__ import annotations

import uuid
import warnings
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional

import numpy as np

from .errors import QbatchError

JSON = Dict[str, Any]

#: The namespace of the ids given to Minari episodes that carry no qbatch id.
EPISODE_NAMESPACE = uuid.UUID("5b0e7f64-2c1d-4f0a-9a8e-6d2f1c3b4a59")


def _minari() -> Any:
    try:
        import minari
    except ImportError:
        raise QbatchError(
            "Minari datasets need the minari extra: pip install 'qbatch[minari]'"
        ) from None
    return minari


def spaces(spec: Mapping[str, Any]) -> "tuple[Any, Any]":
    """The observation space (a ``Box`` of the spec's state bounds) and the action space
    (``Discrete`` over the spec's action set) of a run's spec."""
    _minari()
    from gymnasium import spaces as gym_spaces

    bounds = spec["state_bounds"]
    low = np.array([b["low"] for b in bounds], dtype=np.float32)
    high = np.array([b["high"] for b in bounds], dtype=np.float32)
    return gym_spaces.Box(low, high, dtype=np.float32), gym_spaces.Discrete(len(spec["actions"]))


def to_minari(
    episodes: Iterable[Mapping[str, Any]],
    spec: Mapping[str, Any],
    dataset_id: str,
    *,
    run_id: Optional[str] = None,
    description: Optional[str] = None,
    author: Optional[str] = None,
) -> Any:
    """Writes ``episodes`` as the Minari dataset ``dataset_id`` (``namespace/name-v0``) and
    returns it (a ``minari.MinariDataset``). ``spec`` is the run's spec
    (``Client.get_run(run_id)["spec"]``), kept in the metadata with ``run_id``."""
    minari = _minari()
    from minari.data_collector import EpisodeBuffer

    observation_space, action_space = spaces(spec)
    buffers: List[Any] = []
    kept: List[JSON] = []
    for i, episode in enumerate(episodes):
        buffers.append(EpisodeBuffer(id=i, **_minari_steps(episode)))
        kept.append(_episode_metadata(episode))
    if not buffers:
        raise QbatchError("a Minari dataset needs at least one episode")
    with warnings.catch_warnings():
        # Minari warns of every optional field left out (a permalink, an email, an env).
        warnings.filterwarnings("ignore", category=UserWarning, module="minari")
        dataset = minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            observation_space=observation_space,
            action_space=action_space,
            algorithm_name="qbatch",
            author=author,
            description=description or f"qbatch run {run_id or ''}".strip(),
            data_format="hdf5",
        )
    dataset.storage.update_metadata({"qbatch": {"spec": dict(spec), "run_id": run_id}})
    dataset.storage.update_episode_metadata(kept, range(len(kept)))
    return dataset


def _minari_steps(episode: Mapping[str, Any]) -> JSON:
    states = np.asarray(episode["states"], dtype=np.float32)
    actions = np.asarray(episode["actions"], dtype=np.int64)
    costs = np.asarray(episode["costs"], dtype=np.float32)
    steps = len(actions)
    if steps == 0 or len(states) != steps + 1 or len(costs) != steps:
        raise QbatchError(
            f"episode {episode.get('id')}: needs T >= 1 actions and costs and T + 1 states, "
            f"got {steps} actions, {len(costs)} costs and {len(states)} states"
        )
    end = np.zeros(steps, dtype=bool)
    end[-1] = True
    terminal = bool(episode["terminal"])
    return {
        "observations": states,
        "actions": actions,
        "rewards": (-costs.astype(np.float64)),
        "terminations": end & terminal,
        "truncations": end & (not terminal),
    }


def _episode_metadata(episode: Mapping[str, Any]) -> JSON:
    kept: JSON = {"qbatch_id": str(episode["id"]), "purpose": episode.get("purpose", "explore")}
    if episode.get("success") is not None:
        kept["success"] = bool(episode["success"])
    return kept


def from_minari(dataset: Any, *, purpose: Optional[str] = None) -> Iterator[JSON]:
    """The episodes of a Minari dataset (a ``MinariDataset``, or the id of a local one) in the
    upload's shape, ready for ``Client.import_episodes``. The dataset needs a ``Discrete``
    action space (the indices of the run's action set). Each episode keeps its qbatch ``id``,
    ``purpose`` and ``success`` from its metadata; one without an id gets one derived from the
    dataset's id and the episode's index, the same at every call, so that importing the same
    dataset again stores nothing twice. ``purpose`` replaces every episode's purpose
    (``"baseline"`` for the logs of a robot's own controller)."""
    minari = _minari()
    from gymnasium import spaces as gym_spaces

    if isinstance(dataset, str):
        try:
            dataset = minari.load_dataset(dataset)
        except FileNotFoundError as e:
            raise QbatchError(f"{e} (MINARI_DATASETS_PATH names the datasets' folder)") from None
    if not isinstance(dataset.action_space, gym_spaces.Discrete):
        raise QbatchError(
            f"the dataset's action space is {dataset.action_space}: qbatch needs a Discrete one, "
            "the indices of the run's action set"
        )
    metadata = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    for kept, data in zip(metadata, dataset.iterate_episodes()):
        episode_id = kept.get("qbatch_id") or str(
            uuid.uuid5(EPISODE_NAMESPACE, f"{dataset.id}/{int(data.id)}")
        )
        rewards = np.asarray(data.rewards, dtype=np.float64)
        episode: JSON = {
            "id": str(episode_id),
            "states": np.asarray(data.observations, dtype=np.float32).tolist(),
            "actions": [int(a) for a in np.asarray(data.actions).reshape(-1)],
            "costs": (-rewards).astype(np.float32).tolist(),
            "terminal": bool(np.asarray(data.terminations)[-1]),
            "purpose": purpose or str(kept.get("purpose", "explore")),
        }
        if "success" in kept:
            episode["success"] = bool(kept["success"])
        yield episode


def mdp_arrays(episodes: Iterable[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
    """The arrays of d3rlpy's ``MDPDataset(observations, actions, rewards, terminals,
    timeouts)``: one row per transition (s_t, a_t, −c_{t+1}), the final state s_T of each
    episode left out (d3rlpy's layout); ``terminals`` is 1 on the last transition of a terminal
    episode, ``timeouts`` on the last of one that was cut."""
    observations: List[np.ndarray] = []
    actions: List[np.ndarray] = []
    rewards: List[np.ndarray] = []
    terminals: List[np.ndarray] = []
    timeouts: List[np.ndarray] = []
    for episode in episodes:
        steps = _minari_steps(episode)
        observations.append(steps["observations"][:-1])
        actions.append(steps["actions"])
        rewards.append(steps["rewards"].astype(np.float32))
        terminals.append(steps["terminations"].astype(np.float32))
        timeouts.append(steps["truncations"].astype(np.float32))
    if not observations:
        raise QbatchError("no episodes to convert")
    return {
        "observations": np.concatenate(observations),
        "actions": np.concatenate(actions),
        "rewards": np.concatenate(rewards),
        "terminals": np.concatenate(terminals),
        "timeouts": np.concatenate(timeouts),
    }
