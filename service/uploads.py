"""Streaming multipart upload of a volume + segmentation pair, straight to disk.

The request body is parsed as it arrives (``python_multipart.MultipartParser``) and each
file part is written to its own file in chunks; the body is never held in memory. A body
over the limit is refused with :class:`~anatomap.service.errors.UploadTooLarge` (413): at once
when ``Content-Length`` says so, otherwise as soon as the running count passes it.
"""

from __future__ import annotations

import os
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from fastapi import Request
from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from anatomap.service.errors import UploadError, UploadTooLarge

__all__ = ["FILE_FIELDS", "UploadedPair", "receive_pair"]

FILE_FIELDS = ("volume", "segmentation")
TEXT_FIELDS = ("case_id",)
_SUFFIXES = (".nii.gz", ".nii")
_MAX_TEXT = 256


@dataclass
class UploadedPair:
    dir: Path
    files: dict[str, Path] = field(default_factory=dict)
    filenames: dict[str, str] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)


def _safe_name(filename: str) -> str:
    """The client's file name reduced to a safe basename that keeps its NIfTI suffix
    (the pipeline reads the case id, e.g. ``volume-3`` → ``lits-3``, from it)."""
    base = re.sub(r"[^A-Za-z0-9._-]", "_", filename.replace("\\", "/").rsplit("/", 1)[-1])
    base = base.lstrip(".")[-128:]
    lower = base.lower()
    for suffix in _SUFFIXES:
        if lower.endswith(suffix):
            return base if len(base) > len(suffix) else f"upload{suffix}"
    raise UploadError(f"file {filename!r}: expected a NIfTI file ending in .nii or .nii.gz")


class _Receiver:
    def __init__(self, dest: Path) -> None:
        self.pair = UploadedPair(dest)
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._name = ""
        self._out: IO[bytes] | None = None
        self._text = bytearray()
        self.error: Exception | None = None

    def callbacks(self) -> dict[str, object]:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": self._on_header_field,
            "on_header_value": self._on_header_value,
            "on_header_end": self._on_header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
        }

    def _part_begin(self) -> None:
        self._headers = {}
        self._name = ""
        self._text = bytearray()

    def _on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def _on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def _on_header_end(self) -> None:
        self._headers[self._header_field.strip().lower()] = self._header_value.strip()
        self._header_field = self._header_value = b""

    def _headers_finished(self) -> None:
        disposition, options = parse_options_header(self._headers.get(b"content-disposition", b""))
        if disposition != b"form-data" or b"name" not in options:
            raise UploadError("multipart part without a Content-Disposition form-data name")
        self._name = options[b"name"].decode("utf-8", "replace")
        if self._name in FILE_FIELDS:
            if self._name in self.pair.files:
                raise UploadError(f"field {self._name!r} given twice")
            filename = options.get(b"filename", b"").decode("utf-8", "replace")
            path = self.pair.dir / self._name / _safe_name(filename)
            path.parent.mkdir()
            self.pair.files[self._name] = path
            self.pair.filenames[self._name] = filename
            self._out = open(path, "wb")  # noqa: SIM115 - closed in _part_end
        elif self._name not in TEXT_FIELDS:
            raise UploadError(
                f"unexpected form field {self._name!r}; expected {list(FILE_FIELDS + TEXT_FIELDS)}"
            )

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        if self._out is not None:
            self._out.write(data[start:end])
        else:
            self._text += data[start:end]
            if len(self._text) > _MAX_TEXT:
                raise UploadError(f"field {self._name!r} is longer than {_MAX_TEXT} bytes")

    def _part_end(self) -> None:
        if self._out is not None:
            self._out.flush()
            os.fsync(self._out.fileno())
            self._out.close()
            self._out = None
        elif self._name:
            self.pair.fields[self._name] = self._text.decode("utf-8", "replace")

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None


async def receive_pair(request: Request, dest: Path, *, max_bytes: int) -> UploadedPair:
    """Stream the multipart body of ``request`` into ``dest`` (created; removed on error)."""
    length = request.headers.get("content-length")
    length = (length or "").strip()
    if length.isascii() and length.isdigit() and int(length) > max_bytes:
        raise UploadTooLarge(f"upload of {int(length)} bytes exceeds the limit of {max_bytes}")
    content_type, options = parse_options_header(request.headers.get("content-type", ""))
    if content_type != b"multipart/form-data" or not options.get(b"boundary"):
        raise UploadError("expected a multipart/form-data body with a boundary")
    dest.mkdir(parents=True, exist_ok=False)
    receiver = _Receiver(dest)
    try:
        parser = MultipartParser(options[b"boundary"], receiver.callbacks())  # type: ignore[arg-type]
        received = 0
        async for chunk in request.stream():
            received += len(chunk)
            if received > max_bytes:
                raise UploadTooLarge(f"upload exceeds the limit of {max_bytes} bytes")
            parser.write(chunk)
        parser.finalize()
        missing = [f for f in FILE_FIELDS if f not in receiver.pair.files]
        if missing:
            raise UploadError(f"missing file field(s) {missing}; send volume and segmentation")
        receiver.close()
        return receiver.pair
    except MultipartParseError as exc:
        receiver.close()
        shutil.rmtree(dest, ignore_errors=True)
        raise UploadError(f"malformed multipart body: {exc}") from exc
    except BaseException:
        receiver.close()
        shutil.rmtree(dest, ignore_errors=True)
        raise
