"""Atomic, durable file writes: a reader sees the old file or the new one, never a torn one.

One policy for every file anatomap writes in place (results, reports, job files,
phantoms, scenario files):

1. the data goes to a temporary sibling of the target, ``.tmp-<12 hex>-<name>`` — hidden
   (directory scans skip dot files), unique per write (concurrent writers never share
   it), in the same directory (so the rename cannot cross filesystems) and ending with
   the target's name (so writers that pick a format by suffix, such as nibabel's
   ``.nii.gz``, still do);
2. the temporary file is flushed and ``fsync``'d;
3. it is ``os.replace``'d over the target (atomic on POSIX and Windows);
4. the parent directory is ``fsync``'d, so the rename itself survives a power cut.

If the writer raises, the temporary file is removed and the target is left untouched.

- :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_write_json` —
  whole-content writes;
- :func:`atomic_path` — a context manager yielding the temporary path, for writers that
  want a file name or open the file themselves (numpy, nibabel, matplotlib, trimesh);
- :func:`fsync_file`, :func:`fsync_dir` — the flush-to-disk steps on their own, for
  writers that build a whole directory and rename it (the scenario store).

Only the standard library is used, so any module (including the service's worker before
numpy is imported) can use it.
"""

from __future__ import annotations

import errno
import json
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

__all__ = [
    "TEMP_PREFIX",
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "fsync_dir",
    "fsync_file",
    "temp_sibling",
]

#: Prefix of every temporary file or directory written beside its target.
TEMP_PREFIX = ".tmp-"

# Filesystems that cannot fsync a directory say so with one of these; the data itself
# has been fsync'd by then, so the write is still atomic, only the rename may be lost.
_DIR_FSYNC_UNSUPPORTED = {errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EBADF}


def temp_sibling(path: str | os.PathLike[str]) -> Path:
    """A fresh hidden temporary path beside ``path``: ``<dir>/.tmp-<12 hex>-<name>``.

    Parameters
    ----------
    path : path-like
        The target file or directory.

    Returns
    -------
    Path
        A path in the same directory that does not exist yet (the name is random).
    """
    path = Path(path)
    return path.with_name(f"{TEMP_PREFIX}{uuid.uuid4().hex[:12]}-{path.name}")


def fsync_file(path: str | os.PathLike[str]) -> None:
    """Flush the file at ``path`` to disk (``fsync`` through a fresh descriptor).

    Parameters
    ----------
    path : path-like
        An existing regular file.
    """
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """Flush the directory entry list of ``path`` to disk, making earlier renames durable.

    A no-op on Windows (which cannot open directories) and on filesystems that do not
    support ``fsync`` on a directory.

    Parameters
    ----------
    path : path-like
        An existing directory.
    """
    if os.name == "nt":
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in _DIR_FSYNC_UNSUPPORTED:
            raise
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary sibling path to write; on success it replaces ``path`` atomically.

    The body must create the file at the yielded path (by name or by opening it). When the
    body returns, the file is ``fsync``'d, renamed over ``path`` and the parent directory
    is ``fsync``'d. When the body raises, the temporary file is removed, ``path`` is left
    as it was and the exception propagates.

    Parameters
    ----------
    path : path-like
        The target file. Its directory must exist.

    Yields
    ------
    Path
        The temporary file to write (``<dir>/.tmp-<12 hex>-<name>``, not yet existing).

    Examples
    --------
    >>> with atomic_path(out / "arrays.npz") as tmp:  # doctest: +SKIP
    ...     np.savez(tmp, x=x)
    """
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically and durably (see the module docstring).

    Parameters
    ----------
    path : path-like
        The target file. Its directory must exist.
    data : bytes
        The whole new content.
    """
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically and durably (see the module docstring).

    Parameters
    ----------
    path : path-like
        The target file. Its directory must exist.
    text : str
        The whole new content (newlines are written as given, not translated).
    encoding : str
        Text encoding, UTF-8 by default.
    """
    atomic_write_bytes(path, text.encode(encoding))


def atomic_write_json(path: str | os.PathLike[str], doc: Any, **json_kwargs: Any) -> None:
    """Write ``doc`` as JSON to ``path`` atomically and durably.

    The content is exactly ``json.dumps(doc, **json_kwargs)`` (UTF-8, no trailing
    newline). Note :func:`json.dumps` writes non-finite floats as ``NaN`` / ``Infinity``
    unless ``allow_nan=False`` is passed (then they raise ``ValueError`` and ``path`` is
    left untouched).

    Parameters
    ----------
    path : path-like
        The target file. Its directory must exist.
    doc : Any
        The JSON document.
    **json_kwargs
        Passed to :func:`json.dumps` (``indent``, ``sort_keys``, ``separators``,
        ``default``, ``allow_nan``, ...).
    """
    atomic_write_text(path, json.dumps(doc, **json_kwargs))
