"""The Rust library's golden vectors (written by ``core/tests/python_golden.rs``): the same
content hash, the same chosen action on every state, held decisions and assignments alike."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List

import numpy as np
import pytest

from qbatch.deployment import Deployment, assign
from qbatch.policy import (
    Explorer,
    GreedyPolicy,
    HeldDecision,
    PolicyDocument,
    content_hash,
    verify_policy,
)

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


ENSEMBLES = [n for n in INDEX["cases"] if case(n)["members"] > 1]


@pytest.mark.parametrize("name", ENSEMBLES)
def test_member_and_optimistic_decisions_are_the_libraries(name: str) -> None:
    c = case(name)
    policy = GreedyPolicy(PolicyDocument.decode(policy_bytes(name)))
    golden = c["ensemble_exploration"]
    assert golden["members"] and golden["optimistic"]
    assert {d["member"] for d in golden["members"]} == set(range(c["members"]))
    for d in golden["members"]:
        assert policy.decide_member(d["state"], d["member"]) == d["action"], d
    changed = 0
    for d in golden["optimistic"]:
        assert policy.decide_optimistic(d["state"], d["kappa"]) == d["action"], d
        assert policy.decide(d["state"]) == d["greedy"], d
        changed += d["action"] != d["greedy"]
    assert changed > 0, "the bonus changes some decisions"


def test_an_exploring_episode_follows_one_member_the_library_s_way() -> None:
    name = ENSEMBLES[0]
    c = case(name)
    policy = GreedyPolicy(PolicyDocument.decode(policy_bytes(name)))
    states = [d["state"] for d in c["ensemble_exploration"]["members"]]
    by_state = {tuple(d["state"]): d for d in c["ensemble_exploration"]["members"]}
    explorer = Explorer(0.0, 1, {"mode": "follow_member"})
    rng = np.random.default_rng(3)
    followed = set()
    for _ in range(20):
        explorer.restart()
        chosen = [explorer.decide(policy, s, rng) for s in states]
        member = explorer.member
        assert member is not None
        followed.add(member)
        # Every golden state was written for some member; on those of the followed member the
        # explorer takes the library's action.
        for s, a in zip(states, chosen):
            if by_state[tuple(s)]["member"] == member:
                assert a == by_state[tuple(s)]["action"], (member, s)
    assert len(followed) > 1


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
