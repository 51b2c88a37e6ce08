"""A document that is not exactly what was published is refused, with the reason."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict

import pytest

from qbatch.policy import PolicyDocument, PolicyError, verify_policy

GOLDEN = Path(__file__).parent / "golden"
NAME = "dribble-ensemble"


def raw() -> Dict[str, Any]:
    return json.loads((GOLDEN / f"{NAME}.policy.json").read_bytes())


def spec() -> Dict[str, Any]:
    return json.loads((GOLDEN / f"{NAME}.cases.json").read_text())["spec"]


def encode(doc: Dict[str, Any]) -> bytes:
    return json.dumps(doc).encode()


def rehash(doc: Dict[str, Any]) -> Dict[str, Any]:
    doc["content_hash"] = PolicyDocument.from_json(doc).digest()
    return doc


def refusal(body: bytes, **kw: Any) -> PolicyError:
    with pytest.raises(PolicyError) as info:
        verify_policy(body, kw.pop("spec", spec()), **kw)
    return info.value


def test_the_unchanged_document_passes() -> None:
    doc = verify_policy(encode(raw()), spec())
    assert doc.version == raw()["version"]


@pytest.mark.parametrize(
    "where",
    ["weight", "bias", "member", "action", "scaling", "version", "task", "cycles"],
)
def test_a_tampered_document_fails_the_hash_check(where: str) -> None:
    d = raw()
    if where == "weight":
        d["layers"][1]["weights"][3][4] += 1e-3
    elif where == "bias":
        d["layers"][0]["biases"][0] = -d["layers"][0]["biases"][0]
    elif where == "member":
        d["ensemble"][-1][2]["biases"][0] += 1e-3
    elif where == "action":
        d["actions"][0][1] += 0.5
    elif where == "scaling":
        d["input_scaling"]["scale"][0] *= 2
    elif where == "version":
        d["version"] += 1
    elif where == "task":
        d["task"] = "rotate"
    elif where == "cycles":
        d["decision_cycles"] = 4
    assert refusal(encode(d)).kind == "hash"


def test_a_dropped_ensemble_member_fails_the_hash_check() -> None:
    d = raw()
    d["ensemble"].pop()
    assert refusal(encode(d)).kind == "hash"


def test_non_finite_numbers_are_refused_even_with_a_matching_hash() -> None:
    d = raw()
    d["layers"][0]["weights"][0][0] = 1e39  # finite in JSON, infinite as an f32
    err = refusal(encode(rehash(d)))
    assert err.kind == "non_finite" and "layers[0]" in str(err)
    text = encode(raw()).replace(b'"biases": [', b'"biases": [NaN, ', 1)
    assert b'NaN' in text
    assert refusal(text).kind == "decode"


def test_shapes_that_do_not_chain_are_refused() -> None:
    d = raw()
    d["ensemble"][0][1]["weights"].pop()
    assert refusal(encode(rehash(d))).kind == "shape"
    d = raw()
    d["layers"][1]["inputs"] += 1
    assert "layer 1" in str(refusal(encode(rehash(d))))


def test_a_policy_for_another_task_or_an_older_version_is_refused() -> None:
    body = encode(raw())
    other = dict(spec(), state_bounds=spec()["state_bounds"][:-1])
    assert refusal(body, spec=other).kind == "shape"
    fewer = dict(spec(), network=dict(spec()["network"], ensemble=3))
    assert "networks" in str(refusal(body, spec=fewer))
    held = dict(spec(), decision_cycles=1)
    assert "every 3 cycles" in str(refusal(body, spec=held))
    version = raw()["version"]
    assert refusal(body, current=(version + 1, "sha256:x")).kind == "stale"
    assert refusal(body, current=(version, "sha256:other")).kind == "version_reused"
    assert refusal(body, announced_hash="sha256:00").kind == "not_announced"


def test_unknown_formats_and_garbage_are_refused() -> None:
    d = raw()
    d["format_version"] = 2
    assert refusal(encode(d)).kind == "format"
    full = encode(raw())
    for cut in (0, 1, len(full) // 2, len(full) - 1):
        assert refusal(full[:cut]).kind == "decode"
    assert refusal(b" " * (4 * 1024 * 1024 + 1)).kind == "too_large"


def test_random_byte_flips_never_pass_with_other_content() -> None:
    import random

    full = (GOLDEN / f"{NAME}.policy.json").read_bytes()
    original = PolicyDocument.decode(full)
    rng = random.Random(99)
    for _ in range(200):
        b = bytearray(full)
        i = rng.randrange(len(b))
        b[i] ^= 1 << rng.randrange(8)
        try:
            doc = verify_policy(bytes(b), spec())
        except PolicyError:
            continue
        assert doc.digest() == original.digest(), f"a flip at byte {i} passed with other content"
