"""Policy documents (format ``qbatch-policy``, version 1): decode, check, verify, evaluate.

A document is checked exactly as the Rust library checks it (``qbatch_core::PolicyDocument``):
the format; the content hash, recomputed from the canonical encoding of ``docs/protocol.md``
(:func:`content_hash`); that the layers chain from ``state_dim + len(actions[0])`` to one output
in every ensemble member alike; that every number is finite as an f32. :func:`verify_policy`
adds what the robot agent checks before running one: its size, the announced hash (``ETag``
or a WebSocket announcement), that it is a policy for the run's task spec, and that its
version does not go backwards.

:class:`GreedyPolicy` evaluates a verified document with numpy: Q̂(s, b) for every action b
(the mean over the ensemble's networks), and the action of **least** Q̂, the first on ties.
:class:`HeldDecision` holds each decision for the document's ``decision_cycles`` and
:class:`Explorer` adds the run's held ε-greedy exploration, as the Rust control loop does,
with the spec's ensemble exploration (``exploration.ensemble``: follow one member per episode,
or an optimism bonus from the members' spread) when it is set.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass
from typing import Any, Callable, List, Mapping, Optional, Sequence, Tuple

import numpy as np

FORMAT = "qbatch-policy"
FORMAT_VERSION = 1
#: Most control cycles one decision is held (``qbatch_core::spec::limits``).
MAX_DECISION_CYCLES = 100
#: Most networks in an ensemble.
MAX_ENSEMBLE = 16
#: Most bytes of a document accepted.
MAX_POLICY_BYTES = 4 * 1024 * 1024
#: The sigmoid's logit is clipped to this magnitude (as the library's).
SIGMOID_LOGIT_CLIP = 30.0
ACTIVATIONS = ("tanh", "sigmoid", "linear", "relu")


class PolicyError(Exception):
    """Why a document is refused. ``kind`` is one of ``decode``, ``format``, ``hash``,
    ``shape``, ``non_finite``, ``stale`` (the library's checks), ``too_large``,
    ``not_announced``, ``version_reused`` and ``wrong_version`` (the agent's)."""

    def __init__(self, kind: str, message: str) -> None:
        self.kind = kind
        super().__init__(message)


@dataclass(frozen=True)
class Layer:
    """One dense layer: ``weights`` of shape ``(outputs, inputs)`` (a row per unit), ``biases``
    of ``outputs``, as float32 exactly as on the wire."""

    inputs: int
    outputs: int
    activation: str
    weights: np.ndarray
    biases: np.ndarray


@dataclass(frozen=True)
class PolicyDocument:
    """A decoded document (not necessarily checked: :meth:`check` does that)."""

    format: str
    format_version: int
    task: str
    version: int
    state_dim: int
    actions: np.ndarray  # (count, features), float32
    offset: np.ndarray  # float32
    scale: np.ndarray  # float32
    layers: Tuple[Layer, ...]
    ensemble: Tuple[Tuple[Layer, ...], ...]
    decision_cycles: int
    content_hash: str

    @property
    def members(self) -> Tuple[Tuple[Layer, ...], ...]:
        """Every network: ``layers``, then the ensemble's further members."""
        return (self.layers,) + self.ensemble

    # -- decoding ----------------------------------------------------------------------

    @classmethod
    def decode(cls, body: bytes) -> "PolicyDocument":
        """Decodes and fully checks a document received as bytes (:meth:`check`)."""
        doc = cls.parse(body)
        doc.check()
        return doc

    @classmethod
    def parse(cls, body: bytes) -> "PolicyDocument":
        """Decodes a document without checking it. ``NaN``/``Infinity`` tokens are not JSON
        and are refused; numbers are read as the f32 the wire means."""
        try:
            raw = json.loads(body, parse_constant=_refuse_constant)
        except (ValueError, UnicodeDecodeError) as e:
            raise PolicyError("decode", f"the document does not decode: {e}") from None
        if not isinstance(raw, dict):
            raise PolicyError("decode", "the document does not decode: not a JSON object")
        return cls.from_json(raw)

    @classmethod
    def from_json(cls, raw: Mapping[str, Any]) -> "PolicyDocument":
        """The document of a decoded JSON object (not checked)."""
        d = _Reader(raw, "")
        scaling = _Reader(d.obj("input_scaling"), "input_scaling")
        ensemble_raw = raw.get("ensemble")
        ensemble: Tuple[Tuple[Layer, ...], ...] = ()
        if ensemble_raw is not None:
            members = d.array("ensemble")
            ensemble = tuple(
                _layers(_as_array(m, f"ensemble[{i}]"), f"ensemble[{i}]")
                for i, m in enumerate(members)
            )
        decision_cycles = 1 if raw.get("decision_cycles") is None else d.uint("decision_cycles", 32)
        return cls(
            format=d.string("format"),
            format_version=d.uint("format_version", 32),
            task=d.string("task"),
            version=d.uint("version", 64),
            state_dim=d.uint("state_dim", 64),
            actions=_matrix(d.array("actions"), "actions"),
            offset=_vector(scaling.array("offset"), "input_scaling.offset"),
            scale=_vector(scaling.array("scale"), "input_scaling.scale"),
            layers=_layers(d.array("layers"), "layers"),
            ensemble=ensemble,
            decision_cycles=decision_cycles,
            content_hash=d.string("content_hash"),
        )

    # -- the canonical hash ------------------------------------------------------------

    def digest(self) -> str:
        """``sha256:<hex>`` of the canonical encoding of everything but the hash field."""
        h = hashlib.sha256()
        u32 = struct.Struct("<I").pack
        f32s = lambda a: h.update(np.ascontiguousarray(a, dtype="<f4").tobytes())  # noqa: E731
        h.update(f"{self.format}/{self.format_version}\n".encode())
        task = self.task.encode()
        h.update(u32(len(task)))
        h.update(task)
        h.update(struct.pack("<Q", self.version))
        h.update(u32(self.state_dim & 0xFFFFFFFF))
        h.update(u32(self.actions.shape[0]))
        h.update(u32(self.actions.shape[1] if self.actions.shape[0] else 0))
        f32s(self.actions)
        h.update(u32(len(self.offset)))
        f32s(self.offset)
        f32s(self.scale)

        def layers(ls: Sequence[Layer]) -> None:
            h.update(u32(len(ls)))
            for layer in ls:
                h.update(u32(layer.inputs & 0xFFFFFFFF))
                h.update(u32(layer.outputs & 0xFFFFFFFF))
                name = layer.activation.encode()
                h.update(u32(len(name)))
                h.update(name)
                f32s(layer.weights)
                f32s(layer.biases)

        layers(self.layers)
        if self.decision_cycles != 1:
            h.update(b"decision_cycles")
            h.update(u32(self.decision_cycles & 0xFFFFFFFF))
        if self.ensemble:
            h.update(b"ensemble")
            h.update(u32(len(self.ensemble)))
            for member in self.ensemble:
                layers(member)
        return "sha256:" + h.hexdigest()

    # -- checks ------------------------------------------------------------------------

    def check(self) -> None:
        """The format, the hash, that every part fits together and every number is finite
        (in the library's order); raises :class:`PolicyError`."""
        if self.format != FORMAT or self.format_version != FORMAT_VERSION:
            raise PolicyError(
                "format", f"unsupported format {self.format}/{self.format_version}"
            )
        computed = self.digest()
        if computed != self.content_hash:
            raise PolicyError(
                "hash",
                f"content hash mismatch: stated {self.content_hash}, computed {computed}",
            )

        def shape(message: str) -> PolicyError:
            return PolicyError("shape", f"shape: {message}")

        if not 1 <= self.decision_cycles <= MAX_DECISION_CYCLES:
            raise shape(
                f"decision_cycles must be in [1, {MAX_DECISION_CYCLES}], got {self.decision_cycles}"
            )
        count, action_dim = self.actions.shape
        if count == 0 or action_dim == 0:
            raise shape("the action set is empty")
        input_dim = self.state_dim + action_dim
        if len(self.offset) != input_dim or len(self.scale) != input_dim:
            raise shape(f"input scaling must have {input_dim} entries")
        if not self.layers:
            raise shape("no layers")
        width = input_dim
        for i, layer in enumerate(self.layers):
            if layer.inputs != width or layer.outputs == 0:
                raise shape(
                    f"layer {i} takes {layer.inputs} inputs, the previous layer gives {width}"
                )
            if not _sized(layer):
                raise shape(f"layer {i} weights or biases do not match its size")
            width = layer.outputs
        if width != 1:
            raise shape("the last layer must have one output")
        if len(self.ensemble) + 1 > MAX_ENSEMBLE:
            raise shape(
                f"an ensemble has at most {MAX_ENSEMBLE} members, got {len(self.ensemble) + 1}"
            )
        for m, member in enumerate(self.ensemble):
            fits = len(member) == len(self.layers) and all(
                l.inputs == f.inputs
                and l.outputs == f.outputs
                and l.activation == f.activation
                and _sized(l)
                for l, f in zip(member, self.layers)
            )
            if not fits:
                raise shape(
                    f"ensemble member {m + 1} does not have the layers' sizes and activations"
                )
        if not np.isfinite(self.actions).all():
            raise PolicyError("non_finite", "non-finite value in actions")
        if not (np.isfinite(self.offset).all() and np.isfinite(self.scale).all()):
            raise PolicyError("non_finite", "non-finite value in input_scaling")
        for i, layer in enumerate(self.layers):
            if not (np.isfinite(layer.weights).all() and np.isfinite(layer.biases).all()):
                raise PolicyError("non_finite", f"non-finite value in layers[{i}]")
        for m, member in enumerate(self.ensemble):
            for i, layer in enumerate(member):
                if not (np.isfinite(layer.weights).all() and np.isfinite(layer.biases).all()):
                    raise PolicyError("non_finite", f"non-finite value in ensemble[{m}][{i}]")

    def verify(self, spec: Mapping[str, Any], current_version: Optional[int] = None) -> None:
        """:meth:`check`, and that this is a policy for the task ``spec`` (the run's spec, as
        ``GET /api/runs/{id}`` serves it: state size, actions, layer sizes, decision cycles,
        activations, number of networks) no older than ``current_version``."""
        self.check()
        task = TaskShape.of(spec)
        same_actions = self.actions.shape == task.actions.shape and bool(
            np.array_equal(self.actions, task.actions)
        )
        if self.state_dim != task.state_dim or not same_actions:
            raise PolicyError(
                "shape",
                f"shape: not a policy for the task {task.name}: state size or action set differ",
            )
        sizes = [self.layers[0].inputs] + [layer.outputs for layer in self.layers]
        if sizes != task.layer_sizes:
            raise PolicyError(
                "shape", f"shape: layer sizes {sizes}, the task needs {task.layer_sizes}"
            )
        if self.decision_cycles != task.decision_cycles:
            raise PolicyError(
                "shape",
                f"shape: the policy was learned deciding every {self.decision_cycles} cycles, "
                f"the task spec decides every {task.decision_cycles}",
            )
        if [layer.activation for layer in self.layers] != task.activations:
            raise PolicyError("shape", "shape: activations differ from the task's")
        if len(self.members) != task.ensemble:
            raise PolicyError(
                "shape",
                f"shape: the policy has {len(self.members)} networks, the task spec's "
                f"ensemble has {task.ensemble}",
            )
        if current_version is not None and self.version < current_version:
            raise PolicyError(
                "stale",
                f"version {self.version} is older than the version {current_version} in use",
            )


@dataclass(frozen=True)
class TaskShape:
    """What a policy must fit of a run's task spec."""

    name: str
    state_dim: int
    actions: np.ndarray
    layer_sizes: List[int]
    activations: List[str]
    decision_cycles: int
    ensemble: int
    max_steps: int
    epsilon: float
    hold_cycles: int
    #: ``exploration.ensemble`` as the spec has it (``{"mode": "follow_member"}`` or
    #: ``{"mode": "optimism", "kappa": κ}``), ``None`` for plain ε-greedy.
    ensemble_exploration: Optional[Mapping[str, Any]] = None

    @classmethod
    def of(cls, spec: Mapping[str, Any]) -> "TaskShape":
        """The shape of a task spec (``GET /api/runs/{id}``'s ``spec``); a spec that does not
        have the fields raises ``ValueError`` naming the field."""
        try:
            network = spec["network"]
            hidden = [int(h) for h in network["hidden"]]
            actions = np.asarray(spec["actions"], dtype=np.float32)
            if actions.ndim != 2:
                raise ValueError("actions: must be a list of feature lists of one length")
            state_dim = len(spec["state_bounds"])
            exploration = spec.get("exploration") or {}
            return cls(
                name=str(spec.get("name", "")),
                state_dim=state_dim,
                actions=actions,
                layer_sizes=[state_dim + actions.shape[1]] + hidden + [1],
                activations=_hidden_activations(network, len(hidden))
                + [str(network.get("output_activation", "sigmoid"))],
                decision_cycles=int(spec.get("decision_cycles", 1)),
                ensemble=int(network.get("ensemble", 1)),
                max_steps=int(spec["max_steps"]),
                epsilon=float(exploration.get("epsilon", 0.0)),
                hold_cycles=int(exploration.get("hold_cycles", 1)),
                ensemble_exploration=_ensemble_exploration(exploration.get("ensemble")),
            )
        except KeyError as e:
            raise ValueError(f"the task spec has no field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ValueError(f"the task spec does not have the expected shape: {e}") from None


def _hidden_activations(network: Mapping[str, Any], layers: int) -> List[str]:
    """Each hidden layer's activation: ``hidden_activations`` when the spec has it, otherwise
    ``hidden_activation`` for every layer."""
    per_layer = network.get("hidden_activations")
    if per_layer is None:
        return [str(network.get("hidden_activation", "tanh"))] * layers
    if len(per_layer) != layers:
        raise ValueError(f"network.hidden_activations: needs {layers} entries, got {len(per_layer)}")
    return [str(a) for a in per_layer]


def _ensemble_exploration(raw: Any) -> Optional[Mapping[str, Any]]:
    """``exploration.ensemble`` checked for its mode (the server validated the rest)."""
    if raw is None:
        return None
    if not isinstance(raw, dict) or raw.get("mode") not in ("follow_member", "optimism"):
        raise ValueError(f"exploration.ensemble: unknown mode {raw!r}")
    if raw["mode"] == "optimism":
        return {"mode": "optimism", "kappa": float(raw["kappa"])}
    return {"mode": "follow_member"}


def content_hash(body: bytes) -> str:
    """The canonical content hash of a document given as bytes (whatever its stated hash)."""
    return PolicyDocument.parse(body).digest()


def verify_policy(
    body: bytes,
    spec: Mapping[str, Any],
    current: Optional[Tuple[int, str]] = None,
    announced_hash: Optional[str] = None,
) -> PolicyDocument:
    """Checks a received document before a robot may run it, as the Rust agent does: its
    length; that it decodes; its hash; its shape against ``spec``; finite numbers; that its
    version is not older than ``current`` (the newest ``(version, content_hash)`` accepted so
    far); that its hash is ``announced_hash`` (the ``ETag`` or the announcement) when one was
    given; and that it does not reuse the current version with other content."""
    if len(body) > MAX_POLICY_BYTES:
        raise PolicyError(
            "too_large",
            f"the document has {len(body)} bytes, more than the {MAX_POLICY_BYTES} allowed",
        )
    doc = PolicyDocument.decode(body)
    doc.verify(spec, current[0] if current else None)
    if announced_hash is not None and announced_hash != doc.content_hash:
        raise PolicyError(
            "not_announced",
            f"the content hash {doc.content_hash} is not the announced {announced_hash}",
        )
    if current is not None and current[0] == doc.version and current[1] != doc.content_hash:
        raise PolicyError(
            "version_reused", f"version {doc.version} is already in use with other content"
        )
    return doc


# -- evaluation -------------------------------------------------------------------------


def _activate(name: str, z: np.ndarray) -> np.ndarray:
    if name == "tanh":
        return np.tanh(z)
    if name == "sigmoid":
        z = np.clip(z, -SIGMOID_LOGIT_CLIP, SIGMOID_LOGIT_CLIP)
        return 1.0 / (1.0 + np.exp(-z))
    if name == "relu":
        return np.maximum(z, 0.0)
    return z


class GreedyPolicy:
    """A checked document ready to decide: Q̂ of every action in one batched pass per network.

    The input of action b is ``state ++ actions[b]``, scaled ``(x − offset) · scale`` in f32
    as on the robot agent; the layers then run in float64 (``y = activation(W·x + b)``), and
    an ensemble's Q̂ is the mean of its networks' outputs. The Rust agent evaluates in f32
    with a rational tanh (error ≤ 5e-7), so Q-values agree within about 1e-6 and the chosen
    action agrees wherever the two best actions are further apart than that.
    """

    def __init__(self, document: PolicyDocument) -> None:
        document.check()
        self.document = document
        self.version = document.version
        self.decision_cycles = max(1, document.decision_cycles)
        self.state_dim = document.state_dim
        count = document.actions.shape[0]
        self.action_count = count
        k = self.state_dim
        self._state_offset = document.offset[:k]
        self._state_scale = document.scale[:k]
        scaled_actions = (document.actions - document.offset[k:]) * document.scale[k:]
        self._actions = scaled_actions.astype(np.float64)  # (count, features)
        self._members = [
            [
                (
                    layer.weights.astype(np.float64),
                    layer.biases.astype(np.float64),
                    layer.activation,
                )
                for layer in member
            ]
            for member in document.members
        ]

    @property
    def member_count(self) -> int:
        """The number of networks whose mean is Q̂."""
        return len(self._members)

    def q_values(self, state: Sequence[float]) -> np.ndarray:
        """Q̂(state, b) for every action b (float64)."""
        return self.member_q_values(state).mean(axis=0)

    def member_q_values(self, state: Sequence[float]) -> np.ndarray:
        """Every member's Q̂(state, b), shape ``(members, actions)`` (float64)."""
        s = np.asarray(state, dtype=np.float32).reshape(-1)
        if s.shape[0] != self.state_dim:
            raise ValueError(f"the state has {s.shape[0]} values, the policy takes {self.state_dim}")
        scaled = ((s - self._state_offset) * self._state_scale).astype(np.float64)
        x = np.hstack([np.broadcast_to(scaled, (self.action_count, self.state_dim)), self._actions])
        rows = []
        for member in self._members:
            h = x
            for weights, biases, activation in member:
                h = _activate(activation, h @ weights.T + biases)
            rows.append(h[:, 0])
        return np.stack(rows)

    def decide(self, state: Sequence[float]) -> int:
        """The index of the action of least Q̂ (the first on ties; a NaN is never chosen)."""
        return _least(self.q_values(state))

    def decide_member(self, state: Sequence[float], member: int) -> int:
        """The greedy action of one member alone."""
        return _least(self.member_q_values(state)[member])

    def decide_optimistic(self, state: Sequence[float], kappa: float) -> int:
        """The action of least ``mean − κ·spread`` over the members (spread: their population
        standard deviation), as the library's ``decide_optimistic``."""
        q = self.member_q_values(state)
        return _least(q.mean(axis=0) - kappa * q.std(axis=0))


def _least(values: np.ndarray) -> int:
    """The index of the least value (the first on ties; a NaN is never chosen)."""
    best, best_q = 0, math.inf
    for a, value in enumerate(values.tolist()):
        if value < best_q:
            best, best_q = a, value
    return best


class HeldDecision:
    """Holds each decision for ``cycles`` control cycles: the first cycle of a decision asks
    for a new action, the others repeat it. Make one per episode (or :meth:`restart`)."""

    def __init__(self, cycles: int) -> None:
        self.cycles = max(1, int(cycles))
        self._action = 0
        self._left = 0

    def restart(self) -> None:
        self._left = 0

    @property
    def deciding(self) -> bool:
        """Whether the next :meth:`action` makes a new decision."""
        return self._left == 0

    def action(self, decide: Callable[[], int]) -> int:
        if self._left == 0:
            self._action = decide()
            self._left = self.cycles
        self._left -= 1
        return self._action


class Explorer:
    """ε-greedy exploration whose random actions are held for ``hold_cycles`` decisions, as
    the library's ``Explorer``: asked once per decision; with no random action running, one
    starts with probability ε (uniform over the actions), else the greedy action is taken:
    the mean's, or with ``ensemble`` (a spec's ``exploration.ensemble``) the followed
    member's (drawn uniformly at the episode's first decision, before its ε draw) or the
    optimistic one. Make one per episode (or :meth:`restart`)."""

    def __init__(
        self,
        epsilon: float,
        hold_cycles: int = 1,
        ensemble: Optional[Mapping[str, Any]] = None,
    ) -> None:
        self.epsilon = float(epsilon)
        self.hold_cycles = max(1, int(hold_cycles))
        self.ensemble = ensemble
        self._action = 0
        self._left = 0
        self.member: Optional[int] = None

    def restart(self) -> None:
        self._left = 0
        self.member = None

    def decide(self, policy: GreedyPolicy, state: Sequence[float], rng: np.random.Generator) -> int:
        if self._left > 0:
            self._left -= 1
            return self._action
        mode = self.ensemble["mode"] if self.ensemble else None
        if mode == "follow_member" and self.member is None:
            self.member = int(rng.integers(policy.member_count))
        if self.epsilon > 0.0 and rng.random() < self.epsilon:
            self._action = int(rng.integers(policy.action_count))
            self._left = self.hold_cycles - 1
            return self._action
        if mode == "follow_member" and self.member is not None:
            return policy.decide_member(state, min(self.member, policy.member_count - 1))
        if mode == "optimism" and self.ensemble is not None:
            return policy.decide_optimistic(state, float(self.ensemble["kappa"]))
        return policy.decide(state)


# -- decoding helpers ---------------------------------------------------------------------


def _refuse_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


class _Reader:
    def __init__(self, raw: Any, at: str) -> None:
        if not isinstance(raw, dict):
            raise PolicyError("decode", f"the document does not decode: {at or 'the document'} must be an object")
        self.raw = raw
        self.at = at

    def _get(self, key: str) -> Any:
        if key not in self.raw:
            where = f"{self.at}." if self.at else ""
            raise PolicyError("decode", f"the document does not decode: missing field {where}{key}")
        return self.raw[key]

    def string(self, key: str) -> str:
        v = self._get(key)
        if not isinstance(v, str):
            raise PolicyError("decode", f"the document does not decode: {key} must be a string")
        return v

    def uint(self, key: str, bits: int) -> int:
        v = self._get(key)
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < (1 << bits):
            raise PolicyError(
                "decode", f"the document does not decode: {key} must be an integer in [0, 2^{bits})"
            )
        return v

    def array(self, key: str) -> List[Any]:
        return _as_array(self._get(key), f"{self.at}.{key}" if self.at else key)

    def obj(self, key: str) -> Any:
        return self._get(key)


def _as_array(v: Any, at: str) -> List[Any]:
    if not isinstance(v, list):
        raise PolicyError("decode", f"the document does not decode: {at} must be an array")
    return v


def _number(v: Any, at: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise PolicyError("decode", f"the document does not decode: {at} must be a number")
    return float(v)


def _vector(values: List[Any], at: str) -> np.ndarray:
    numbers = [_number(v, f"{at}[{i}]") for i, v in enumerate(values)]
    with np.errstate(over="ignore"):
        return np.asarray(numbers, dtype=np.float64).astype(np.float32)


def _matrix(rows: List[Any], at: str) -> np.ndarray:
    vectors = [_vector(_as_array(r, f"{at}[{i}]"), f"{at}[{i}]") for i, r in enumerate(rows)]
    width = len(vectors[0]) if vectors else 0
    if any(len(v) != width for v in vectors):
        raise PolicyError("shape", f"shape: {at} have different lengths")
    if not vectors:
        return np.zeros((0, 0), dtype=np.float32)
    return np.stack(vectors)


def _layers(raw: List[Any], at: str) -> Tuple[Layer, ...]:
    out = []
    for i, item in enumerate(raw):
        where = f"{at}[{i}]"
        r = _Reader(item, where)
        activation = r.string("activation")
        if activation not in ACTIVATIONS:
            raise PolicyError(
                "decode", f"the document does not decode: {where}.activation: unknown {activation!r}"
            )
        rows = [_vector(_as_array(row, f"{where}.weights[{j}]"), f"{where}.weights[{j}]") for j, row in enumerate(r.array("weights"))]
        inputs, outputs = r.uint("inputs", 64), r.uint("outputs", 64)
        if rows and all(len(row) == len(rows[0]) for row in rows):
            weights = np.stack(rows)
        else:
            weights = _Ragged(rows, inputs)  # type: ignore[assignment]
        out.append(Layer(inputs, outputs, activation, weights, _vector(r.array("biases"), f"{where}.biases")))
    return tuple(out)


class _Ragged(np.ndarray):
    """Weights whose rows differ in length: hashed row by row, refused by the shape check."""

    def __new__(cls, rows: List[np.ndarray], inputs: int) -> "_Ragged":
        flat = np.concatenate(rows) if rows else np.zeros(0, dtype=np.float32)
        obj = flat.astype(np.float32).view(cls)
        obj.rows = [len(r) for r in rows]  # type: ignore[attr-defined]
        return obj

    def __array_finalize__(self, obj: Any) -> None:
        self.rows = getattr(obj, "rows", None)  # type: ignore[attr-defined]


def _sized(layer: Layer) -> bool:
    w = layer.weights
    if isinstance(w, _Ragged):
        return False
    if w.ndim != 2:
        # No rows at all: fits only a layer of no units, which the chain check refuses.
        return layer.outputs == 0 and layer.biases.shape[0] == 0
    return w.shape == (layer.outputs, layer.inputs) and layer.biases.shape[0] == layer.outputs
