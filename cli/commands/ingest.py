"""``anatomap ingest PATH... --store DIR``: CT volume/segmentation pairs → scenarios.

Each PATH is a LiTS folder (``volume-N.nii[.gz]`` + ``segmentation-N.nii[.gz]``), an MSD
Task03_Liver folder (``imagesTr``/``labelsTr``/``dataset.json``) or a ``VOL:SEG`` pair.
Cases run in local worker processes, or on a Dask cluster with ``--scheduler``. A
failed case is reported (``<store>/_ingest/failures/<case>.json``) without stopping the
batch; finished cases are skipped when the command is run again. Exit status 1 when any
case failed.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from anatomap.cli.commands.scenarios import add_store_argument, default_store

__all__ = ["main", "parse_spacing", "register", "run"]


def parse_spacing(text: str) -> tuple[float, float, float]:
    """``"0.8,0.8,2.5"`` → (0.8, 0.8, 2.5)."""
    try:
        parts = tuple(float(p) for p in text.split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or min(parts) <= 0:
        raise argparse.ArgumentTypeError(f"--spacing wants SX,SY,SZ in mm, got {text!r}")
    return parts[0], parts[1], parts[2]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "ingest",
        help="turn LiTS/MSD NIfTI pairs into stored scenarios",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("paths", nargs="+", metavar="PATH", help="folder or VOL:SEG pair")
    add_store_argument(parser)
    parser.add_argument("--workers", type=int, default=None, help="local worker processes")
    parser.add_argument(
        "--scheduler", default=None, metavar="ADDR", help="Dask scheduler (e.g. tcp://h:8786)"
    )
    parser.add_argument(
        "--spacing",
        type=parse_spacing,
        default=None,
        metavar="SX,SY,SZ",
        help="voxel spacing (mm) to use instead of the headers' (identity affines)",
    )
    parser.add_argument(
        "--params", default=None, metavar="JSON", help="ingest parameters as a JSON object"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anatomap.pipeline.batch import ingest_many
    from anatomap.pipeline.discovery import discover
    from anatomap.pipeline.ingest import IngestParams
    from anatomap.planner.errors import ConfigError

    store = args.store or default_store()
    raw: dict[str, Any] = {}
    if args.params:
        try:
            raw = json.loads(args.params)
        except ValueError as exc:
            raise ConfigError(f"--params: not valid JSON ({exc})") from exc
        if not isinstance(raw, dict):
            raise ConfigError("--params: expected a JSON object")
    if args.spacing is not None:
        raw["spacing_mm"] = args.spacing
    params = IngestParams.from_dict(raw)
    cases = discover(args.paths)
    client = None
    executor = None
    if args.scheduler:
        from distributed import Client

        client = Client(args.scheduler)
        executor = client.get_executor()
    try:
        report = ingest_many(
            cases,
            store,
            executor=executor,
            workers=args.workers,
            params=params,
            progress=not args.no_progress,
        )
    finally:
        if client is not None:
            client.close()
    if args.json:
        print(json.dumps(report.to_dict(), indent=2, sort_keys=True))
    else:
        print(report.table())
        print(f"store: {store}")
        for o in report.failed:
            print(f"{o.case_id}: {o.error}")
        if report.failed:
            print(f"failure reports: {store}/_ingest/failures/")
    return 0 if report.ok else 1


def main(argv: list[str] | None = None) -> int:
    """``python -m anatomap.cli.commands.ingest``: this command alone (not the whole CLI)."""
    import sys

    from anatomap.planner.errors import AnatomapError

    parser = argparse.ArgumentParser(prog="anatomap-ingest")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["ingest", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(args.func(args) or 0)
    except AnatomapError as exc:
        print(f"anatomap ingest: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
