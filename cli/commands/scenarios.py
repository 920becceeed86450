"""``anatomap scenarios list`` / ``show ID`` / ``export ID FILE``: browse a scenario store."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

__all__ = ["default_store", "main", "register", "run"]


def default_store() -> Path:
    """``$ANATOMAP_STORE``, else ``$ANATOMAP_STORE_DIR``, else ``$ANATOMAP_DATA_DIR/scenarios``,
    else ``./anatomap-data/scenarios``."""
    for var in ("ANATOMAP_STORE", "ANATOMAP_STORE_DIR"):
        if os.environ.get(var):
            return Path(os.environ[var])
    return Path(os.environ.get("ANATOMAP_DATA_DIR") or "anatomap-data") / "scenarios"


def add_store_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--store",
        type=Path,
        default=None,
        help="scenario store (default $ANATOMAP_STORE or ./anatomap-data/scenarios)",
    )


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "scenarios", help="list or show stored scenarios", description=__doc__
    )
    sub = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    ls = sub.add_parser("list", help="one line per stored scenario")
    add_store_argument(ls)
    ls.add_argument("--json", action="store_true", help="print the manifests as JSON")
    show = sub.add_parser("show", help="the manifest of one scenario (JSON)")
    add_store_argument(show)
    show.add_argument("id", help="scenario id")
    export = sub.add_parser(
        "export", help="write a scenario's organ surface as STL, OBJ or PLY (by extension)"
    )
    add_store_argument(export)
    export.add_argument("id", help="scenario id")
    export.add_argument("out", help="output mesh file (.stl, .obj or .ply)")
    parser.set_defaults(func=run)


def _row(m: dict[str, Any]) -> tuple[str, ...]:
    c = m.get("counts", {})
    meta = m.get("meta", {})
    return (
        m["id"],
        str(meta.get("source", "-")),
        str(c.get("vertices", "-")),
        str(c.get("tumors", "-")),
        str(c.get("eval_points", "-")),
        str(c.get("eval_positives", "-")),
    )


def _export(store: Path, scenario_id: str, out: Path) -> int:
    import trimesh

    from anatomap.planner.errors import ConfigError, ScenarioError, ScenarioNotFound
    from anatomap.planner.scenario import load_scenario, scenario_dir

    if out.suffix.lower() not in {".stl", ".obj", ".ply"}:
        raise ConfigError(f"{out}: choose a .stl, .obj or .ply file name")
    path = scenario_dir(store, scenario_id)
    if not path.is_dir():
        raise ScenarioNotFound(f"{store}: no scenario {scenario_id!r}")
    scn = load_scenario(path)
    if scn.surface is None:
        raise ScenarioError(f"{path}: this scenario has no surface mesh")
    out.parent.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(scn.surface.vertices_mm, scn.surface.faces, process=False)
    mesh.export(out)
    print(f"{out}: {len(mesh.faces)} faces, world RAS+ mm")
    return 0


def run(args: argparse.Namespace) -> int:
    from anatomap.planner.errors import ScenarioNotFound
    from anatomap.planner.scenario import list_scenarios, read_manifest, scenario_dir

    store = args.store or default_store()
    if args.action == "export":
        return _export(store, args.id, Path(args.out))
    if args.action == "show":
        path = scenario_dir(store, args.id)
        if not path.is_dir():
            raise ScenarioNotFound(f"{store}: no scenario {args.id!r}")
        manifest = read_manifest(path)
        manifest["path"] = str(path)
        print(json.dumps(manifest, indent=2, sort_keys=True))
        return 0
    manifests = list_scenarios(store)
    if args.json:
        print(json.dumps(manifests, indent=2, sort_keys=True))
        return 0
    if not manifests:
        print(f"no scenarios in {store}")
        return 0
    head = ("id", "source", "vertices", "tumors", "eval_points", "positives")
    rows = [head, *(_row(m) for m in manifests)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip())
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m anatomap.cli.commands.scenarios``: this command alone."""
    import sys

    from anatomap.planner.errors import AnatomapError

    parser = argparse.ArgumentParser(prog="anatomap-scenarios")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["scenarios", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(args.func(args) or 0)
    except AnatomapError as exc:
        print(f"anatomap scenarios: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
