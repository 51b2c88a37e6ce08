"""``qbatch``: the operator's commands (runs, tokens, deployment controls, reads).

    qbatch --server URL --admin-token T runs create --task rotate [--set KEY=VALUE ...]
    qbatch runs create --spec spec.json [--name N] [--seed S] [--deployment JSON]
    qbatch runs list | show RUN | token RUN | pin RUN VERSION | unpin RUN | rollback RUN
    qbatch runs metrics RUN | versions RUN | events RUN | policies RUN
    qbatch export --server URL --run ID [--after I] (--out FILE.ndjson | --minari DATASET_ID)
    qbatch import --server URL --run ID (FILE.ndjson | --minari DATASET_ID) [--purpose baseline] [--new-ids]

``export`` writes a run's episodes as the server's NDJSON export, or as a Minari dataset (the
``minari`` extra) with the run's spec in its metadata. ``import`` loads such a file or dataset
into a run (admin; idempotent by episode id, so a failed import is simply run again):
``--purpose`` gives every episode that purpose (a robot's logs of its own controller as
``baseline``), ``--new-ids`` gives each episode an id derived from the run and its own id
(needed to copy episodes between runs of one server, where ids are unique; the same at every
retry).

``--server``, ``--admin-token`` and ``--ca-cert`` (CA certificates trusted for an ``https://``
server) fall back to ``$QBATCH_SERVER``, ``$QBATCH_ADMIN_TOKEN`` and ``$QBATCH_CA_CERT`` (prefer
the environment for the token, so it stays out of the process list). Every command
prints a short human summary, or the server's JSON answer with ``--json``. A refusal prints the
server's error code and message and exits with status 1; bad arguments exit with status 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import uuid
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Sequence

from .client import Client
from .errors import ApiError, QbatchError


def _json_value(text: str, what: str) -> Any:
    try:
        return json.loads(text)
    except ValueError as e:
        raise SystemExit(f"qbatch: {what} is not JSON: {e}") from None


def _settings(pairs: List[str], body: Dict[str, Any]) -> Dict[str, Any]:
    """Applies ``--set KEY=VALUE`` pairs to ``body`` (the fields the flags gave), as
    ``qbatch-server runs create`` does: the value is JSON when it parses, else the text; a
    dotted key names a field inside an object (``deployment.baseline_share=0``); a field given
    twice is refused rather than replaced."""
    for pair in pairs:
        key, sep, text = pair.partition("=")
        path = key.split(".")
        if not sep or any(not name.strip() for name in path):
            raise ValueError(f"--set expects KEY=VALUE with a key of field names joined by dots, got {pair!r}")
        try:
            value = json.loads(text)
        except ValueError:
            value = text  # a bare word, e.g. --set rule=q-learning
        target = body
        for depth, name in enumerate(path[:-1]):
            target = target.setdefault(name, {})
            if not isinstance(target, dict):
                raise ValueError(f"--set {key}: {'.'.join(path[: depth + 1])} is not an object")
        if path[-1] in target:
            raise ValueError(f"--set {key}: the field is already given (by a flag or another --set)")
        target[path[-1]] = value
    return body


def _summary(run: Dict[str, Any]) -> str:
    trainer = run.get("trainer") or {}
    return (
        f"{run.get('id')}  {run.get('name')!s:<16} task {run.get('task')}, {run.get('episodes')} episodes, "
        f"{run.get('iterations')} iterations, newest v{run.get('policy_version')}, "
        f"deployed v{run.get('deployed_version')}, trainer {trainer.get('state')}"
    )


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="qbatch", description="Operate a qbatch server.")
    p.add_argument("--server", default=os.environ.get("QBATCH_SERVER", "http://127.0.0.1:8080"))
    p.add_argument("--admin-token", default=None, help="the admin token (default $QBATCH_ADMIN_TOKEN)")
    p.add_argument(
        "--ca-cert",
        default=os.environ.get("QBATCH_CA_CERT"),
        metavar="FILE",
        help="CA certificates (PEM) to trust for an https:// server, besides the platform's (default $QBATCH_CA_CERT)",
    )
    p.add_argument("--json", action="store_true", help="print the server's JSON answers")
    sub = p.add_subparsers(dest="group", required=True)
    runs = sub.add_parser("runs", help="runs and their deployment").add_subparsers(dest="command", required=True)
    create = runs.add_parser("create", help="create a run (admin); prints its id and agent token")
    what = create.add_mutually_exclusive_group(required=True)
    what.add_argument("--task", help="a built-in task: rotate, dribble or pass")
    what.add_argument("--spec", type=Path, help="a file holding a full task spec (JSON)")
    create.add_argument("--name")
    create.add_argument("--rule", choices=["q-batch", "q-learning"])
    create.add_argument("--preset", choices=["ensemble", "paper", "nfq2"])
    create.add_argument("--seed", type=int)
    create.add_argument("--deployment", help='deployment settings as JSON, e.g. \'{"baseline_share": 0}\'')
    create.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="set a field of the request (with --task; dotted keys nest, e.g. deployment.baseline_share=0)")
    runs.add_parser("list", help="every run")
    for name, text in [
        ("show", "one run's summary"),
        ("token", "issue a new agent token (admin); the old one stops working"),
        ("unpin", "remove the pin (admin)"),
        ("rollback", "make the previous champion the champion again (admin)"),
        ("metrics", "the learning curve"),
        ("versions", "every version measured per purpose"),
        ("events", "the deployment events"),
        ("policies", "the published versions"),
    ]:
        runs.add_parser(name, help=text).add_argument("run")
    pin = runs.add_parser("pin", help="deploy one version to every agent (admin)")
    pin.add_argument("run")
    pin.add_argument("version", type=int)
    export = sub.add_parser("export", help="a run's episodes to an NDJSON file or a Minari dataset")
    _connection(export)
    export.add_argument("--run", required=True)
    export.add_argument("--after", type=int, help="only the episodes with an index above this one")
    out = export.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", type=Path, metavar="FILE", help="the NDJSON file to write")
    out.add_argument("--minari", metavar="DATASET_ID", help="the Minari dataset to create (under $MINARI_DATASETS_PATH)")
    load = sub.add_parser("import", help="episodes from an NDJSON file or a Minari dataset into a run (admin)")
    _connection(load)
    load.add_argument("--run", required=True)
    source = load.add_mutually_exclusive_group(required=True)
    source.add_argument("file", nargs="?", type=Path, help="an NDJSON file, one episode per line, as an export writes it")
    source.add_argument("--minari", metavar="DATASET_ID", help="a local Minari dataset")
    load.add_argument("--purpose", choices=["explore", "baseline"], help="give every episode this purpose")
    load.add_argument("--new-ids", action="store_true", help="derive new episode ids from the run and the old ids")
    return p


def _connection(command: argparse.ArgumentParser) -> None:
    """The connection options, also accepted after the command (``qbatch export --server URL``)."""
    command.add_argument("--server", default=argparse.SUPPRESS)
    command.add_argument("--admin-token", default=argparse.SUPPRESS)
    command.add_argument("--ca-cert", default=argparse.SUPPRESS, metavar="FILE")


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = parser().parse_args(argv)
    token = args.admin_token or os.environ.get("QBATCH_ADMIN_TOKEN")
    try:
        with Client(args.server, token, ca_cert=args.ca_cert) as client:
            answer, text = _dispatch(client, args)
    except ValueError as e:
        print(f"qbatch: {e}", file=sys.stderr)
        return 2
    except ApiError as e:
        if args.json:
            print(json.dumps({"error": e.code, "detail": e.message, "field": e.field, "status": e.status}))
        print(f"qbatch: the server refused: {e}", file=sys.stderr)
        if e.denied and not token:
            print("qbatch: this command needs the admin token: --admin-token or $QBATCH_ADMIN_TOKEN", file=sys.stderr)
        return 1
    except QbatchError as e:
        print(f"qbatch: {e}", file=sys.stderr)
        return 1
    print(json.dumps(answer, indent=2) if args.json else text)
    return 0


def _dispatch(client: Client, args: argparse.Namespace) -> "tuple[Any, str]":
    if args.group == "export":
        return _export(client, args)
    if args.group == "import":
        return _import(client, args)
    c = args.command
    if c == "create":
        deployment = _json_value(args.deployment, "--deployment") if args.deployment else None
        if args.spec is not None:
            if args.set:
                raise ValueError("--set goes with --task; put the fields in the spec file")
            try:
                spec = _json_value(args.spec.read_text(), str(args.spec))
            except OSError as e:
                raise ValueError(f"cannot read {args.spec}: {e}") from None
            answer = client.create_run(spec=spec, name=args.name, seed=args.seed, deployment=deployment)
        else:
            flags = {"name": args.name, "rule": args.rule, "preset": args.preset, "seed": args.seed,
                     "deployment": deployment}
            body = _settings(args.set, {k: v for k, v in flags.items() if v is not None})
            answer = client.create_run(args.task, **body)
        return answer, f"run {answer['id']}\nagent token (shown once): {answer['agent_token']}"
    if c == "list":
        runs = client.list_runs()
        return {"runs": runs}, "\n".join(_summary(r) for r in runs) or "no runs"
    if c == "show":
        run = client.get_run(args.run)
        d = (run.get("deployment") or {}).get("deployment") or {}
        return run, _summary(run) + (
            f"\ndeployment: champion {d.get('champion')}, challenger {d.get('challenger')}, "
            f"pinned {d.get('pinned')}, newest {d.get('newest')}"
        )
    if c == "token":
        t = client.rotate_token(args.run)
        return {"agent_token": t}, f"agent token (shown once): {t}"
    if c in ("pin", "unpin", "rollback"):
        event = client.pin(args.run, args.version) if c == "pin" else getattr(client, c)(args.run)
        return event, f"{event.get('kind')}: version {event.get('version')}, champion {event.get('champion')}"
    if c == "metrics":
        rows = client.metrics(args.run)
        return {"metrics": rows}, "\n".join(
            f"iteration {m.get('iteration')}: v{m.get('policy_version')}, {m.get('episodes')} episodes, "
            f"cost/cycle {m.get('mean_cost_per_cycle')}, success {m.get('success_rate')}"
            for m in rows
        ) or "no iterations yet"
    if c == "versions":
        rows = client.versions(args.run)
        return {"versions": rows}, "\n".join(
            f"v{v.get('version')}: evaluate {(v.get('evaluate') or {}).get('episodes')} episodes "
            f"{(v.get('evaluate') or {}).get('mean_cost_per_cycle')}/cycle, explore {(v.get('explore') or {}).get('episodes')}"
            for v in rows
        )
    if c == "events":
        rows = client.deployment_events(args.run)
        return {"events": rows}, "\n".join(
            f"{e.get('seq')} {e.get('kind')} v{e.get('version')} by {e.get('actor')}, champion {e.get('champion')}"
            for e in rows
        ) or "no deployment events"
    if c == "policies":
        rows = client.list_policies(args.run)
        return {"policies": rows}, "\n".join(
            f"v{p.get('version')} {p.get('content_hash')} iteration {p.get('iteration')}" for p in rows
        ) or "no policies yet"
    raise ValueError(f"unknown command {c}")


def _export(client: Client, args: argparse.Namespace) -> "tuple[Any, str]":
    episodes = client.export_episodes(args.run, after=args.after)
    if args.minari is not None:
        from .minari_io import to_minari

        spec = client.get_run(args.run)["spec"]
        dataset = to_minari(episodes, spec, args.minari, run_id=args.run)
        answer = {"episodes": dataset.total_episodes, "transitions": dataset.total_steps, "minari": args.minari}
        return answer, f"exported {answer['episodes']} episodes ({answer['transitions']} transitions) to Minari dataset {args.minari}"
    part = args.out.with_name(args.out.name + ".part")
    count = transitions = 0
    try:
        with open(part, "w") as out:
            for episode in episodes:
                out.write(json.dumps(episode, separators=(",", ":")) + "\n")
                count += 1
                transitions += len(episode["actions"])
        part.replace(args.out)
    except OSError as e:
        raise ValueError(f"cannot write {args.out}: {e}") from None
    answer = {"episodes": count, "transitions": transitions, "out": str(args.out)}
    return answer, f"exported {count} episodes ({transitions} transitions) to {args.out}"


def _import(client: Client, args: argparse.Namespace) -> "tuple[Any, str]":
    if args.minari is not None:
        from .minari_io import from_minari

        episodes = from_minari(args.minari)
        source = f"Minari dataset {args.minari}"
    else:
        episodes = _read_ndjson(args.file)
        source = str(args.file)

    def relabelled() -> Iterator[Dict[str, Any]]:
        for episode in episodes:
            if args.purpose is not None:
                episode["purpose"] = args.purpose
            if args.new_ids:
                episode["id"] = str(uuid.uuid5(_COPY_NAMESPACE, f"{args.run}/{episode['id']}"))
            yield episode

    answer = client.import_episodes(args.run, relabelled())
    return answer, (
        f"imported {answer.get('imported')} episodes ({answer.get('transitions')} transitions) from {source}; "
        f"{answer.get('already_stored')} were already stored"
    )


#: The namespace of the ids ``import --new-ids`` derives.
_COPY_NAMESPACE = uuid.UUID("0d5c3f2e-7a41-4b8e-b6f3-91c2e8a4d017")


def _read_ndjson(path: Path) -> Iterator[Dict[str, Any]]:
    """The episodes of an NDJSON file, read a line at a time."""
    try:
        lines = open(path)
    except OSError as e:
        raise ValueError(f"cannot read {path}: {e}") from None
    with lines:
        for number, line in enumerate(lines, start=1):
            if line.strip():
                try:
                    yield json.loads(line)
                except ValueError as e:
                    raise ValueError(f"{path} line {number} is not JSON: {e}") from None


if __name__ == "__main__":
    sys.exit(main())
