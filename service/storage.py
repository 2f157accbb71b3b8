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
import socket
import stat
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
        """uploads/<host>.<pid>.<random>: a crashed process's half-written uploads can be told apart."""
        self.ensure()
        d = self.uploads / f"{_HOST}.{os.getpid()}.{uuid.uuid4().hex}"
        d.mkdir()
        return d

    def remove_dead_uploads(self) -> int:
        """Remove staged uploads of API processes on this host that are gone (an API crash mid-upload)."""
        n = 0
        if not self.uploads.exists():
            return 0
        for p in self.uploads.iterdir():
            host, _, rest = p.name.partition(".")
            pid = rest.partition(".")[0]
            if host != _HOST or not pid.isdigit() or int(pid) == os.getpid() or pid_alive(int(pid)):
                continue
            shutil.rmtree(p, ignore_errors=True)
            n += 1
        return n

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
        """A regular file inside the job's result folder, or None.

        None also for a path escaping the folder, a symbolic link anywhere on the way (a link
        planted in a result folder never leads out of it), anything that is not a regular file,
        and names the file system refuses (too long, NUL)."""
        base = self.result_dir(job_id)
        parts = [p for p in rel.split("/") if p not in ("", ".")]
        if not parts or rel.endswith("/") or any(p == ".." or "\0" in p for p in parts):
            return None
        cur = base
        try:
            if not stat.S_ISDIR(os.lstat(base).st_mode):
                return None
            for i, part in enumerate(parts):
                cur = cur / part
                mode = os.lstat(cur).st_mode
                last = i == len(parts) - 1
                if stat.S_ISLNK(mode) or (last and not stat.S_ISREG(mode)) or (not last and not stat.S_ISDIR(mode)):
                    return None
        except (OSError, ValueError):  # ENOENT, ENAMETOOLONG, ENOTDIR, ...
            return None
        return cur

    def result_files(self, job_id: str) -> list[tuple[Path, str]]:
        """Every regular file under the result folder (links neither followed nor listed), sorted."""
        base = self.result_dir(job_id)
        out = []
        for root, dirs, files in os.walk(base, followlinks=False):
            dirs[:] = sorted(d for d in dirs if not os.path.islink(os.path.join(root, d)))
            for name in files:
                p = Path(root) / name
                try:
                    if stat.S_ISREG(os.lstat(p).st_mode):
                        out.append((p, p.relative_to(base).as_posix()))
                except OSError:
                    continue
        return sorted(out, key=lambda t: t[1])

    def archive(self, job_id: str) -> Path:
        """The result folder's regular files as a zip, made once (atomically) and kept beside it."""
        target = self.job_dir(job_id) / "archive.zip"
        if target.is_symlink():  # never ours: made anew
            target.unlink()
        elif target.exists():
            return target
        fd, tmp = tempfile.mkstemp(prefix=".archive-", suffix=".zip", dir=self.job_dir(job_id))
        try:
            with os.fdopen(fd, "wb") as fh, zipfile.ZipFile(fh, "w", zipfile.ZIP_DEFLATED) as zf:
                for p, rel in self.result_files(job_id):
                    try:  # opened without following a link swapped in meanwhile
                        src = os.open(p, os.O_RDONLY | os.O_NOFOLLOW)
                    except OSError:
                        continue
                    with os.fdopen(src, "rb") as sfh:
                        st = os.fstat(sfh.fileno())
                        if not stat.S_ISREG(st.st_mode):
                            continue
                        info = zipfile.ZipInfo.from_file(p, rel)
                        info.compress_type = zipfile.ZIP_DEFLATED
                        with zf.open(info, "w") as dst:
                            shutil.copyfileobj(sfh, dst, 1 << 20)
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


_HOST = socket.gethostname().replace(".", "_") or "host"


def pid_alive(pid: int) -> bool:
    """Is process ``pid`` on this host alive (a zombie is not)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:  # a zombie is gone
            return fh.read().rsplit(")", 1)[-1].split()[0] != "Z"
    except OSError:
        return True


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
