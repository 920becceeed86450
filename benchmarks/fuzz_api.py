"""Schemathesis against the live OpenAPI spec of a real local server: no 5xx allowed.

Starts ``anatomap serve`` (tokens on, one worker, a tiny scenario), then runs the
``schemathesis run`` CLI with the ``not_a_server_error`` check (plus any extra arguments
given here), and prints its summary. Exit status is schemathesis's.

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

from service.testing import Server, seed_store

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
            cmd = [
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
                "2",
                "--seed",
                "1",
                *extra,
            ]
            print("$", " ".join(cmd), flush=True)
            status = subprocess.call(cmd, cwd=tmp)  # its example database stays in tmp
        finally:
            server.stop()
            log = (data / "server.log").read_text() if (data / "server.log").exists() else ""
            if "Traceback" in log:
                print("server log has tracebacks:\n" + log[-4000:])
    return status


if __name__ == "__main__":
    sys.exit(main())
