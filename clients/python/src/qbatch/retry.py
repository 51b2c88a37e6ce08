"""Retry delays: exponential backoff with jitter, bounded, as the Rust robot agent's.

The n-th retry (from 0) waits a random time in ``[cap / 2, cap)`` with
``cap = min(longest, first * 2**n)``: by default 100 ms doubling up to 5 s, so many clients
reconnecting after a server restart spread out. A ``Retry-After`` from the server is a lower
bound on the wait. :class:`RetryPolicy` bounds the number of attempts of one request (the
runner's uplink, like the Rust agent's, never gives up and uses ``attempts=None``).
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Iterator, Optional


@dataclass(frozen=True)
class RetryPolicy:
    """How a request is retried.

    ``first``: the cap of the first retry's wait, seconds (> 0). ``longest``: the largest cap,
    seconds (>= ``first``). ``attempts``: most attempts of one request, the first included
    (>= 1), or ``None`` for no bound. ``max_retry_after``: a ``Retry-After`` longer than this
    many seconds is cut to it, so a confused proxy cannot park the client for hours.
    """

    first: float = 0.1
    longest: float = 5.0
    attempts: Optional[int] = 8
    max_retry_after: float = 60.0

    def __post_init__(self) -> None:
        if not self.first > 0:
            raise ValueError(f"first: must be above 0 seconds, got {self.first}")
        if not self.longest >= self.first:
            raise ValueError(f"longest: must be at least first ({self.first}), got {self.longest}")
        if self.attempts is not None and self.attempts < 1:
            raise ValueError(f"attempts: must be at least 1 or None, got {self.attempts}")
        if not self.max_retry_after >= 0:
            raise ValueError(f"max_retry_after: must be at least 0, got {self.max_retry_after}")

    def delays(self, rng: Optional[random.Random] = None) -> "Backoff":
        """The waits before each retry, in order."""
        return Backoff(self, rng or random.Random())

    @staticmethod
    def never() -> "RetryPolicy":
        """One attempt, no retry."""
        return RetryPolicy(attempts=1)


class Backoff(Iterator[float]):
    """The retry waits of one request (or of one connection's reconnects); :meth:`reset`
    starts over after a success."""

    def __init__(self, policy: RetryPolicy, rng: random.Random) -> None:
        self.policy = policy
        self.rng = rng
        self.retries = 0

    def __next__(self) -> float:
        cap = min(self.policy.longest, self.policy.first * (2.0 ** min(self.retries, 62)))
        self.retries += 1
        return cap / 2 + self.rng.random() * (cap / 2)

    def wait(self, retry_after: Optional[float] = None) -> float:
        """The next wait, at least ``retry_after`` (cut to the policy's ``max_retry_after``)."""
        delay = next(self)
        if retry_after is not None:
            delay = max(delay, min(retry_after, self.policy.max_retry_after))
        return delay

    def reset(self) -> None:
        self.retries = 0


def parse_retry_after(value: Optional[str]) -> Optional[float]:
    """Seconds of a ``Retry-After`` header given in seconds (the server's form); ``None`` for
    anything else."""
    if value is None:
        return None
    try:
        seconds = float(value.strip())
    except ValueError:
        return None
    return seconds if seconds >= 0 and seconds == seconds else None
