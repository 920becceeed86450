"""``anatomap phantoms --out DIR --count N --seed S``: write LiTS-format phantom pairs."""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["main", "register", "run"]


def _shape(text: str) -> tuple[int, int, int]:
    try:
        parts = tuple(int(p) for p in text.lower().replace("x", ",").split(","))
    except ValueError:
        parts = ()
    if len(parts) != 3 or min(parts) < 8:
        raise argparse.ArgumentTypeError(f"--shape wants NX,NY,NZ (each >= 8), got {text!r}")
    return parts[0], parts[1], parts[2]


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "phantoms",
        help="write LiTS-format phantom CT/segmentation pairs",
        description=(
            "Write volume-N.nii (int16 HU) and segmentation-N.nii (0/1/2) pairs with "
            "realistic headers: anisotropic spacing, LPS/RAS/flipped-slice orientations, "
            "a lobed liver inside a body and 0-5 tumors."
        ),
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--count", type=int, default=3, help="number of phantoms (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    parser.add_argument(
        "--shape",
        type=_shape,
        default=None,
        metavar="NX,NY,NZ",
        help="voxel grid (default: drawn, 128-256 in-plane; 512,512,200 is LiTS size)",
    )
    parser.add_argument("--gzip", action="store_true", help="write .nii.gz")
    parser.add_argument(
        "--varied",
        action="store_true",
        help="varied phantoms (the 'phantoms' evaluation suite's): liver scale 0.7-1.05, "
        "lobe shapes ±30%%, 1-6 tumors of 5-40 mm diameter, grid sized to the liver "
        "(1.0-1.5 mm in-plane); not with --shape",
    )
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from anatomap.pipeline.phantoms import VARIED, write_phantoms
    from anatomap.planner.errors import ConfigError

    if args.count < 1:
        raise ConfigError(f"--count must be at least 1, got {args.count}")
    if args.varied and args.shape is not None:
        raise ConfigError("--varied and --shape are exclusive (varied phantoms size their grid)")
    pairs = write_phantoms(
        args.out,
        args.count,
        args.seed,
        shape=args.shape,
        compress=args.gzip,
        variation=VARIED if args.varied else None,
    )
    for vol, seg in pairs:
        print(f"{vol}  {seg}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m anatomap.cli.commands.phantoms``: this command alone (not the whole CLI)."""
    import sys

    from anatomap.planner.errors import AnatomapError

    parser = argparse.ArgumentParser(prog="anatomap-phantoms")
    register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["phantoms", *(argv if argv is not None else sys.argv[1:])])
    try:
        return int(args.func(args) or 0)
    except AnatomapError as exc:
        print(f"anatomap phantoms: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
