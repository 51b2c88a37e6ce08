"""qbatch: the Python client of the qbatch training service (``docs/python.md``).

Layout:

- :mod:`qbatch.client`: the HTTP API (runs, tokens, episodes, policies, assignment, deployment
  controls, metrics, events) with the retry rules of the Rust robot agent.
- :mod:`qbatch.errors`: :class:`ApiError` (the server's error envelope), :class:`Unreachable`
  and :class:`UntrustedCertificate`; :mod:`qbatch.tls`: the TLS context (``ca_cert``).
- :mod:`qbatch.retry`: exponential backoff with jitter, bounded.
- :mod:`qbatch.policy`: policy documents: canonical hash, checks, numpy evaluation, held
  decisions and exploration.
- :mod:`qbatch.deployment`: the run's deployment, ``assign`` and the episode plan.
- :mod:`qbatch.episode`, :mod:`qbatch.outbox`: recorded episodes and their durable outbox.
- :mod:`qbatch.sources`, :mod:`qbatch.uplink`: the runner's background threads (deployment and
  policies followed; episodes sent over the WebSocket or HTTP).
- :mod:`qbatch.runner`: the :class:`Robot` protocol and the robot runner.
- :mod:`qbatch.gym`, :mod:`qbatch.cli`: the ``qbatch-gym`` and ``qbatch`` commands.
"""

from .client import Client, PolicyFetch
from .deployment import Assignment, Deployment, assign
from .episode import Episode
from .errors import ApiError, QbatchError, Unreachable, UntrustedCertificate
from .outbox import Outbox
from .policy import GreedyPolicy, HeldDecision, PolicyDocument, PolicyError, verify_policy
from .retry import RetryPolicy
from .runner import Robot, Runner, RunnerConfig, run

__all__ = [
    "ApiError",
    "Assignment",
    "Client",
    "Deployment",
    "Episode",
    "GreedyPolicy",
    "HeldDecision",
    "Outbox",
    "PolicyDocument",
    "PolicyError",
    "PolicyFetch",
    "QbatchError",
    "RetryPolicy",
    "Robot",
    "Runner",
    "RunnerConfig",
    "Unreachable",
    "UntrustedCertificate",
    "assign",
    "run",
    "verify_policy",
]
__version__ = "0.1.0"
