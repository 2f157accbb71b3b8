"""E57, LAS and LAZ uploads checked in the API before any job exists, by reading their headers only
(laspy's header, pye57's XML section: no point is decoded), so that a broken file or one without
points is answered 422 at once, not as a failed job later. The worker's readers
(``pipeline/io.py``) check everything again and read the points.

422 ``unreadable_file``: a LAS/LAZ header laspy refuses (bad version, sizes, VLRs), a LAS shorter
than its header's point records, an E57 whose structure pye57 cannot read; 422 ``empty_geometry``:
a LAS/LAZ whose header counts no point, an E57 without a scan or whose scans hold no point.
"""

from __future__ import annotations

from pathlib import Path

from service.problems import Problem


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


def check_scan_file(path: Path, kind: str, field: str) -> dict:
    """Check the header of an 'e57', 'las' or 'laz' upload; returns what it says (points, scans)."""
    if kind in ("las", "laz"):
        return _check_las(path, kind, field)
    if kind == "e57":
        return _check_e57(path, field)
    return {}


def _check_las(path: Path, kind: str, field: str) -> dict:
    import laspy
    try:
        with laspy.open(str(path)) as reader:
            h = reader.header
            count, offset, record = int(h.point_count), int(h.offset_to_point_data), int(h.point_format.size)
    except Exception as e:   # laspy's own message names the problem
        raise Problem(422, f"File {field!r}: not a readable {kind.upper()} file ({_first_line(e)}).",
                      "unreadable_file", field=field)
    if count == 0:
        raise Problem(422, f"File {field!r}: the {kind.upper()} header counts no point.", "empty_geometry",
                      field=field)
    size = path.stat().st_size
    if kind == "las" and size < offset + count * record:
        raise Problem(422, f"File {field!r}: the LAS header counts {count} points of {record} bytes from byte "
                      f"{offset}, but the file has {size} bytes (truncated?).", "unreadable_file", field=field)
    return {"points": count}


def _check_e57(path: Path, field: str) -> dict:
    import pye57
    try:
        e57 = pye57.E57(str(path))
        try:
            counts = [int(e57.get_header(i).point_count) for i in range(e57.scan_count)]
        finally:
            e57.close()
    except Exception as e:
        raise Problem(422, f"File {field!r}: not a readable E57 file ({_first_line(e)}).", "unreadable_file",
                      field=field)
    if not counts or sum(counts) == 0:
        raise Problem(422, f"File {field!r}: E57 without points ({len(counts)} scan(s)).", "empty_geometry",
                      field=field)
    return {"scans": len(counts), "points": sum(counts)}
