"""``anatomap serve``: run the REST service (uvicorn) on a data folder."""

from __future__ import annotations

import argparse
import sys
from typing import Any

__all__ = ["register", "run"]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the REST service",
        description=(
            "Serve the anatomap REST API. Settings come from ANATOMAP_* environment "
            "variables (see anatomap.service.settings); --data overrides ANATOMAP_DATA_DIR."
        ),
    )
    parser.add_argument("--host", default="127.0.0.1", help="interface (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    parser.add_argument("--data", default=None, help="data folder: job database, scenarios, logs")
    parser.add_argument("--workers", type=int, default=None, help="worker processes")
    parser.add_argument("--log-level", default="info", help="uvicorn log level")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    from anatomap.planner.errors import ConfigError
    from anatomap.service.app import create_app
    from anatomap.service.settings import Settings

    overrides: dict[str, Any] = {}
    if args.data:
        overrides["data_dir"] = args.data
    if args.workers:
        overrides["workers"] = args.workers
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        problems = "; ".join(
            f"ANATOMAP_{'_'.join(str(p) for p in e['loc']).upper()}: {e['msg']}"
            for e in exc.errors()
        )
        raise ConfigError(f"invalid settings: {problems}") from exc
    app = create_app(settings)
    uvicorn.run(
        app,
        host=args.host,
        port=args.port,
        log_level=args.log_level,
        access_log=False,
        timeout_graceful_shutdown=5,  # open SSE streams must not hold up a restart
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m anatomap.cli.commands.serve``: the same command without the other CLI ones."""
    parser = argparse.ArgumentParser(prog="anatomap-serve")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["serve", *(argv if argv is not None else sys.argv[1:])])
    from anatomap.planner.errors import AnatomapError

    try:
        return int(args.func(args))
    except AnatomapError as exc:
        print(f"anatomap serve: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
