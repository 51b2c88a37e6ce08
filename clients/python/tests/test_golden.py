"""The Rust library's golden vectors (written by ``core/tests/python_golden.rs``): the same
content hash, the same chosen action on every state, held decisions and assignments alike."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import pytest

from qbatch.deployment import Deployment, assign
from qbatch.policy import GreedyPolicy, HeldDecision, PolicyDocument, content_hash, verify_policy

GOLDEN = Path(__file__).parent / "golden"
INDEX = json.loads((GOLDEN / "index.json").read_text())


def case(name: str) -> Dict[str, Any]:
    return json.loads((GOLDEN / f"{name}.cases.json").read_text())


def policy_bytes(name: str) -> bytes:
    return (GOLDEN / f"{name}.policy.json").read_bytes()


@pytest.mark.parametrize("name", INDEX["cases"])
def test_the_content_hash_is_the_libraries(name: str) -> None:
    c = case(name)
    body = policy_bytes(name)
    assert content_hash(body) == c["content_hash"]
    doc = PolicyDocument.decode(body)
    assert doc.content_hash == c["content_hash"]
    assert len(doc.members) == c["members"] and doc.decision_cycles == c["decision_cycles"]
    verify_policy(body, c["spec"], announced_hash=c["content_hash"])


@pytest.mark.parametrize("name", INDEX["cases"])
def test_every_chosen_action_is_the_libraries(name: str) -> None:
    c = case(name)
    policy = GreedyPolicy(PolicyDocument.decode(policy_bytes(name)))
    decisions: List[Dict[str, Any]] = c["decisions"]
    assert decisions, "golden states"
    for d in decisions:
        assert policy.decide(d["state"]) == d["action"], d["state"]
        assert np.allclose(policy.q_values(d["state"]), d["q_values"], atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", INDEX["cases"])
def test_held_decisions_repeat_the_libraries_actions(name: str) -> None:
    c = case(name)
    policy = GreedyPolicy(PolicyDocument.decode(policy_bytes(name)))
    held = HeldDecision(policy.decision_cycles)
    actions = [held.action(lambda s=s: policy.decide(s)) for s in c["held"]["states"]]
    assert actions == c["held"]["actions"]
    n = c["decision_cycles"]
    for start in range(0, len(actions), n):
        assert len(set(actions[start : start + n])) == 1


def test_every_assignment_is_the_libraries() -> None:
    golden = json.loads((GOLDEN / INDEX["assignments"]).read_text())
    checked = fell_back = 0
    for c in golden["cases"]:
        d = Deployment.from_json(c["deployment"])
        for s in c["slots"]:
            for episode, version, purpose, role in s["assignments"]:
                got = assign(d, s["slot"], episode).to_json()
                want = {"version": version, "purpose": purpose, "role": role}
                assert got == want, (c["name"], s["slot"], episode)
                checked += 1
            for episode, version, purpose, role in s["without_baseline"]:
                got = assign(d, s["slot"], episode).for_robot(d, False).to_json()
                want = {"version": version, "purpose": purpose, "role": role}
                assert got == want, (c["name"], s["slot"], episode, "without a baseline")
                fell_back += 1
    assert checked > 1000
    assert fell_back > 100
