"""A real, non-editable install: the wheel holds ``anatomap/...`` only and works on its own.

The editable install the tests normally run under maps folders by an import hook (or a link
tree); this builds the wheel as ``pip install .`` would, installs it into an empty directory
and imports it from elsewhere, with the interpreter's site machinery off (``-S``) so that the
editable install cannot answer instead. Offline: ``--no-index --no-deps --no-build-isolation``
(the build backend, setuptools>=77, comes with the dev extras).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
PACKAGE_DIR: dict[str, str] = PYPROJECT["tool"]["setuptools"]["package-dir"]
ROOTS = tuple(PACKAGE_DIR)
BARE = tuple(PACKAGE_DIR.values())
# Never copied into the build: environments, caches, build output, data, tests.
_SKIP_TOP = {".git", ".venv", "venv", "build", "dist", "tests", "benchmarks", "docker"}
_SKIP_ANY = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", ".*_cache")


def _run(*args: str | Path, cwd: Path, env: dict[str, str] | None = None) -> str:
    result = subprocess.run(
        [str(a) for a in args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, f"{args}\n{result.stdout}\n{result.stderr}"
    return result.stdout


def _copy_sources(dest: Path) -> Path:
    def ignore(folder: str, names: list[str]) -> set[str]:
        skipped = set(_SKIP_ANY(folder, names))
        if Path(folder) == REPO:
            skipped |= {n for n in names if n in _SKIP_TOP or n.startswith("anatomap-")}
        return skipped

    shutil.copytree(REPO, dest, ignore=ignore, symlinks=True)
    return dest


def _expected_modules() -> set[str]:
    """anatomap/<folder>/.../x.py for every .py file in a package of the source tree."""
    expected = set()
    for name, folder in PACKAGE_DIR.items():
        root = REPO / folder
        for path in root.rglob("*.py"):
            if "__pycache__" not in path.parts and (path.parent / "__init__.py").is_file():
                parts = (*name.split(".")[1:], *path.relative_to(root).parts)
                expected.add("/".join(("anatomap", *parts)))
    return expected


def test_the_wheel_installs_anatomap_only(tmp_path: Path) -> None:
    import setuptools

    assert int(setuptools.__version__.split(".")[0]) >= 77, (
        f"setuptools {setuptools.__version__} cannot build this project offline: "
        "install the dev extras (setuptools>=77)"
    )
    src = _copy_sources(tmp_path / "src")
    wheels = tmp_path / "wheels"
    _run(
        sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
        "--wheel-dir", wheels, src,
        cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = wheels.glob("anatomap-*.whl")

    # The wheel: anatomap/ (a namespace: no __init__.py) and the dist-info, nothing else.
    names = set(zipfile.ZipFile(wheel).namelist())
    tops = {n.split("/")[0] for n in names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert tops - dist_info == {"anatomap"} and len(dist_info) == 1, tops
    assert "anatomap/__init__.py" not in names
    modules = {n for n in names if n.endswith(".py")}
    expected = _expected_modules()
    assert modules == expected, (
        f"missing from the wheel: {sorted(expected - modules)}; "
        f"unexpected: {sorted(modules - expected)}"
    )
    assert {f"anatomap/{bare}/py.typed" for bare in BARE} <= names
    (dist_info_dir,) = dist_info
    assert zipfile.ZipFile(wheel).read(f"{dist_info_dir}/top_level.txt").split() == [b"anatomap"]

    # Install it, on its own, into an empty directory.
    target = tmp_path / "target"
    _run(
        sys.executable, "-m", "pip", "install", "--no-deps", "--no-index", "--no-compile",
        "--target", target, wheel,
        cwd=tmp_path,
    )  # fmt: skip

    # Import it from elsewhere. -S: no site-packages processing, so no editable finder or
    # link tree; the dependencies come from this environment's site-packages as a plain path.
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    deps = sysconfig.get_paths()["purelib"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env["PYTHONPATH"] = os.pathsep.join([str(target), deps])
    script = textwrap.dedent(
        f"""
        import importlib, importlib.metadata, sys
        from pathlib import Path

        target = Path({str(target)!r})
        assert not any("editable" in repr(f).lower() for f in sys.meta_path), sys.meta_path
        for name in {ROOTS!r}:
            module = importlib.import_module(name)
            assert Path(module.__file__).is_relative_to(target), module.__file__
        for bare in {BARE!r}:
            try:
                importlib.import_module(bare)
            except ModuleNotFoundError:
                continue
            raise SystemExit(f"`import {{bare}}` works after a regular install")
        (dist,) = importlib.metadata.distributions(name="anatomap", path=[str(target)])
        (script,) = dist.entry_points.select(group="console_scripts", name="anatomap")
        assert callable(script.load()), script
        print("ok", script.value)
        """
    )
    out = _run(sys.executable, "-S", "-c", script, cwd=elsewhere, env=env)
    assert out.startswith("ok "), out
