"""Find volume/segmentation pairs on disk: LiTS, MSD Task03_Liver, or explicit pairs.

Layouts
-------
LiTS
    ``volume-N.nii[.gz]`` and ``segmentation-N.nii[.gz]``, in one folder or in two
    sibling folders (any folder below the given path is searched).
MSD Task03_Liver
    ``imagesTr/liver_N.nii.gz`` and ``labelsTr/liver_N.nii.gz`` beside ``dataset.json``.
    macOS resource forks (``._*``) are skipped.
Explicit pair
    ``VOLUME.nii[.gz]:SEGMENTATION.nii[.gz]`` (or two paths given to :func:`explicit_case`).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from anatomap.pipeline.errors import InputError

__all__ = ["Case", "discover", "discover_lits", "discover_msd", "explicit_case"]

_NII = re.compile(r"^(?P<stem>.+?)\.nii(\.gz)?$")
_LITS_VOLUME = re.compile(r"^volume-(?P<n>\d+)\.nii(\.gz)?$")
_LITS_SEG = re.compile(r"^segmentation-(?P<n>\d+)\.nii(\.gz)?$")


@dataclass(frozen=True)
class Case:
    """One study: a CT volume and its segmentation.

    Attributes
    ----------
    case_id : str
        Short name used as the scenario id prefix (``lits-3``, ``msd-liver_7``).
    volume_path, segmentation_path : Path
    """

    case_id: str
    volume_path: Path
    segmentation_path: Path


def _visible_files(root: Path) -> Iterable[Path]:
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
        for name in sorted(filenames):
            if not name.startswith("._") and not name.startswith("."):
                yield Path(dirpath) / name


def discover_lits(root: str | os.PathLike[str]) -> list[Case]:
    """LiTS pairs under ``root``, sorted by case number.

    Raises :class:`InputError` when a case number has two volumes or two segmentations,
    or a volume without a segmentation (or the reverse).
    """
    root = Path(root)
    volumes: dict[int, Path] = {}
    segs: dict[int, Path] = {}
    for path in _visible_files(root):
        for pattern, table in ((_LITS_VOLUME, volumes), (_LITS_SEG, segs)):
            m = pattern.match(path.name)
            if m:
                n = int(m["n"])
                if n in table:
                    raise InputError(f"{path}: case {n} also found as {table[n]}")
                table[n] = path
    for n in sorted(set(volumes) ^ set(segs)):
        have = volumes.get(n) or segs[n]
        missing = "segmentation" if n in volumes else "volume"
        raise InputError(f"{have}: LiTS case {n} has no {missing}-{n}.nii[.gz] under {root}")
    return [Case(f"lits-{n}", volumes[n], segs[n]) for n in sorted(volumes)]


def discover_msd(root: str | os.PathLike[str]) -> list[Case]:
    """MSD Task03_Liver training pairs under ``root`` (the folder with ``dataset.json``).

    The pairs listed in ``dataset.json``'s ``training`` section are used when it has one;
    otherwise ``imagesTr`` and ``labelsTr`` are matched by file name.
    """
    root = Path(root)
    images, labels = root / "imagesTr", root / "labelsTr"
    if not images.is_dir() or not labels.is_dir():
        raise InputError(f"{root}: an MSD task folder needs imagesTr/ and labelsTr/")
    pairs: list[tuple[Path, Path]] = []
    dataset = root / "dataset.json"
    if dataset.is_file():
        try:
            training = json.loads(dataset.read_text()).get("training", [])
        except ValueError as exc:
            raise InputError(f"{dataset}: not valid JSON ({exc})") from exc
        for entry in training:
            try:
                img, lab = root / entry["image"], root / entry["label"]
            except (KeyError, TypeError) as exc:
                raise InputError(f"{dataset}: training entry {entry!r} lacks image/label") from exc
            if img.name.startswith("._"):
                continue
            pairs.append((img, lab))
    if not pairs:
        for img in sorted(images.iterdir()):
            if img.name.startswith(".") or not _NII.match(img.name):
                continue
            pairs.append((img, labels / img.name))
    cases = []
    for img, lab in pairs:
        for p in (img, lab):
            if not p.is_file():
                raise InputError(f"{p}: listed for MSD case {img.name} but missing")
        m = _NII.match(img.name)
        stem = m["stem"] if m else img.stem
        cases.append(Case(f"msd-{stem}", img, lab))
    return sorted(cases, key=lambda c: _natural_key(c.case_id))


def _natural_key(text: str) -> list[object]:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", text)]


def explicit_case(
    volume_path: str | os.PathLike[str],
    segmentation_path: str | os.PathLike[str],
    *,
    case_id: str | None = None,
) -> Case:
    """A case from two paths; the id defaults to the volume's name without extension."""
    vol, seg = Path(volume_path), Path(segmentation_path)
    if case_id is None:
        m = _LITS_VOLUME.match(vol.name)
        if m:
            case_id = f"lits-{int(m['n'])}"
        else:
            nm = _NII.match(vol.name)
            case_id = nm["stem"] if nm else vol.stem
    case_id = re.sub(r"[^A-Za-z0-9._-]", "_", case_id).lstrip(".") or "case"
    return Case(case_id, vol, seg)


def discover(paths: Iterable[str | os.PathLike[str]]) -> list[Case]:
    """Cases from each path: a ``VOL:SEG`` pair, an MSD task folder, or a LiTS folder.

    A folder with ``dataset.json`` or ``imagesTr/`` is read as MSD, any other folder as
    LiTS. Cases are returned in order, duplicates (same volume file) once.
    """
    out: list[Case] = []
    seen: set[Path] = set()
    for raw in paths:
        text = os.fspath(raw)
        path = Path(text)
        if ":" in text and not path.exists():
            vol, seg = text.split(":", 1)
            found = [explicit_case(vol, seg)]
        elif path.is_dir():
            if (path / "dataset.json").is_file() or (path / "imagesTr").is_dir():
                found = discover_msd(path)
            else:
                found = discover_lits(path)
            if not found:
                raise InputError(f"{path}: no LiTS or MSD volume/segmentation pairs found")
        elif path.exists():
            raise InputError(f"{path}: a single file; give a folder or a VOLUME:SEGMENTATION pair")
        else:
            raise InputError(f"{path}: no such file or folder")
        for case in found:
            key = case.volume_path.resolve()
            if key not in seen:
                seen.add(key)
                out.append(case)
    return out
