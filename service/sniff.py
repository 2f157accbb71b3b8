"""What a file is, from its first bytes (never from its name): geometry formats, zip archives and JSON.

Formats with a binary body are recognised by their signature and header, so their binary data
may follow (binary PLY, binary and binary_compressed PCD, GLB, NPY, binary OFF, E57, LAS and LAZ,
a zip archive's first entry); the text-only formats (OBJ, XYZ, JSON) must be text: UTF-8 without
NUL bytes.
"""

from __future__ import annotations

import re
import struct

GEOMETRY = ("ply", "obj", "glb", "off", "pcd", "xyz", "npy", "e57", "las", "laz")
SNIFF_BYTES = 4096

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_XYZ_LINE = re.compile(rf"^\s*{_NUM}(?:[\s,;]+{_NUM}){{2,}}\s*$")
_OBJ_KEYS = ("v", "vn", "vt", "f", "o", "g", "s", "mtllib", "usemtl", "l", "p", "vp")
_PLY_FORMAT = re.compile(rb"^format[ \t]+(ascii|binary_little_endian|binary_big_endian)[ \t]+1\.0[ \t]*\r?$", re.M)
_PLY_HEADER_KEYS = (b"format", b"comment", b"obj_info", b"element", b"property", b"end_header")
_PCD_KEYS = {"VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA"}
_PCD_DATA = re.compile(rb"^DATA[ \t]+(ascii|binary|binary_compressed)[ \t]*\r?$", re.M)
_OFF_FIRST = re.compile(r"^(?:ST)?C?N?4?n?OFF(?:\s+BINARY)?$|^(?:ST)?C?N?4?n?OFF\s+\d")


def _ply(head: bytes) -> bool:
    if not (head.startswith(b"ply\n") or head.startswith(b"ply\r\n")):
        return False
    end = head.find(b"end_header")
    header = head[: end if end >= 0 else len(head)]
    if not _PLY_FORMAT.search(header):
        return False
    lines = [ln.strip() for ln in header.split(b"\n")[1:]]
    if end < 0 and len(head) >= SNIFF_BYTES:  # the header goes on past the window: its last line may be cut
        lines = lines[:-1]
    return all(not ln or ln.split(None, 1)[0] in _PLY_HEADER_KEYS for ln in lines)


def _pcd(head: bytes) -> bool:
    m = _PCD_DATA.search(head)
    if m is None:
        return False
    try:
        header = head[: m.start()].decode("ascii")
    except UnicodeDecodeError:
        return False
    keys = []
    for ln in header.splitlines():
        ln = ln.strip()
        if not ln or ln.startswith("#"):
            continue
        keys.append(ln.split(None, 1)[0])
    return bool(keys) and all(k in _PCD_KEYS for k in keys) and "FIELDS" in keys


def _glb(head: bytes) -> bool:
    if len(head) < 12 or not head.startswith(b"glTF"):
        return False
    version, length = struct.unpack_from("<II", head, 4)
    return version in (1, 2) and length >= 12


def _npy(head: bytes) -> bool:
    return len(head) >= 10 and head.startswith(b"\x93NUMPY") and head[6] in (1, 2, 3)


def _e57(head: bytes) -> bool:
    """ASTM E2807: the file signature, then the major version (1) as a 32-bit integer."""
    return len(head) >= 12 and head.startswith(b"ASTM-E57") and struct.unpack_from("<I", head, 8)[0] == 1


def _las(head: bytes) -> str | None:
    """'las' or 'laz' (LASzip sets bit 7 of the point data format id) for a LAS 1.x header."""
    if len(head) < 105 or not head.startswith(b"LASF") or head[24] != 1 or head[25] > 4:
        return None
    return "laz" if head[104] & 0x80 else "las"


_ZIP_METHODS = {0, 8, 9, 12, 14}   # stored, deflate, deflate64, bzip2, lzma


def _zip(head: bytes) -> bool:
    """A zip archive: a local file header with a known method and a name of printable characters."""
    if len(head) < 31 or not head.startswith(b"PK\x03\x04"):
        return False
    method, name_len = struct.unpack_from("<H", head, 8)[0], struct.unpack_from("<H", head, 26)[0]
    name = head[30:30 + name_len]
    return method in _ZIP_METHODS and name_len >= 1 and all(32 <= b < 127 or b >= 128 for b in name)


def _off(head: bytes) -> bool:
    first = head.split(b"\n", 1)[0].strip()
    try:
        text = first.decode("ascii")
    except UnicodeDecodeError:
        return False
    return bool(_OFF_FIRST.match(text))


def sniff(head: bytes) -> str | None:
    """'ply', 'obj', 'glb', 'off', 'pcd', 'xyz', 'npy', 'e57', 'las', 'laz', 'zip', 'json', or None
    for anything else."""
    if not head:
        return None
    if _ply(head):
        return "ply"
    if _e57(head):
        return "e57"
    las = _las(head)
    if las:
        return las
    if _zip(head):
        return "zip"
    if _glb(head):
        return "glb"
    if _npy(head):
        return "npy"
    if _off(head.lstrip(b" \t\r\n")):
        return "off"
    if _pcd(head):
        return "pcd"
    if b"\x00" in head:  # the text formats below never hold NUL bytes
        return None
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as e:  # a multi-byte character cut at the end of the window
        if e.start < len(head) - 4:
            return None
        text = head[: e.start].decode("utf-8")
    stripped = text.lstrip("\ufeff \t\r\n")
    if not stripped:
        return None
    if stripped[0] in "{[":
        return "json"
    lines = [ln.strip() for ln in stripped.splitlines()]
    if len(text) >= SNIFF_BYTES:  # the last line may be cut
        lines = lines[:-1] or lines
    content = [ln for ln in lines if ln and not ln.startswith("#")]
    comments = [ln for ln in lines if ln.startswith("#")]
    if any(ln.upper().startswith("# .PCD") for ln in comments) and content and content[0].split(None, 1)[0] in _PCD_KEYS:
        return "pcd"  # a PCD header longer than the window
    if content and all(ln.split(None, 1)[0] in _OBJ_KEYS for ln in content) and any(
            ln.startswith("v ") for ln in content):
        return "obj"
    if not content and comments and any("obj" in c.lower() or "wavefront" in c.lower() for c in comments):
        return "obj"
    if content and all(_XYZ_LINE.match(ln) for ln in content):
        return "xyz"
    return None
