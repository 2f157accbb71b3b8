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
``depths``      the reference's depth renders from those views  ... and ``detection``
``supervoxels`` the reference's supervoxels in the working frame  ``input``, ``alignment``, ``supervoxels``
==============  =============================================  ==========================================

Each product is stored under a key made of its name, this module's format version, the
reference's digest and the config sections it depends on, so a config change is a miss
(and a new entry), never a stale hit. Products that hold a working frame are used only when
the run's working frame is the same (a revisit with poses whose up differs recomputes them).
A run with poses renders its own views: ``views`` and ``depths`` are neither used nor stored.

Cached values are the very arrays an uncached run computes (pickled losslessly), so a cached run
gives the same result as an uncached one (tests/test_scenes.py). Writes are atomic (temporary
file, then rename): runs that share a cache never see half an entry; two that miss at once
both compute and the last rename wins (the values are equal).
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
import tempfile
from pathlib import Path

FORMAT_VERSION = 1
DEPENDS = {
    "scan": ("input",),
    "up": ("input", "alignment"),
    "views": ("input", "alignment", "views"),
    "depths": ("input", "alignment", "views", "detection"),
    "supervoxels": ("input", "alignment", "supervoxels"),
}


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
            with open(p, "rb") as fh:
                value = pickle.load(fh)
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
                pickle.dump(value, fh, protocol=pickle.HIGHEST_PROTOCOL)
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
