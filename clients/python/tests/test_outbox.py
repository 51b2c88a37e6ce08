"""The outbox keeps every episode on disk until it is acknowledged, across crashes."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from qbatch.episode import Episode
from qbatch.outbox import Outbox, append_recorded, episodes_recorded


def episode(steps: int) -> Episode:
    return Episode(
        states=[[float(i), 0.5] for i in range(steps + 1)],
        actions=[1] * steps,
        costs=[0.01] * steps,
        policy_version=3,
        success=True,
        purpose="evaluate",
    )


def test_a_written_episode_reads_back_identically_and_in_recording_order(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path)
    a, b = episode(3), episode(5)
    ea, eb = outbox.put(a), outbox.put(b)
    assert outbox.pending() == [ea, eb]
    loaded = outbox.load(ea)
    assert loaded.to_json() == Episode.from_json(a.to_json()).to_json()
    assert loaded.costs == [float(__import__("numpy").float32(0.01))] * 3
    assert outbox.load(eb).id == b.id


def test_an_episode_is_deleted_only_when_acknowledged(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path)
    a, b = outbox.put(episode(2)), outbox.put(episode(2))
    outbox.remove(a)
    assert outbox.pending() == [b]
    outbox.remove(a)  # a missing file counts as deleted
    outbox.remove(b)
    assert len(outbox) == 0


def test_a_restart_recovers_complete_episodes_and_drops_half_written_ones(tmp_path: Path) -> None:
    kept = episode(4)
    entry = Outbox(tmp_path).put(kept)
    # A crash between create and rename leaves only a temporary file.
    (tmp_path / "outbox" / ".tmp-000000000009-x.json").write_bytes(b'{"id": "trunc')
    outbox = Outbox(tmp_path)
    assert (outbox.recovered, outbox.removed_partial) == (1, 1)
    assert outbox.pending() == [entry]
    assert outbox.load(entry).id == kept.id
    # Sequence numbers continue after the recovered ones, so the order holds across restarts.
    nxt = outbox.put(episode(1))
    assert nxt.seq > entry.seq and outbox.pending()[-1] == nxt


def test_a_refused_episode_moves_aside_with_its_reason(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path)
    e = outbox.put(episode(1))
    outbox.reject(e, "409 conflict: different content")
    assert len(outbox) == 0
    [(name, reason)] = outbox.rejected()
    assert name == e.file_name and "conflict" in reason


def test_unrelated_files_in_the_outbox_are_ignored(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path)
    (tmp_path / "outbox" / "notes.txt").write_text("x")
    assert len(outbox) == 0


def test_a_corrupt_outbox_file_is_named_in_the_error(tmp_path: Path) -> None:
    outbox = Outbox(tmp_path)
    e = outbox.put(episode(2))
    (tmp_path / "outbox" / e.file_name).write_text('{"id": 1}')
    with pytest.raises(ValueError, match=e.file_name):
        outbox.load(e)


def test_the_episode_counter_is_the_number_of_complete_lines(tmp_path: Path) -> None:
    assert episodes_recorded(tmp_path) == 0
    append_recorded(tmp_path, "a")
    append_recorded(tmp_path, "b")
    with open(tmp_path / "recorded.log", "a") as f:
        f.write("half")
    assert episodes_recorded(tmp_path) == 2


def test_episodes_written_before_a_sigkill_are_all_there_afterwards(tmp_path: Path) -> None:
    # A child writes episodes as fast as it can and prints each id once put() returned; it is
    # killed mid-stream. Every id it printed must be whole in the outbox afterwards.
    src = Path(__file__).resolve().parents[1] / "src"
    child = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(
                f"""
                import sys
                sys.path.insert(0, {str(src)!r})
                from qbatch.episode import Episode
                from qbatch.outbox import Outbox
                outbox = Outbox({str(tmp_path)!r})
                while True:
                    e = Episode(states=[[0.1, 0.2]] * 201, actions=[0] * 200, costs=[0.5] * 200)
                    outbox.put(e)
                    print(e.id, flush=True)
                """
            ),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout is not None
    written = [child.stdout.readline().strip() for _ in range(30)]
    child.kill()
    child.wait()
    outbox = Outbox(tmp_path)
    ids = {e.id for e in outbox.pending()}
    assert set(written) <= ids, "an acknowledged write was lost"
    for entry in outbox.pending():
        assert outbox.load(entry).steps == 200
    assert not [n for n in os.listdir(tmp_path / "outbox") if n.startswith(".tmp-")]
