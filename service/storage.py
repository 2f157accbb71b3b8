"""Job folders under ``OCM_DATA_DIR``: staged uploads, inputs, results; atomic writes; retention.

Layout::

    <data_dir>/uploads/<upload id>/        staged while a request streams in (removed if never committed)
    <data_dir>/jobs/<job id>/inputs/        reference.<ext>, rescan.<ext>, poses.json, rescan_to_reference.<ext>
    <data_dir>/jobs/<job id>/result/        the pipeline's result folder (result.json, objects/, changes.ply)
    <data_dir>/jobs/<job id>/archive.zip    made on first download

Every write lands in a temporary name in the same folder and is renamed into place, so a
reader (or another machine on the shared volume) never sees half a file.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
import uuid
import zipfile
from pathlib import Path


class Storage:
    def __init__(self, root: Path):
        self.root = Path(root).resolve()
        self.uploads = self.root / "uploads"
        self.jobs = self.root / "jobs"

    def ensure(self) -> None:
        for p in (self.root, self.uploads, self.jobs):
            p.mkdir(parents=True, exist_ok=True)

    # folders -----------------------------------------------------------------
    def new_upload_dir(self) -> Path:
        self.ensure()
        d = self.uploads / uuid.uuid4().hex
        d.mkdir()
        return d

    def job_dir(self, job_id: str) -> Path:
        return self.jobs / job_id

    def inputs_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "inputs"

    def result_dir(self, job_id: str) -> Path:
        return self.job_dir(job_id) / "result"

    def commit_upload(self, upload_dir: Path, job_id: str) -> Path:
        """Move a staged upload into place as the job's inputs (one rename)."""
        jd = self.job_dir(job_id)
        jd.mkdir(parents=True, exist_ok=True)
        dest = self.inputs_dir(job_id)
        os.replace(upload_dir, dest)
        return dest

    def remove_job(self, job_id: str) -> None:
        jd = self.job_dir(job_id)
        if jd.exists():
            trash = self.root / f".trash-{job_id}-{uuid.uuid4().hex[:8]}"
            os.replace(jd, trash)  # vanish at once, then delete at leisure
            shutil.rmtree(trash, ignore_errors=True)

    def resolve_result_file(self, job_id: str, rel: str) -> Path | None:
        """A file inside the job's result folder, or None (also for any path escaping it)."""
        base = self.result_dir(job_id).resolve()
        try:
            p = (base / rel).resolve()
        except (OSError, ValueError):
            return None
        if base != p and base not in p.parents:
            return None
        return p if p.is_file() else None

    def archive(self, job_id: str) -> Path:
        """The result folder as a zip, made once (atomically) and kept beside it."""
        target = self.job_dir(job_id) / "archive.zip"
        if target.exists():
            return target
        base = self.result_dir(job_id)
        fd, tmp = tempfile.mkstemp(prefix=".archive-", suffix=".zip", dir=self.job_dir(job_id))
        try:
            with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
                for p in sorted(base.rglob("*")):
                    if p.is_file():
                        zf.write(p, p.relative_to(base).as_posix())
            os.replace(tmp, target)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return target

    # cleanup -----------------------------------------------------------------
    def stale_uploads(self, older_than_s: float) -> list[Path]:
        if not self.uploads.exists():
            return []
        now = time.time()
        return [p for p in self.uploads.iterdir() if p.is_dir() and now - p.stat().st_mtime > older_than_s]

    def job_ids_on_disk(self) -> list[str]:
        if not self.jobs.exists():
            return []
        return [p.name for p in self.jobs.iterdir() if p.is_dir()]

    def sweep_trash(self) -> None:
        for p in self.root.glob(".trash-*"):
            shutil.rmtree(p, ignore_errors=True)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=2, sort_keys=True).encode())


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())
