"""The four top-level folders are installed as one namespace, ``anatomap``, and nothing else.

pyproject.toml lists the packages by hand (``[tool.setuptools] packages``) and maps each
folder to its subpackage (``[tool.setuptools.package-dir]``): a folder left out of that list
is silently missing from the wheel, so the list is checked against the tree here. The
installed distribution must provide ``anatomap`` only, never the bare folder names.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import importlib.util
import json
import os
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SETUPTOOLS = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))["tool"][
    "setuptools"
]
PACKAGES: list[str] = SETUPTOOLS["packages"]
PACKAGE_DIR: dict[str, str] = SETUPTOOLS["package-dir"]
ROOTS = (
    "anatomap.planner",
    "anatomap.pipeline",
    "anatomap.service",
    "anatomap.cli",
    "anatomap.client",
)
BARE = tuple(root.removeprefix("anatomap.") for root in ROOTS)
REINSTALL = "reinstall: .venv/bin/pip install -e '.[dev]' --config-settings editable_mode=strict"


def _folder_of(package: str) -> Path:
    """The source folder of ``package``, through the longest matching package-dir entry."""
    for name in sorted(PACKAGE_DIR, key=len, reverse=True):
        if package == name or package.startswith(name + "."):
            rest = package[len(name) :].lstrip(".")
            return Path(REPO, PACKAGE_DIR[name], *(rest.split(".") if rest else []))
    pytest.fail(f"{package} is under no [tool.setuptools.package-dir] entry")


def _walk(root: Path):
    for path in sorted(root.rglob("*")):
        if "__pycache__" not in path.parts and not any(p.startswith(".") for p in path.parts):
            yield path


def _source_packages() -> dict[str, Path]:
    """Every folder with an ``__init__.py`` under a mapped folder, by its installed name."""
    found: dict[str, Path] = {}
    for name, folder in PACKAGE_DIR.items():
        root = REPO / folder
        for init in _walk(root):
            if init.name == "__init__.py":
                found[".".join((name, *init.parent.relative_to(root).parts))] = init.parent
    return found


def _source_modules() -> dict[str, Path]:
    """Every ``.py`` file inside a package, by its installed module name."""
    modules: dict[str, Path] = {}
    for package, folder in _source_packages().items():
        for path in sorted(folder.glob("*.py")):
            name = package if path.name == "__init__.py" else f"{package}.{path.stem}"
            modules[name] = path
    return modules


def _installed_distribution() -> importlib.metadata.Distribution:
    # Not the anatomap.egg-info an in-tree build leaves at the repository root (found when the
    # repository is on sys.path, e.g. under `python -m pytest`): the installed one.
    path = [p for p in sys.path if p not in ("", ".") and Path(p).resolve() != REPO]
    dists = list(importlib.metadata.distributions(name="anatomap", path=path))
    assert len(dists) == 1, f"expected one installed anatomap distribution, found {dists}"
    return dists[0]


def _is_editable(dist: importlib.metadata.Distribution) -> bool:
    direct_url = dist.read_text("direct_url.json")
    return bool(direct_url and json.loads(direct_url).get("dir_info", {}).get("editable"))


# --- (a) pyproject's package list is the tree ---------------------------------------------


def test_package_dir_maps_the_four_folders_into_anatomap() -> None:
    assert dict(zip(ROOTS, BARE, strict=True)) == PACKAGE_DIR
    assert not (REPO / "anatomap").exists(), (
        "a top-level anatomap/ folder would shadow the installed namespace package"
    )


def test_every_listed_package_is_a_folder_with_an_init() -> None:
    assert len(PACKAGES) == len(set(PACKAGES)), "a package is listed twice"
    missing = [p for p in PACKAGES if not (_folder_of(p) / "__init__.py").is_file()]
    assert not missing, f"listed in [tool.setuptools] packages but no __init__.py: {missing}"


def test_every_folder_with_an_init_is_listed() -> None:
    unlisted = sorted(set(_source_packages()) - set(PACKAGES))
    assert not unlisted, (
        f"add to [tool.setuptools] packages in pyproject.toml (else left out of the wheel): "
        f"{unlisted}"
    )


def test_no_python_file_lies_outside_a_package() -> None:
    packages = set(_source_packages().values())
    stray = [
        str(path.relative_to(REPO))
        for folder in PACKAGE_DIR.values()
        for path in _walk(REPO / folder)
        if path.suffix == ".py" and path.parent not in packages
    ]
    assert not stray, f"in a folder without __init__.py (so not installed): {stray}"


# --- (b) the installed distribution provides `anatomap` only --------------------------------


def test_installed_distribution_provides_anatomap_only() -> None:
    dist = _installed_distribution()
    assert (dist.read_text("top_level.txt") or "").split() == ["anatomap"]

    provided = importlib.metadata.packages_distributions()
    assert "anatomap" in provided.get("anatomap", [])
    for bare in BARE:
        assert "anatomap" not in provided.get(bare, []), f"the distribution provides `{bare}`"

    # What the install put on disk (a regular install: anatomap/...; an editable one: only
    # its .pth and finder, checked below).
    tops = {
        f.parts[0]
        for f in dist.files or []
        if f.parts[0] not in ("..", "__pycache__")
        and not f.parts[0].endswith(".dist-info")
        and not f.parts[0].startswith("__editable__")
    }
    assert tops <= {"anatomap"}, tops


def test_editable_install_maps_anatomap_only() -> None:
    dist = _installed_distribution()
    if not _is_editable(dist):
        pytest.skip("not an editable install")
    pth = [f for f in dist.files or [] if f.name.startswith("__editable__") and f.suffix == ".pth"]
    assert len(pth) == 1, pth
    lines = [ln for ln in dist.locate_file(pth[0]).read_text().splitlines() if ln.strip()]
    finders = [f for f in dist.files or [] if f.name.endswith("_finder.py")]
    if finders:  # default (lenient) mode: an import hook with a name -> folder mapping
        finder = importlib.import_module(finders[0].stem)
        assert set(finder.MAPPING) == set(ROOTS)
        assert {Path(p) for p in finder.MAPPING.values()} == {REPO / b for b in BARE}
        assert set(finder.NAMESPACES) == {"anatomap"}
    else:  # strict mode: one link tree, holding anatomap/ only
        (tree,) = lines
        assert sorted(os.listdir(tree)) == ["anatomap"]
        assert sorted(os.listdir(Path(tree, "anatomap"))) == sorted(BARE)


def test_every_module_resolves_to_its_source_file() -> None:
    """Catches a stale strict-mode link tree (a module added or moved since the install),
    which would also leave the new module unchecked by mypy."""
    if not _is_editable(_installed_distribution()):
        pytest.skip("not an editable install")
    wrong = {}
    for name, path in _source_modules().items():
        spec = importlib.util.find_spec(name)
        origin = Path(spec.origin).resolve() if spec and spec.origin else None
        if origin != path.resolve():
            wrong[name] = str(origin)
    assert not wrong, f"{REINSTALL}; these do not resolve to the source tree: {wrong}"


# --- (c) the namespace imports, the bare names do not ----------------------------------------


@pytest.mark.parametrize("package", PACKAGES)
def test_every_listed_package_imports(package: str) -> None:
    module = importlib.import_module(package)
    assert Path(module.__file__ or "").resolve() == (_folder_of(package) / "__init__.py").resolve()


def test_anatomap_is_a_namespace_package() -> None:
    import anatomap

    assert getattr(anatomap, "__file__", None) is None
    spec = importlib.util.find_spec("anatomap")
    assert spec is not None and spec.origin in (None, "namespace")


def test_outside_the_repository_only_the_namespace_imports(tmp_path: Path) -> None:
    # From another directory, so that the repository root (where the bare folders are) is
    # not on sys.path: what imports there is what the install provides.
    script = textwrap.dedent(
        f"""
        import importlib
        for name in {ROOTS!r}:
            importlib.import_module(name)
        for bare in {BARE!r}:
            try:
                importlib.import_module(bare)
            except ModuleNotFoundError:
                continue
            raise SystemExit(f"`import {{bare}}` works: the bare name leaks into the install")
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    result = subprocess.run(
        [sys.executable, "-c", script],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr
