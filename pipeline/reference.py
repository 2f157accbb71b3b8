"""The reference's half of a run, computed once and reused: :class:`ReferenceCache`.

A scene (``ocm scene``, ``/v1/scenes``) keeps one reference scan and gets a rescan at every
visit. What depends on the reference alone is the same at every visit, so
:func:`pipeline.pipeline.run_methods` (``reference_cache=``) takes it from the cache when it
is there and stores it when it is not:

==============  =============================================  ==========================================
product         what                                           depends on (besides the reference's bytes)
==============  =============================================  ==========================================
``scan``        the loaded reference (:class:`~pipeline.scan.Scan`: points sampled, colours)  ``input``
``up``          the reference's up (the alignment stage's floor estimate)  ``input``, ``alignment``
``views``       the generated viewpoints and the working frame (no poses only)  ``input``, ``alignment``, ``views``
``depths``      the reference's renders from those views (depth  ... and ``detection``
                and the point each pixel shows)
``supervoxels`` the reference's supervoxels in the working frame  ``input``, ``alignment``, ``supervoxels``
``coverage``    step 1's share of the reference the views see  as ``depths``
``thinned``     the reference thinned for the descriptors  ``input``, ``alignment``, ``descriptor``
``descriptors`` the reference's side of the matching (points,  ``input``, ``alignment``, ``views``,
                descriptors), only when it depends on the      ``descriptor``, ``registration``
                reference alone (below)
``alignment``   the alignment stage's thinned reference with   ``input``, ``alignment``
                normals, its coarse copy, kd-tree and dominant
                normal directions (``alignment.ReferenceCloud``)
``tree``        the cKDTree of the reference's working points  ``input``, ``alignment``
                (steps 1, 3 and 4 query it)
``geometry``    step 4's normals and floor height of every     ``input``, ``alignment``
                reference point (``objects.ScanGeometry``)
==============  =============================================  ==========================================

Each product is stored under a key made of its name, this module's format version, the
reference's digest and the config sections it depends on, so a config change is a miss
(and a new entry), never a stale hit. Products that hold a working frame are used only when
the run's working frame is the same (a revisit with poses whose up differs recomputes them).
A run with poses renders its own views: ``views``, ``depths``, ``coverage`` and ``descriptors``
are neither used nor stored.

The reference's descriptors depend on the reference alone only with ``registration.match_region``
``scene`` and a descriptor without a shared frame (FPFH): by default (``detections``) each side is
described near its own initial detections, which the rescan decides, and the DGCNN's room frame is
the two scans' joint bounding box; then they are computed at every run.

Cached values are the very arrays an uncached run computes (pickled losslessly), so a cached run
gives the same result as an uncached one (tests/test_scenes.py). An entry is one file: a pickle
whose arrays are kept out of band, each stored raw after it (64-byte aligned), so a read maps the
file (copy-on-write) and the arrays are views of it instead of copies (the depth renders are
~40 MB; reading them through a plain pickle cost ~0.07 s a revisit). Writes are atomic (temporary
file, then rename): runs that share a cache never see half an entry; two that miss at once
both compute and the last rename wins (the values are equal).
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
import pickle
import shutil
import struct
import tempfile
from pathlib import Path

FORMAT_VERSION = 4
MAGIC = b"OCMREF2\n"
_ALIGN = 64
DEPENDS = {
    "scan": ("input",),
    "up": ("input", "alignment"),
    "views": ("input", "alignment", "views"),
    "depths": ("input", "alignment", "views", "detection"),
    "supervoxels": ("input", "alignment", "supervoxels"),
    "coverage": ("input", "alignment", "views", "detection"),
    "thinned": ("input", "alignment", "descriptor"),
    "descriptors": ("input", "alignment", "views", "descriptor", "registration"),
    "alignment": ("input", "alignment"),
    "tree": ("input", "alignment"),
    "geometry": ("input", "alignment"),
}


def write_entry(fh, value) -> None:
    """``value`` pickled (protocol 5) with its contiguous arrays out of band: MAGIC, the pickle's
    length and the buffers' count and lengths (little-endian uint64), the pickle, then each
    buffer's raw bytes at a ``_ALIGN``-byte boundary."""
    buffers: list[pickle.PickleBuffer] = []
    data = pickle.dumps(value, protocol=5, buffer_callback=buffers.append)
    raws = [b.raw() for b in buffers]
    head = MAGIC + struct.pack(f"<{2 + len(raws)}Q", len(data), len(raws), *(r.nbytes for r in raws))
    fh.write(head)
    fh.write(data)
    pos = len(head) + len(data)
    for r in raws:
        pad = -pos % _ALIGN
        fh.write(b"\0" * pad)
        fh.write(r)
        pos += pad + r.nbytes


def read_entry(path: str | Path):
    """The value :func:`write_entry` stored. The file is mapped copy-on-write: its arrays are
    views of the mapping (writable; a write changes this process's copy only, never the file)."""
    with open(path, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if size < len(MAGIC) + 16:
            raise ValueError("not a reference cache entry")
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_COPY)
    view = memoryview(mm)
    if bytes(view[:len(MAGIC)]) != MAGIC:
        raise ValueError("not a reference cache entry")
    pos = len(MAGIC)
    n_data, n_buf = struct.unpack_from("<2Q", view, pos)
    pos += 16
    lengths = struct.unpack_from(f"<{n_buf}Q", view, pos)
    pos += 8 * n_buf
    data = view[pos:pos + n_data]
    pos += n_data
    buffers = []
    for n in lengths:
        pos += -pos % _ALIGN
        if pos + n > size:
            raise ValueError("truncated reference cache entry")
        buffers.append(view[pos:pos + n])
        pos += n
    return pickle.loads(data, buffers=buffers)


def file_digest(path: str | Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class ReferenceCache:
    """The reference-side products of one reference scan, stored under ``folder``.

    Parameters
    ----------
    folder : where the entries live (``<folder>/<key>.pkl``); made on the first store.
    reference_digest : identifies the reference (e.g. :func:`file_digest` of its file): a
        new reference (a promote) gives new keys.
    """

    def __init__(self, folder: str | Path, reference_digest: str):
        self.folder = Path(folder)
        self.reference_digest = reference_digest
        self.hits: list[str] = []
        self.stored: list[str] = []

    @classmethod
    def for_file(cls, folder: str | Path, reference: str | Path) -> "ReferenceCache":
        return cls(folder, file_digest(reference))

    def key(self, name: str, config) -> str:
        """The entry's key: sha256 of the product's name, the format version, the reference's
        digest and the config sections it depends on (``config``: a PipelineConfig)."""
        dumped = config.model_dump(mode="json")
        parts = {"product": name, "version": FORMAT_VERSION, "reference": self.reference_digest,
                 "config": {s: dumped[s] for s in DEPENDS[name]}}
        return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:32]

    def _path(self, name: str, config) -> Path:
        return self.folder / f"{name}-{self.key(name, config)}.pkl"

    def get(self, name: str, config):
        """The stored product, or None (absent, or unreadable: treated as absent)."""
        p = self._path(name, config)
        try:
            value = read_entry(p)
        except FileNotFoundError:
            return None
        except Exception:   # a truncated or foreign file: computed again and replaced
            return None
        self.hits.append(name)
        return value

    def put(self, name: str, config, value) -> None:
        p = self._path(name, config)
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                write_entry(fh, value)
            os.replace(tmp, p)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.stored.append(name)

    def entries(self) -> list[str]:
        """The stored entries' file names, sorted."""
        if not self.folder.is_dir():
            return []
        return sorted(p.name for p in self.folder.glob("*.pkl"))

    def clear(self) -> None:
        """Forget every entry (a promote: the reference changed)."""
        shutil.rmtree(self.folder, ignore_errors=True)
