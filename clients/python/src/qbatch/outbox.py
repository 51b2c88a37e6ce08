"""The outbox: every recorded episode on disk until the server acknowledged it.

The layout is the Rust agent's: one file per episode under ``<data-dir>/outbox/``, named
``<sequence>-<episode id>.json`` so a listing gives the recording order and the id the server
deduplicates on. A file is written under a temporary name (``.tmp-...``), fsynced, renamed into
place and the directory fsynced: after a crash or power loss an episode is either whole under
its final name or a temporary leftover (a recording that never finished, removed at the next
open). A file is deleted only after the server acknowledged the episode; one the server
refuses as invalid moves to ``<data-dir>/rejected/`` with the reason beside it, so it cannot
block the others.

``recorded.log`` (one episode id per line, appended after each outbox write) is the agent's
episode counter across restarts (:func:`episodes_recorded`), which its assignments follow.
"""

from __future__ import annotations

import json
import os
import re
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import List, Tuple, Union

from .episode import Episode

_SUFFIX = ".json"
_TMP_PREFIX = ".tmp-"
_NAME = re.compile(r"^(\d+)-([0-9a-fA-F-]{36})\.json$")


@dataclass(frozen=True, order=True)
class Entry:
    """A waiting episode: its recording order and its id."""

    seq: int
    id: str

    @property
    def file_name(self) -> str:
        return f"{self.seq:012d}-{self.id}{_SUFFIX}"

    @classmethod
    def parse(cls, name: str) -> "Entry | None":
        m = _NAME.match(name)
        if not m:
            return None
        try:
            return cls(int(m.group(1)), str(uuid.UUID(m.group(2))))
        except ValueError:
            return None


def _sync_dir(path: Path) -> None:
    """Makes a rename or unlink in ``path`` durable (POSIX: fsync the directory)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Outbox:
    """The durable store of recorded, unacknowledged episodes (safe to share between threads)."""

    def __init__(self, data_dir: Union[str, Path]) -> None:
        """Opens (creating) the outbox under ``data_dir``, removing half-written leftovers;
        :attr:`recovered` and :attr:`removed_partial` say what was found."""
        self.data_dir = Path(data_dir)
        self.dir = self.data_dir / "outbox"
        self.rejected_dir = self.data_dir / "rejected"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.rejected_dir.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self.recovered = 0
        self.removed_partial = 0
        max_seq = 0
        for item in os.listdir(self.dir):
            if item.startswith(_TMP_PREFIX):
                os.remove(self.dir / item)
                self.removed_partial += 1
            else:
                entry = Entry.parse(item)
                if entry is not None:
                    self.recovered += 1
                    max_seq = max(max_seq, entry.seq)
        if self.removed_partial:
            _sync_dir(self.dir)
        self._next_seq = max_seq + 1

    def put(self, episode: Episode) -> Entry:
        """Writes an episode durably: when this returns, it survives a crash or power loss."""
        with self._lock:
            entry = Entry(self._next_seq, episode.id)
            self._next_seq += 1
        data = json.dumps(episode.to_json(), allow_nan=False, separators=(",", ":")).encode()
        tmp = self.dir / f"{_TMP_PREFIX}{entry.file_name}"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.dir / entry.file_name)
        _sync_dir(self.dir)
        return entry

    def pending(self) -> List[Entry]:
        """The waiting episodes, oldest first."""
        entries = [e for e in (Entry.parse(n) for n in os.listdir(self.dir)) if e is not None]
        entries.sort()
        return entries

    def __len__(self) -> int:
        return len(self.pending())

    def load(self, entry: Entry) -> Episode:
        """Reads a waiting episode (``ValueError`` naming the file if it is not one)."""
        path = self.dir / entry.file_name
        try:
            return Episode.from_json(json.loads(path.read_bytes()))
        except ValueError as e:
            raise ValueError(f"outbox file {entry.file_name}: {e}") from None

    def remove(self, entry: Entry) -> None:
        """Deletes an acknowledged episode (a missing file counts as deleted)."""
        try:
            os.remove(self.dir / entry.file_name)
        except FileNotFoundError:
            return
        _sync_dir(self.dir)

    def reject(self, entry: Entry, reason: str) -> None:
        """Moves an episode the server refused to ``rejected/``, with the reason beside it."""
        (self.rejected_dir / f"{entry.file_name}.reason").write_text(reason)
        try:
            os.replace(self.dir / entry.file_name, self.rejected_dir / entry.file_name)
        except FileNotFoundError:
            return
        _sync_dir(self.dir)

    def rejected(self) -> List[Tuple[str, str]]:
        """The refused episodes' file names and reasons."""
        out = []
        for name in sorted(os.listdir(self.rejected_dir)):
            if name.endswith(".reason"):
                out.append((name[: -len(".reason")], (self.rejected_dir / name).read_text()))
        return out


def append_recorded(data_dir: Union[str, Path], episode_id: str) -> None:
    """Appends the episode's id to ``recorded.log`` as one line in a single write (and
    fsyncs it: the counter must not go back after a power loss)."""
    fd = os.open(Path(data_dir) / "recorded.log", os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, f"{episode_id}\n".encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def episodes_recorded(data_dir: Union[str, Path]) -> int:
    """The episodes recorded before: the complete lines of ``recorded.log``."""
    try:
        return (Path(data_dir) / "recorded.log").read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0
