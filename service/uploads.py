"""Streaming multipart parser for ``POST /v1/jobs``: parts go straight to disk, never whole into memory.

Each file part is written into a staging folder while its SHA-256 is computed; its first bytes
are sniffed as soon as they arrive, so a file that is not geometry (415) or too large (413) is
refused before the rest is stored and before any job exists.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import asyncio

from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from service.jsondepth import DepthGauge, TooDeep
from service.problems import Problem
from service.sniff import GEOMETRY, SNIFF_BYTES, sniff

FILE_FIELDS = {
    "reference": GEOMETRY + ("zip",),   # a zip: an RGB-D frame folder (service/archives.py)
    "rescan": GEOMETRY + ("zip",),
    "poses": ("json",),
    "rescan_to_reference": ("json", "xyz"),  # a 4x4 matrix: JSON or 16 numbers as text
}
TEXT_FIELDS = {"config": 1 << 20, "callback_url": 2000, "label": 500}
DRAIN_LIMIT = 64 << 20  # after refusing, read at most this much more so the client sees the answer
DRAIN_TIMEOUT_S = 5.0
MAX_BOUNDARY = 70  # RFC 2046
MAX_PART_HEADER = 8 << 10  # bytes of one part's headers


@dataclass
class _Part:
    name: str = ""
    filename: str | None = None
    path: Path | None = None
    fh: object = None
    head: bytearray = field(default_factory=bytearray)
    size: int = 0
    sha: object = field(default_factory=hashlib.sha256)
    kind: str | None = None
    text: bytearray = field(default_factory=bytearray)
    depth: DepthGauge | None = None  # JSON parts: nesting counted as the bytes arrive


@dataclass
class ParsedUpload:
    files: dict[str, dict]  # name -> {"path", "kind", "size", "sha256", "filename"}
    fields: dict[str, str]
    digest: str  # of everything received, for Idempotency-Key comparison


class _Collector:
    def __init__(self, staging: Path, max_bytes: int, file_fields: dict | None = None,
                 text_fields: dict | None = None):
        self.staging = staging
        self.max_bytes = max_bytes
        self.file_fields = FILE_FIELDS if file_fields is None else file_fields
        self.text_fields = TEXT_FIELDS if text_fields is None else text_fields
        self.cur: _Part | None = None
        self.hname = bytearray()
        self.hval = bytearray()
        self.headers: dict[str, bytes] = {}
        self.files: dict[str, dict] = {}
        self.fields: dict[str, str] = {}
        self.seen: set[str] = set()

    # python-multipart callbacks ------------------------------------------------
    def on_part_begin(self):
        self.cur = _Part()
        self.headers = {}

    def on_header_field(self, data, start, end):
        self.hname += data[start:end]
        self._header_room()

    def on_header_value(self, data, start, end):
        self.hval += data[start:end]
        self._header_room()

    def _header_room(self):
        if len(self.hname) + len(self.hval) + sum(len(k) + len(v) for k, v in self.headers.items()) > MAX_PART_HEADER:
            raise Problem(400, f"A part's headers are longer than {MAX_PART_HEADER} bytes.", "bad_multipart")

    def on_header_end(self):
        self.headers[bytes(self.hname).decode("latin-1").lower()] = bytes(self.hval)
        self.hname.clear()
        self.hval.clear()

    def on_headers_finished(self):
        disp, opts = parse_options_header(self.headers.get("content-disposition", b""))
        name = opts.get(b"name", b"").decode("utf-8", "replace")
        filename = opts.get(b"filename")
        part = self.cur
        part.name = name
        part.filename = filename.decode("utf-8", "replace") if filename is not None else None
        if name not in self.file_fields and name not in self.text_fields:
            raise Problem(422, f"Unknown form field {name!r}.", "unknown_field")
        if name in self.seen:
            raise Problem(422, f"Form field {name!r} given twice.", "duplicate_field")
        self.seen.add(name)
        if name in self.file_fields:
            part.path = self.staging / f".{name}.part"
            part.fh = open(part.path, "wb")
            if "json" in self.file_fields[name]:  # dropped once the part is sniffed as something else
                part.depth = DepthGauge()

    def on_part_data(self, data, start, end):
        part = self.cur
        chunk = data[start:end]
        if part.fh is None:  # a text field
            part.text += chunk
            if len(part.text) > self.text_fields[part.name]:
                raise Problem(422, f"Form field {part.name!r} is longer than {self.text_fields[part.name]} bytes.",
                              "field_too_long")
            return
        part.size += len(chunk)
        if part.size > self.max_bytes:
            raise Problem(413, f"File {part.name!r} exceeds the upload limit of {self.max_bytes} bytes.",
                          "file_too_large", max_bytes=self.max_bytes)
        if part.depth is not None:
            self._feed_depth(part, chunk)
        if part.kind is None:
            part.head += chunk[: SNIFF_BYTES - len(part.head)]
            if len(part.head) >= SNIFF_BYTES:
                self._check_kind(part)
        part.sha.update(chunk)
        part.fh.write(chunk)

    def on_part_end(self):
        part = self.cur
        if part.fh is None:
            try:
                self.fields[part.name] = bytes(part.text).decode("utf-8")
            except UnicodeDecodeError:
                raise Problem(422, f"Form field {part.name!r} is not UTF-8.", "bad_field")
            return
        if part.kind is None:
            self._check_kind(part)
        part.fh.close()
        if part.depth is not None and (part.depth.depth or part.depth.in_string):
            raise Problem(422, f"File {part.name!r} is not complete JSON (unclosed brackets or string).",
                          "bad_json", field=part.name)
        part.fh = None
        ext = "json" if part.kind == "json" else part.kind
        final = self.staging / f"{part.name}.{ext}"
        part.path.replace(final)
        self.files[part.name] = {"path": final, "kind": part.kind, "size": part.size,
                                 "sha256": part.sha.hexdigest(), "filename": part.filename}
        self.cur = None

    def _check_kind(self, part: _Part):
        kind = sniff(bytes(part.head))
        allowed = self.file_fields[part.name]
        if kind not in allowed:
            what = "empty" if not part.head else (kind or "unknown")
            raise Problem(415, f"File {part.name!r} is {what}, not one of: {', '.join(allowed)}.",
                          "unsupported_media_type", field=part.name, detected=kind)
        part.kind = kind
        if kind != "json":
            part.depth = None

    def _feed_depth(self, part: _Part, data: bytes):
        try:
            part.depth.feed(data)
        except TooDeep as e:
            raise Problem(422, f"File {part.name!r}: {e}.", "bad_json", field=part.name)

    def close(self):
        if self.cur is not None and self.cur.fh is not None:
            self.cur.fh.close()


async def parse_job_upload(request: Request, staging: Path, max_bytes: int,
                           body_timeout_s: float = 30.0, min_rate: float = 0.0, file_fields: dict | None = None,
                           text_fields: dict | None = None) -> ParsedUpload:
    """Parse the multipart body as it streams in. 408 when nothing arrives for body_timeout_s, or
    when, past body_timeout_s, the body has come at less than min_rate bytes/s on average (a
    client trickling a byte now and then holds a slot as long as a stalled one). ``file_fields``
    and ``text_fields``: the form's fields (default: POST /v1/jobs's)."""
    file_fields = FILE_FIELDS if file_fields is None else file_fields
    text_fields = TEXT_FIELDS if text_fields is None else text_fields
    ctype, opts = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data":
        raise Problem(415, f"{request.method} {request.url.path} takes multipart/form-data.", "unsupported_media_type")
    boundary = opts.get(b"boundary")
    if not boundary:
        raise Problem(400, "multipart/form-data without a boundary.", "bad_multipart")
    if len(boundary) > MAX_BOUNDARY:
        raise Problem(400, f"The multipart boundary is longer than {MAX_BOUNDARY} characters (RFC 2046).",
                      "bad_multipart")
    declared = request.headers.get("content-length")
    ceiling = len(file_fields) * max_bytes + sum(text_fields.values()) + (1 << 20)
    if declared and declared.isdigit() and int(declared) > ceiling:  # cannot fit: refuse before reading
        raise Problem(413, f"The request ({declared} bytes) exceeds what the upload limit of {max_bytes} bytes "
                      "per file allows.", "file_too_large", max_bytes=max_bytes)
    col = _Collector(staging, max_bytes, file_fields, text_fields)
    callbacks = {k: getattr(col, k) for k in ("on_part_begin", "on_part_data", "on_part_end", "on_header_field",
                                              "on_header_value", "on_header_end", "on_headers_finished")}
    stream = request.stream()
    t0, received = time.monotonic(), 0
    try:
        parser = MultipartParser(boundary, callbacks)
        while True:
            try:
                chunk = await asyncio.wait_for(stream.__anext__(), body_timeout_s)
            except StopAsyncIteration:
                break
            except asyncio.TimeoutError:
                raise Problem(408, f"The upload sent nothing for {body_timeout_s:g} s.", "request_timeout",
                              {"Connection": "close"})
            if chunk:
                received += len(chunk)
                elapsed = time.monotonic() - t0
                if min_rate and elapsed > body_timeout_s and received < min_rate * elapsed:
                    raise Problem(408, f"The upload comes in at {received / elapsed:.0f} bytes/s, below "
                                  f"{min_rate:g} bytes/s.", "request_timeout", {"Connection": "close"})
                parser.write(chunk)
        parser.finalize()
    except Problem as e:
        col.close()
        if e.status != 408:
            await _drain(stream)
        raise
    except ClientDisconnect:
        col.close()
        raise Problem(400, "The client went away during the upload.", "client_disconnected")
    except RecursionError:
        col.close()
        raise Problem(400, "Malformed multipart body.", "bad_multipart", {"Connection": "close"})
    except Exception as e:  # malformed multipart
        col.close()
        raise Problem(400, f"Malformed multipart body: {str(e)[:200]}", "bad_multipart", {"Connection": "close"})
    finally:
        col.close()
    digest = hashlib.sha256(json.dumps(
        {"files": {k: v["sha256"] for k, v in col.files.items()}, "fields": col.fields}, sort_keys=True).encode())
    return ParsedUpload(col.files, col.fields, digest.hexdigest())


async def _drain(stream) -> None:
    """Read (and drop) a little more of a refused body, so the client sees the answer; bounded."""
    n = 0

    async def run():
        nonlocal n
        async for chunk in stream:
            n += len(chunk)
            if n > DRAIN_LIMIT:
                break

    try:
        await asyncio.wait_for(run(), DRAIN_TIMEOUT_S)
    except Exception:
        pass
