"""``qbatch runs create --set``: the same reading as ``qbatch-server runs create --set``."""
import pytest

from qbatch.cli import _settings, main


def test_values_are_json_when_they_parse_and_dotted_keys_nest() -> None:
    body = _settings(
        ["episodes_per_phase=20", "rule=q-learning", "deployment.baseline_share=0",
         "exploration.epsilon=0.2", "hints=[]"],
        {"deployment": {"serving": "newest"}},
    )
    assert body == {
        "episodes_per_phase": 20,
        "rule": "q-learning",
        "deployment": {"serving": "newest", "baseline_share": 0},
        "exploration": {"epsilon": 0.2},
        "hints": [],
    }


@pytest.mark.parametrize(
    "pairs, given, words",
    [
        (["seed"], {}, "KEY=VALUE"),
        (["a..b=1"], {}, "field names joined by dots"),
        (["seed=2"], {"seed": 1}, "already given"),
        (["loops=2", "loops=3"], {}, "already given"),
        (["rule.x=1"], {"rule": "q-batch"}, "rule is not an object"),
    ],
)
def test_bad_settings_are_refused_by_name(pairs: list, given: dict, words: str) -> None:
    with pytest.raises(ValueError, match=words):
        _settings(pairs, given)


def test_a_refused_setting_exits_2_before_anything_is_sent(capsys: pytest.CaptureFixture[str]) -> None:
    # Port 9 (discard) on loopback: nothing may be sent, so nothing listening is needed.
    argv = ["--server", "http://127.0.0.1:9", "runs", "create", "--task", "rotate", "--seed", "1", "--set", "seed=2"]
    assert main(argv) == 2
    assert "--set seed: the field is already given" in capsys.readouterr().err
