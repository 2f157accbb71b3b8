"""The ``ocm`` command line: bad input gives exit code 2 and one line naming the problem."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

OCM = [sys.executable, "-m", "pipeline.cli"]


def run(*args, cwd=None) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("OCM_TRACEBACK", "OCM_DGCNN_WEIGHTS")}
    return subprocess.run([*OCM, *map(str, args)], capture_output=True, text=True, cwd=cwd, env=env, timeout=300)


def box_mesh(path: Path, size=1.0, offset=(0.0, 0.0, 0.0)) -> Path:
    m = o3d.geometry.TriangleMesh.create_box(size, size, size).translate(offset)
    o3d.io.write_triangle_mesh(str(path), m)
    return path


def poses_file(path: Path, c2w: np.ndarray) -> Path:
    path.write_text(json.dumps({"intrinsics": {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0,
                                               "cx": 31.5, "cy": 23.5},
                                "convention": "opencv", "frames": [{"camera_to_world": c2w.tolist()}]}))
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    good = box_mesh(d / "box.ply")
    (d / "broken.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
                                   b"property float x\nend_header\n\x00\x01")
    (d / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                 "property float y\nproperty float z\nend_header\n")
    np.save(d / "few.npy", np.random.default_rng(0).random((50, 3)))
    nan = np.random.default_rng(0).random((500, 3))
    nan[7, 1] = np.nan
    np.save(d / "nan.npy", nan)
    np.save(d / "huge.npy", np.random.default_rng(0).random((500, 3)) * 2000.0)
    (d / "scan.abc").write_text("1 2 3\n")
    (d / "photo.ply").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))   # a PNG renamed .ply
    (d / "notes.ply").write_text("some notes, not a scan\n")
    (d / "out_is_a_file").write_text("x")
    (d / "busy").mkdir()
    (d / "busy" / "notes.txt").write_text("not a result")
    look_away = np.eye(4)
    look_away[:3, 3] = [0.5, 0.5, -5.0]
    look_away[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looks along -z, away from the box above it
    poses_file(d / "away.json", look_away)
    (d / "malformed.json").write_text('{"intrinsics": {"width": 64, "height": 48, "fx": 50, "fy": 50, '
                                      '"cx": 31.5, "cy": 23.5}, '
                                      '"frames": [{"camera_to_world": [[1, 0, 0], [0, 1, 0]]}]}')
    (d / "no_intrinsics.json").write_text('{"frames": [{"camera_to_world": [[1, 0, 0, 0], [0, 1, 0, 0], '
                                          '[0, 0, 1, 0], [0, 0, 0, 1]]}]}')
    (d / "notjson.json").write_text("{frames: ")
    bad_pose = np.eye(4)
    bad_pose[0, 3] = np.inf
    poses_file(d / "inf.json", bad_pose)
    (d / "unknown_key.json").write_text('{"detection": {"no_such_key": 1}}')
    return d


CASES = [
    ("missing", ["nope.ply", "box.ply"], "file not found"),
    ("unknown format", ["scan.abc", "box.ply"], "unknown format"),
    ("broken", ["broken.ply", "box.ply"], "cannot read"),
    ("empty", ["empty.ply", "box.ply"], "empty geometry"),
    ("few points", ["few.npy", "box.ply"], "only 50 points"),
    ("non-finite", ["nan.npy", "box.ply"], "non-finite"),
    ("too large", ["huge.npy", "box.ply"], "larger than 1 km"),
    ("poses see nothing", ["box.ply", "box.ply", "--poses", "away.json"], "sees"),
    ("malformed poses", ["box.ply", "box.ply", "--poses", "malformed.json"], "camera_to_world must be 4x4"),
    ("poses without intrinsics", ["box.ply", "box.ply", "--poses", "no_intrinsics.json"], "no intrinsics"),
    ("poses not JSON", ["box.ply", "box.ply", "--poses", "notjson.json"], "not valid JSON"),
    ("non-finite pose", ["box.ply", "box.ply", "--poses", "inf.json"], "non-finite"),
    ("unknown config key", ["box.ply", "box.ply", "--config", "unknown_key.json"], "no_such_key"),
    ("missing poses file", ["box.ply", "box.ply", "--poses", "nope.json"], "file not found"),
    ("png renamed ply", ["photo.ply", "box.ply"], "photo.ply is a PNG image, not a .ply scan"),
    ("text renamed ply", ["box.ply", "notes.ply"], "notes.ply is not a PLY file"),
]


# refused before any work: no stage line on stderr (the progress is on), one line only
EARLY = [
    ("out is a file", ["box.ply", "box.ply", "--out", "out_is_a_file"], "out_is_a_file exists and is not a folder"),
    ("out under a file", ["box.ply", "box.ply", "--out", "out_is_a_file/sub"], "is not a folder"),
    ("out holds other files", ["box.ply", "box.ply", "--out", "busy"], "busy is not empty and holds no earlier result"),
    ("dgcnn without weights", ["box.ply", "box.ply", "--descriptor", "dgcnn", "--out", "o"], "OCM_DGCNN_WEIGHTS"),
]


@pytest.mark.parametrize("name,args,needle", EARLY, ids=[c[0] for c in EARLY])
def test_refused_before_any_work(files, name, args, needle):
    p = run("detect", *args, cwd=files)
    assert p.returncode == 2, (p.returncode, p.stderr)
    assert p.stderr.count("\n") == 1 and needle in p.stderr, p.stderr   # no "load 0%": nothing ran
    assert not (files / "o").exists()


@pytest.mark.parametrize("name,args,needle", CASES, ids=[c[0] for c in CASES])
def test_bad_input_exit_code_2_and_one_line(files, tmp_path, name, args, needle):
    p = run("detect", *args, "--out", tmp_path / "out", "--quiet", cwd=files)
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert "Traceback" not in p.stderr
    assert needle in lines[0], lines[0]
    assert not (tmp_path / "out" / "result.json").exists()


def test_config_prints_defaults_as_json():
    p = run("config")
    assert p.returncode == 0
    cfg = json.loads(p.stdout)
    assert cfg["optimization"]["p_changed_detected"] == 0.8      # the paper's unary
    assert cfg["supervoxels"]["seed_resolution"] == 0.1
    assert cfg["registration"]["top_k"] == 5
    assert cfg["objects"]["voxel_size"] == 0.1


def test_config_refuses_unknown_keys():
    from pydantic import ValidationError

    from pipeline.config import PipelineConfig
    with pytest.raises(ValidationError):
        PipelineConfig.model_validate({"registration": {"topk": 3}})
    with pytest.raises(ValidationError):
        PipelineConfig.model_validate({"no_stage": {}})


def test_unchanged_pair_runs_and_finds_nothing(files, tmp_path):
    """Two identical boxes seen by generated views: exit 0, result.json with no object."""
    p = run("detect", "box.ply", "box.ply", "--out", tmp_path / "out", cwd=files)
    assert p.returncode == 0, p.stderr
    res = json.loads((tmp_path / "out" / "result.json").read_text())
    assert res["objects"] == []
    assert res["inputs"]["poses"] == "generated" and res["inputs"]["views"] > 0
    assert (tmp_path / "out" / "changes.ply").is_file()
    # without a terminal: one plain line per stage as it starts, in the order the stages run
    assert "\r" not in p.stderr
    lines = p.stderr.splitlines()
    assert all(ln.endswith("%") and len(ln.split()) == 2 for ln in lines), lines
    stages = [ln.split()[0] for ln in lines]
    assert stages == ["load", "alignment", "views", "render", "detect", "descriptors", "registration",
                      "supervoxels", "optimization", "objects", "done"], stages
    percent = [int(ln.split()[1][:-1]) for ln in lines]
    assert percent == sorted(percent) and percent[-1] == 100
    # the folder reused: an earlier result's object files do not survive the new one
    stale = tmp_path / "out" / "objects" / "7_rescan.ply"
    stale.write_bytes(b"ply\n")
    p = run("detect", "box.ply", "box.ply", "--out", tmp_path / "out", "--quiet", cwd=files)
    assert p.returncode == 0, p.stderr
    assert not stale.exists() and (tmp_path / "out" / "result.json").is_file()


def test_bench_with_dgcnn_and_no_weights_fails_once_before_any_pair(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("OCM_TRACEBACK", "OCM_DGCNN_WEIGHTS")}
    p = subprocess.run([*OCM, "bench", "--suite", "quick", "--descriptor", "dgcnn", "--no-semi-real",
                        "--cache", str(tmp_path / "cache")], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2, (p.returncode, p.stderr)
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "OCM_DGCNN_WEIGHTS" in lines[0], p.stderr
    assert not any((tmp_path / "cache").glob("*/reference.ply"))     # no pair was generated


def test_version():
    p = run("--version")
    assert p.returncode == 0 and p.stdout.strip() == "ocm 0.1.0", (p.stdout, p.stderr)


@pytest.mark.parametrize("argv", [["config"], ["--help"], ["detect", "--help"]])
def test_closed_pipe_ends_quietly(argv):
    """`ocm config | head`: a reader gone before the output is written is no error message."""
    r, w = os.pipe()
    os.close(r)   # the reader has gone: every write to the pipe fails
    env = {k: v for k, v in os.environ.items() if k != "OCM_TRACEBACK"}
    try:
        p = subprocess.run([*OCM, *argv], stdout=w, stderr=subprocess.PIPE, text=True, env=env, timeout=60)
    finally:
        os.close(w)
    assert p.stderr == "", p.stderr
    assert p.returncode in (0, 141)   # 141 (as SIGPIPE) where the command saw the pipe closed


def test_detect_help_states_units_formats_and_exit_codes():
    p = run("detect", "--help")
    assert p.returncode == 0
    assert "metres" in p.stdout and "PLY" in p.stdout and "NPY" in p.stdout
    assert "0 done, 2 bad input" in p.stdout and "1 internal error" in p.stdout


HELP = {"serve": ["--host", "--port", "--workers", "--log-level"],
        "worker": ["--concurrency", "--loglevel", "--beat", "--hostname", "--pool"],
        "synth": ["--out", "--seed", "--point-cloud", "--quiet"],
        "bench": ["--suite", "--methods", "--descriptor", "--format", "--cache", "--shard", "--out"]}


@pytest.mark.parametrize("command", sorted(HELP))
def test_every_option_has_help_and_its_default(command):
    import re
    p = run(command, "--help")
    assert p.returncode == 0, p.stderr
    entries = {}   # the "options:" section: an entry per option, its continuation lines with it
    for line in p.stdout.split("options:", 1)[1].splitlines():
        if line.startswith("  -"):
            spec = line.split("  ")[1].strip()
            key = [w.strip(",") for w in spec.split() if w.startswith("--")][0]
            entries[key] = line[2 + len(spec):]
        elif line.startswith("   ") and entries:
            entries[key] += " " + line.strip()
    for opt in HELP[command]:
        assert entries.get(opt, "").strip(), (opt, p.stdout)
        assert re.search("default|required", entries[opt].lower()) or opt in ("--quiet", "--hostname"), (opt, entries[opt])
    assert "OCM_" in p.stdout


def test_keys_help_names_the_database():
    p = run("keys", "--help")
    assert p.returncode == 0 and "OCM_DATABASE_URL" in p.stdout and "OCM_DATA_DIR" in p.stdout


def test_default_data_dir_is_the_same_from_every_folder(tmp_path, monkeypatch):
    """`ocm keys create` from another folder uses the same database as from the repository."""
    from service.settings import Settings
    monkeypatch.delenv("OCM_DATA_DIR", raising=False)
    monkeypatch.delenv("OCM_DATABASE_URL", raising=False)
    root = Path(__file__).resolve().parent.parent
    monkeypatch.chdir(root)
    here = Settings()
    monkeypatch.chdir(tmp_path)
    there = Settings()
    assert there.data_dir.is_absolute() and there.data_dir == here.data_dir == root / "var" / "ocm"
    assert there.db_url == here.db_url
    monkeypatch.setenv("OCM_DATA_DIR", str(tmp_path / "d"))   # the variable still wins
    assert Settings().data_dir == tmp_path / "d"


def test_default_data_dir_outside_a_checkout(tmp_path, monkeypatch):
    import service.settings as settings
    monkeypatch.setattr(settings, "__file__", str(tmp_path / "site-packages" / "service" / "settings.py"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert settings.default_data_dir() == tmp_path / "xdg" / "ocm"


def test_texts_point_to_files_that_exist_and_name_no_issue_numbers():
    """README, docs, module texts and --help: no link to a docs file the repository lacks, no
    "issue 3" (a newcomer has neither)."""
    import re
    root = Path(__file__).resolve().parent.parent
    texts = {p: p.read_text(encoding="utf-8") for p in [root / "README.md", root / "Makefile",
                                                        *(root / "docs").glob("*.md"),
                                                        *(root / "pipeline").rglob("*.py")]}
    texts["ocm --help"] = run("--help").stdout + run("detect", "--help").stdout + run("bench", "--help").stdout
    for where, text in texts.items():
        assert not re.search(r"\bissues? \d+", text), where
        for doc in re.findall(r"docs/[\w-]+\.md", text):
            assert (root / doc).is_file(), (where, doc)
