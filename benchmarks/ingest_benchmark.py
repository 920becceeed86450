"""Ingest one LiTS-size phantom pair (512 × 512 × 200) and report time and peak memory.

Usage::

    python benchmarks/ingest_benchmark.py [--shape 512,512,200] [--seed 0] [--keep DIR]

The phantom is written first (not timed); then one ``ingest_pair`` call is timed in a
fresh child process, so that ``peak_rss_mb`` (``getrusage`` ``ru_maxrss`` of that
process: imports, reading, meshing, workspace, anatomy, writing) is the ingestion's
alone. The last line printed is JSON: ``{"seconds": ..., "peak_rss_mb": ..., ...}``.
Targets: ≤ 15 s and ≤ 2 GB.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anatomap.pipeline.ingest import ingest_pair
from anatomap.pipeline.phantoms import make_phantom, write_pair


def _ingest_child(vol: str, seg: str, store: str) -> int:
    t0 = time.perf_counter()
    res = ingest_pair(vol, seg, store)
    seconds = time.perf_counter() - t0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(
        json.dumps(
            {
                "seconds": seconds,
                "peak_rss_mb": peak_mb,
                "id": res.scenario_id,
                "counts": res.counts,
            }
        )
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return _ingest_child(*argv[1:4])
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="512,512,200")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--spacing", default="0.75,0.75,1.0", help="SX,SY,SZ mm")
    parser.add_argument("--keep", default=None, help="write the pair and store here")
    args = parser.parse_args(argv)
    shape = tuple(int(s) for s in args.shape.split(","))
    spacing = tuple(float(s) for s in args.spacing.split(","))
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep or tmp)
        t0 = time.perf_counter()
        phantom = make_phantom(
            args.seed,
            shape=shape,
            spacing_mm=spacing,  # type: ignore[arg-type]
            orientation="LPS",
            n_tumors=4,
        )
        vol, seg = write_pair(phantom, root / "volume-0.nii", root / "segmentation-0.nii")
        del phantom
        setup_s = time.perf_counter() - t0
        out = subprocess.run(
            [sys.executable, __file__, "--child", str(vol), str(seg), str(root / "store")],
            check=True,
            capture_output=True,
            text=True,
        )
        child = json.loads(out.stdout.strip().splitlines()[-1])
    print(f"phantom written in {setup_s:.1f} s; ingested {child['id']} in {child['seconds']:.2f} s")
    print(
        json.dumps(
            {
                "seconds": round(child["seconds"], 3),
                "peak_rss_mb": round(child["peak_rss_mb"], 1),
                "shape": list(shape),
                "spacing_mm": list(spacing),
                "counts": child["counts"],
                "targets": {"seconds": 15, "peak_rss_mb": 2048},
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
