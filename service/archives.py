"""A zip upload of an RGB-D frame folder (``reference`` or ``rescan``), checked and unpacked in
the API before any job exists, so that a bad archive is answered 4xx at once.

Refused (problem+json): more than ``limits.ARCHIVE_MAX_FILES`` entries, more than
``limits.ARCHIVE_MAX_UNPACKED_BYTES`` unpacked (as declared, and again as the bytes come out:
a lying header does not get further), a packing ratio above ``limits.ARCHIVE_MAX_RATIO`` (a zip
bomb), entries whose name is absolute, has a drive letter, a backslash or a ``..`` part, is
deeper than ``limits.ARCHIVE_MAX_DEPTH`` folders or repeats another, symbolic links, encrypted
entries, a broken archive (bad CRC, truncated), and an archive that is not an RGB-D frame folder
(``pipeline.rgbd.find_layout`` on the names: no intrinsics, depth images without poses...).
Entries are written with ``O_EXCL | O_NOFOLLOW`` under the destination only.
"""

from __future__ import annotations

import os
import shutil
import stat
import zipfile
from pathlib import Path, PurePosixPath

from pipeline.errors import InputError
from pipeline.rgbd import find_layout  # names only: the standard library, no open3d
from service import limits
from service.problems import Problem

CHUNK = 1 << 20


def _bad(detail: str, field: str, code: str = "bad_archive", status: int = 422) -> Problem:
    return Problem(status, f"File {field!r}: {detail}", code, field=field)


def _safe_name(name: str, field: str) -> PurePosixPath:
    if "\\" in name or "\x00" in name:
        raise _bad(f"the archive entry {name[:200]!r} has a backslash or NUL in its name.", field)
    p = PurePosixPath(name)
    if p.is_absolute() or (p.parts and len(p.parts[0]) == 2 and p.parts[0][1] == ":"):
        raise _bad(f"the archive entry {name[:200]!r} is an absolute path.", field)
    if any(part == ".." for part in p.parts):
        raise _bad(f"the archive entry {name[:200]!r} climbs out of the folder (..).", field)
    parts = [x for x in p.parts if x != "."]
    if not parts:
        raise _bad("an archive entry has an empty name.", field)
    if len(parts) > limits.ARCHIVE_MAX_DEPTH + 1:
        raise _bad(f"the archive entry {name[:200]!r} is more than {limits.ARCHIVE_MAX_DEPTH} folders deep.", field)
    if any(len(x) > limits.ARCHIVE_MAX_NAME for x in parts):
        raise _bad(f"an archive entry's name has a part longer than {limits.ARCHIVE_MAX_NAME} characters.", field)
    return PurePosixPath(*parts)


def unpack_rgbd_zip(archive: Path, dest: Path, field: str) -> dict:
    """Check ``archive`` and unpack it into the new folder ``dest``; returns what was unpacked:
    ``{"files", "unpacked_bytes", "layout", "frames"}``. Raises :class:`Problem` (413 for the size
    limits, 422 otherwise); ``dest`` is removed then."""
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError, ValueError) as e:
        raise _bad(f"not a readable zip archive ({str(e)[:200]}).", field)
    with zf:
        infos = zf.infolist()
        if len(infos) > limits.ARCHIVE_MAX_FILES:
            raise _bad(f"the archive holds {len(infos)} entries, more than {limits.ARCHIVE_MAX_FILES}.", field,
                       "archive_too_large", 413)
        files, seen = [], set()
        declared, packed = 0, 0
        for info in infos:
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise _bad(f"the archive entry {info.filename[:200]!r} is a symbolic link.", field)
            if info.flag_bits & 0x1:
                raise _bad(f"the archive entry {info.filename[:200]!r} is encrypted.", field)
            name = _safe_name(info.filename, field)
            if info.is_dir():
                continue
            if str(name) in seen:
                raise _bad(f"the archive entry {str(name)[:200]!r} appears twice.", field)
            seen.add(str(name))
            declared += info.file_size
            packed += info.compress_size
            if info.file_size > CHUNK and info.file_size > limits.ARCHIVE_MAX_RATIO * max(info.compress_size, 1):
                raise _bad(f"the archive entry {info.filename[:200]!r} unpacks {info.file_size / max(info.compress_size, 1):.0f}"
                           f" times its packed size (more than {limits.ARCHIVE_MAX_RATIO:g}: a zip bomb?).", field,
                           "archive_too_large", 413)
            files.append((info, name))
        if declared > limits.ARCHIVE_MAX_UNPACKED_BYTES:
            raise _bad(f"the archive unpacks to {declared} bytes, more than {limits.ARCHIVE_MAX_UNPACKED_BYTES}.", field,
                       "archive_too_large", 413)
        if declared > CHUNK and declared > limits.ARCHIVE_MAX_RATIO * max(packed, 1):
            raise _bad(f"the archive unpacks {declared / max(packed, 1):.0f} times its packed size (more than "
                       f"{limits.ARCHIVE_MAX_RATIO:g}: a zip bomb?).", field, "archive_too_large", 413)
        try:
            layout = find_layout(str(n) for _, n in files)
        except InputError as e:
            raise _bad(f"RGB-D folder: {e}", field, "bad_rgbd")
        dest.mkdir()
        try:
            written = _extract(zf, files, dest, field)
        except BaseException:
            shutil.rmtree(dest, ignore_errors=True)
            raise
    return {"files": len(files), "unpacked_bytes": written, "layout": layout.kind, "frames": len(layout.frames)}


def _extract(zf: zipfile.ZipFile, files, dest: Path, field: str) -> int:
    total = 0
    root = dest.resolve()
    for info, name in files:
        target = dest.joinpath(*name.parts)
        n = 0
        try:
            target.parent.mkdir(parents=True, exist_ok=True)   # fails where a file has the folder's name
            if not target.parent.resolve().is_relative_to(root):   # no link can be there: checked anyway
                raise _bad(f"the archive entry {str(name)[:200]!r} leaves the folder.", field)
            fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
            with os.fdopen(fd, "wb") as out, zf.open(info) as src:
                while True:
                    chunk = src.read(CHUNK)
                    if not chunk:
                        break
                    n += len(chunk)
                    total += len(chunk)
                    if n > info.file_size or total > limits.ARCHIVE_MAX_UNPACKED_BYTES:
                        raise _bad(f"the archive entry {str(name)[:200]!r} unpacks to more than it declares.", field,
                                   "archive_too_large", 413)
                    out.write(chunk)
        except (zipfile.BadZipFile, EOFError, NotImplementedError, RuntimeError, ValueError, OSError) as e:
            raise _bad(f"the archive entry {str(name)[:200]!r} cannot be unpacked ({type(e).__name__}: "
                       f"{str(e)[:200]}).", field)
    return total
