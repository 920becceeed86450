"""Schemathesis against the live OpenAPI spec of a real local server: no 5xx allowed.

Starts ``anatomap serve`` (tokens on, one worker, a tiny scenario), then runs the
``schemathesis run`` CLI with the ``not_a_server_error`` check over every phase
(examples, coverage, fuzzing, stateful), and prints its summaries. Extra arguments
replace the phase selection. Exit status is the worst of schemathesis's.

    python benchmarks/fuzz_api.py [--max-examples 50] [extra schemathesis args...]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from anatomap.service.testing import Server, seed_store

TOKEN = "fuzz-token"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-examples", type=int, default=50)
    parser.add_argument("--checks", default="not_a_server_error")
    args, extra = parser.parse_known_args()
    exe = shutil.which("schemathesis") or str(Path(sys.executable).with_name("schemathesis"))
    with tempfile.TemporaryDirectory(prefix="anatomap-fuzz-") as tmp:
        data = Path(tmp) / "data"
        seed_store(data)
        server = Server(
            data,
            ANATOMAP_API_TOKENS=TOKEN,
            ANATOMAP_WORKERS="1",
            ANATOMAP_MAX_QUEUE="16",
            ANATOMAP_MAX_UPLOAD_BYTES=str(1 << 20),
        ).start()
        try:
            base = [
                exe,
                "run",
                f"{server.url}/openapi.json",
                "-H",
                f"Authorization: Bearer {TOKEN}",
                "--checks",
                args.checks,
                "--max-examples",
                str(args.max_examples),
                "--request-timeout",
                "60",
                "--workers",
                "1",
                "--seed",
                "1",
            ]
            # The coverage phase trips a CPython 3.11.7 bug inside hypothesis ("AST
            # constructor recursion depth mismatch") on GET /jobs/{job_id} when it runs
            # after the others, so that operation's coverage cases get their own run.
            runs = [
                ["--phases", "examples,fuzzing,stateful"],
                ["--phases", "coverage", "--exclude-operation-id", "read_job"],
                ["--phases", "coverage", "--include-operation-id", "read_job"],
            ]
            if extra:
                runs = [extra]
            status = 0
            for run in runs:
                cmd = [*base, *run]
                print("$", " ".join(cmd), flush=True)
                # its example database stays in tmp
                status = max(status, subprocess.call(cmd, cwd=tmp))
        finally:
            server.stop()
            log = (data / "server.log").read_text() if (data / "server.log").exists() else ""
            if "Traceback" in log:
                kept = Path(tempfile.gettempdir()) / "anatomap-fuzz-server.log"
                kept.write_text(log)
                print(f"server log has tracebacks (kept in {kept}):")
                print(log[log.index("Traceback") :][:6000])
    return status


if __name__ == "__main__":
    sys.exit(main())
