"""What a file is, from its first bytes (never from its name): geometry formats and JSON."""

from __future__ import annotations

import re

GEOMETRY = ("ply", "obj", "glb", "off", "pcd", "xyz", "npy")
SNIFF_BYTES = 4096

_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_XYZ_LINE = re.compile(rf"^\s*{_NUM}(?:[\s,;]+{_NUM}){{2,}}\s*$")
_OBJ_KEYS = ("v", "vn", "vt", "f", "o", "g", "s", "mtllib", "usemtl", "l", "p", "vp")


def sniff(head: bytes) -> str | None:
    """'ply', 'obj', 'glb', 'off', 'pcd', 'xyz', 'npy', 'json', or None for anything else."""
    if not head:
        return None
    if head.startswith(b"ply\n") or head.startswith(b"ply\r\n"):
        return "ply"
    if head.startswith(b"glTF"):
        return "glb"
    if head.startswith(b"\x93NUMPY"):
        return "npy"
    if b"\x00" in head:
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
    first = stripped.split("\n", 1)[0].strip()
    if first in ("OFF", "COFF", "NOFF", "CNOFF", "STOFF") or re.match(r"^(C|N|ST)?OFF\s+\d", first):
        return "off"
    lines = [ln.strip() for ln in stripped.splitlines()]
    if len(text) >= SNIFF_BYTES:  # the last line may be cut
        lines = lines[:-1] or lines
    content = [ln for ln in lines if ln and not ln.startswith("#")]
    comments = [ln for ln in lines if ln.startswith("#")]
    if any(ln.upper().startswith("# .PCD") for ln in comments) or (content and content[0].startswith("VERSION")
                                                                    and any(ln.startswith("FIELDS") for ln in content)):
        return "pcd"
    if content and all(ln.split(None, 1)[0] in _OBJ_KEYS for ln in content) and any(
            ln.startswith("v ") for ln in content):
        return "obj"
    if not content and comments and any("obj" in c.lower() or "wavefront" in c.lower() for c in comments):
        return "obj"
    if content and all(_XYZ_LINE.match(ln) for ln in content):
        return "xyz"
    return None
