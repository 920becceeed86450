"""Sessions survive kill -9 and eviction: rebuilt by replaying their observation log."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

from anatomap.cli.commands.robot_sim import simulate_robot
from anatomap.client import AnatomapClient
from anatomap.planner.episode import run_episode
from anatomap.planner.testing import tiny_config, tiny_scenario
from anatomap.service.testing import TINY_CONFIG, Server, seed_store

_MS_KEYS = ("timings", "per_iteration")


def _comparable(trial: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in trial.items() if k not in _MS_KEYS}
    out["per_iteration"] = [
        {k: v for k, v in it.items() if not k.endswith("_ms")} for it in trial["per_iteration"]
    ]
    return out


def test_kill9_mid_session_then_the_next_call_continues(tmp_path: Path) -> None:
    data = tmp_path / "data"
    seed_store(data, 0)
    scn = tiny_scenario(0)
    server = Server(data, ANATOMAP_WORKERS="1").start()
    restarted: list[Server] = []
    try:
        with AnatomapClient(server.url, retries=60, backoff_s=0.1, max_backoff_s=0.5) as api:
            # the uninterrupted run
            plain, _ = simulate_robot(
                api, scn, tiny_config(), method="ours", start_vertex=7, seed=3
            )
            want = plain.result()

            port = server.port

            def restart() -> None:
                restarted.append(Server(data, ANATOMAP_WORKERS="1").start(port=port))

            def crash_after_first(session: Any) -> None:
                if len(session.history) == 1:
                    server.kill9()  # between two observations, mid-session
                    threading.Timer(0.5, restart).start()

            crashed, figures = simulate_robot(
                api,
                scn,
                tiny_config(),
                method="ours",
                start_vertex=7,
                seed=3,
                on_step=crash_after_first,
            )
            assert restarted, "the server was not restarted"
            assert figures["steps"] == len(plain.history) >= 2
            got = crashed.result()
            assert _comparable(got) == _comparable(want)
            ref = run_episode(scn, "ours", config=tiny_config(), start_vertex=7, seed=3)
            assert got["path"] == ref.path and got["arc_length_mm"] == ref.arc_length_mm
            # the rebuilt session answers an applied seq as it did before the crash
            again = api.session(crashed.id)
            assert again.step.done and again.next_seq == len(crashed.history)
            assert again.state()["path"] == ref.path
    finally:
        server.stop()
        for s in restarted:
            s.stop()
        log = (data / "server.log").read_text()
        assert "Traceback" not in log, log[-3000:]


def test_evicted_sessions_are_rebuilt_with_the_same_answers(tmp_path: Path) -> None:
    """One live session per process: two sessions stepped in turn are rebuilt by replay
    at every step, and answer exactly as uninterrupted ones."""
    data = tmp_path / "data"
    seed_store(data, 0)
    server = Server(data, ANATOMAP_WORKERS="1", ANATOMAP_SESSION_MAX_LIVE="1").start()
    try:
        with AnatomapClient(server.url) as api:
            a = api.create_session("tiny-0-0", method="ours", start_vertex=7, config=TINY_CONFIG)
            b = api.create_session(
                "tiny-0-0", method="gain-lookahead", start_vertex=40, config=TINY_CONFIG
            )
            while not (a.done and b.done):
                for s in (a, b):
                    if not s.done:
                        s.simulate()
            scn = tiny_scenario(0)
            for s, method, start in ((a, "ours", 7), (b, "gain-lookahead", 40)):
                ref = run_episode(scn, method, config=tiny_config(), start_vertex=start, seed=0)
                got = s.result()
                assert got["path"] == ref.path
                assert got["arc_length_mm"] == ref.arc_length_mm
                assert got["detection_curve"] == ref.detection_curve
    finally:
        server.stop()
