"""``anatomap serve`` is registered and parses its options."""

from __future__ import annotations

import argparse

from anatomap.cli import entrypoint as cli
from anatomap.cli.commands import serve


def test_serve_is_registered_with_its_defaults() -> None:
    assert "anatomap.cli.commands.serve" in cli.COMMAND_MODULES
    parser = argparse.ArgumentParser()
    serve.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["serve"])
    assert (args.host, args.port, args.data) == ("127.0.0.1", 8000, None)
    args = parser.parse_args(["serve", "--port", "9001", "--data", "/tmp/x"])
    assert args.port == 9001 and args.data == "/tmp/x" and args.func is serve.run


def test_bad_settings_are_a_clear_error(monkeypatch, capsys) -> None:
    monkeypatch.setenv("ANATOMAP_WORKERS", "0")
    assert serve.main(["--port", "1"]) == 2
    assert "ANATOMAP_WORKERS" in capsys.readouterr().err
