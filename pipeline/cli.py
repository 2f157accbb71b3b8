"""The ``ocm`` command line.

    ocm detect REFERENCE RESCAN [--poses P] [--rescan-to-reference T] [--align MODE] [--config FILE] --out DIR
    ocm config                      print the default configuration as JSON
    ocm synth --out DIR --seed N    write a synthetic scan pair with ground truth
    ocm eval RESULT_DIR TRUTH_DIR   score a result against ground truth
    ocm bench --suite quick|full    every method on the benchmark suite
    ocm eval-3rscan ROOT --split validation [--rescans LIST]   the methods on 3RScan
    ocm serve | worker | keys ...   the service (see docs/SERVICE.md)

Exit codes: 0 done, 2 bad input (one line naming the problem), 1 internal error.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .config import PipelineConfig, default_config_dict
from .errors import InputError

SERVICE_COMMANDS = ("serve", "worker", "keys", "db")

EXIT_CODES = "exit codes: 0 done, 2 bad input (one line on stderr naming the problem), 1 internal error"
DETECT_EPILOG = f"""\
units: metres (coordinates, transforms, the scene at most 1 km across); z up for generated viewpoints
scans: triangle meshes (PLY, OBJ, GLB/glTF, OFF) or point clouds (PLY without faces, PCD,
       XYZ/TXT with 3 or 6 columns, NPY of shape N x 3 or N x 6, E57: its scans merged by their
       poses unless --e57-scan N, LAS/LAZ); colour used where present; or a folder of RGB-D
       frames (7-Scenes, 3RScan or the generic layout of the README), fused by TSDF
       (config input.rgbd), whose frames' poses then serve as the views
poses: JSON {{"intrinsics": {{...}}, "convention": "opencv"|"opengl", "frames": [{{"camera_to_world": 4x4}}]}}
       (row-major camera-to-world) or a 3RScan scene folder
progress: on a terminal a progress bar, otherwise one line per stage ("render 10%"), on stderr
{EXIT_CODES}
"""


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("objects-can-move")
    except PackageNotFoundError:   # run from a source tree that was never installed
        return "unknown (not installed)"


def _fail(msg: str, code: int = 2) -> int:
    print(f"ocm: error: {msg}", file=sys.stderr)
    return code


def _load_config(path: str | None, overrides: dict) -> PipelineConfig:
    from pydantic import ValidationError
    data: dict = {}
    if path:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"config: file not found: {p}", "missing_file")
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"config: {p.name} is not valid JSON ({str(exc).splitlines()[0]})", "bad_config") from None
        if not isinstance(data, dict):
            raise InputError("config: the file must hold a JSON object", "bad_config")
    for dotted, value in overrides.items():
        section, key = dotted.split(".")
        data.setdefault(section, {})[key] = value
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        where = ".".join(str(x) for x in err["loc"])
        raise InputError(f"config: {where}: {err['msg']}", "bad_config") from None


def print_objects(result: dict, file=sys.stdout) -> None:
    """The table of objects of a result.json dict."""
    objs = result.get("objects", [])
    print(f"{len(objs)} changed object(s)", file=file)
    if not objs:
        return
    print(f"{'id':>3}  {'change':<8} {'score':>5}  {'points ref/rescan':>17}  {'centroid (m)':<22} motion", file=file)
    import numpy as np

    from .objects import rotation_angle
    for o in objs:
        side = o["rescan"] or o["reference"]
        c = "(" + ", ".join(f"{v:.2f}" for v in side["centroid"]) + ")"
        n = f"{(o['reference'] or {}).get('num_points', 0)}/{(o['rescan'] or {}).get('num_points', 0)}"
        motion = ""
        if o.get("transform"):
            m = np.asarray(o["transform"])
            ang = rotation_angle(m)
            ctr = np.asarray(o["reference"]["centroid"])
            shift = np.linalg.norm(m[:3, :3] @ ctr + m[:3, 3] - ctr)
            motion = f"{shift:.2f} m, {ang:.1f} deg"
        print(f"{o['id']:>3}  {o['change']:<8} {o['score']:>5.2f}  {n:>17}  {c:<22} {motion}", file=file)


def _progress_printer(quiet: bool, stream=None):
    """(progress(stage, fraction), close()) for ``detect``: a progress bar on a terminal; otherwise
    (a log file, a pipe) one plain line per stage as it starts, e.g. ``render 10%``."""
    stream = stream or sys.stderr
    if quiet:
        return None, lambda: None
    if stream.isatty():
        from tqdm import tqdm
        bar = tqdm(total=1000, bar_format="{desc:<14} {percentage:3.0f}%|{bar}| {elapsed}", file=stream)

        def progress(stage: str, fraction: float) -> None:
            bar.set_description_str(stage)
            bar.n = int(fraction * 1000)
            bar.refresh()
        return progress, bar.close
    last = [None]

    def progress(stage: str, fraction: float) -> None:
        if stage != last[0]:
            last[0] = stage
            print(f"{stage} {fraction * 100:.0f}%", file=stream, flush=True)
    return progress, lambda: None


def _check_out(out: str) -> None:
    """``detect --out``: fail before any work when the folder cannot take a result. A folder that
    holds an earlier result (result.json) is reused, one with other files in it is refused."""
    p = Path(out)
    if p.exists() and not p.is_dir():
        raise InputError(f"--out: {p} exists and is not a folder", "bad_out")
    parent = p
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f"--out: {parent} is not a folder", "bad_out")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InputError(f"--out: cannot write in {parent}", "bad_out")
    if p.is_dir() and not (p / "result.json").is_file() and any(p.iterdir()):
        raise InputError(f"--out: {p} is not empty and holds no earlier result (result.json): "
                         "give a new or empty folder", "bad_out")


def _cmd_detect(args) -> int:
    _check_out(args.out)
    overrides = {}
    if args.descriptor:
        overrides["descriptor.name"] = args.descriptor
    if args.optimizer:
        overrides["optimization.method"] = args.optimizer
    if args.align:
        overrides["alignment.mode"] = args.align
    if args.e57_scan is not None:
        overrides["input.e57_scan"] = args.e57_scan
    cfg = _load_config(args.config, overrides)
    from .pipeline import detect_changes
    progress, close = _progress_printer(args.quiet)
    try:
        result = detect_changes(args.reference, args.rescan, poses=args.poses, config=cfg, progress=progress,
                                rescan_to_reference=args.rescan_to_reference, keep_stages=args.debug,
                                method=args.method, gt_transforms=args.gt_transforms)
    finally:
        close()
    out = result.write(args.out, debug=args.debug)
    al = result.inputs.get("alignment") or {}
    if al.get("mode") == "off" and al.get("overlap", 1.0) < cfg.alignment.min_overlap:   # even with --quiet
        print(f"ocm: warning: with --align off the scans overlap by {100 * al['overlap']:.0f} % only: they may "
              "not be aligned (--align auto aligns them)", file=sys.stderr)
    if not args.quiet:
        print_objects(result.to_dict())
        t = result.timings_s
        print(f"wrote {out}/result.json in {t['total']:.1f} s "
              f"({', '.join(f'{k} {v:.1f}' for k, v in t.items() if k != 'total')})")
    return 0


def _cmd_config(args) -> int:
    print(json.dumps(default_config_dict(), indent=2))
    return 0


def _cmd_synth(args) -> int:
    from .evaluation.synth import SynthConfig, make_pair, write_pair
    from pydantic import ValidationError
    kw = {}
    if args.point_cloud:
        kw["point_cloud"] = True
    try:
        cfg = SynthConfig(**kw)
    except ValidationError as exc:
        raise InputError(f"synth: {exc.errors()[0]['msg']}", "bad_config") from None
    pair = make_pair(args.seed, cfg)
    write_pair(pair, args.out)
    if not args.quiet:
        print(f"wrote synthetic pair (seed {args.seed}) to {args.out}")
    return 0


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def _cmd_eval(args) -> int:
    from .evaluation.metrics import METRIC_NAMES, evaluate
    for d in (args.result_dir, args.truth_dir):
        if not (Path(d) / "result.json").is_file():
            raise InputError(f"eval: no result.json in {d}", "missing_file")
    res = evaluate(args.result_dir, args.truth_dir, voxel=args.voxel, point_tolerance=args.point_tolerance)
    res.pop("counts")
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    rows = res["objects"]
    if rows:
        print(f"{'gt':>3}  {'change':<8} {'found as':<9} {'IoU':>5}  transform error")
    for r in rows:
        te = (f"{r['translation_error_m'] * 100:.1f} cm, {r['rotation_error_deg']:.1f} deg"
              if r["translation_error_m"] is not None else "")
        print(f"{r['object']:>3}  {r['change']:<8} {str(r['predicted']):<9} {r['iou']:>5.2f}  {te}")
    if not rows:
        print("no ground-truth change (a no-change pair)")
    print()
    for key, name in METRIC_NAMES.items():
        print(f"{name:<64} {_fmt(res[key])}")
    return 0


def _cmd_bench_align(args) -> int:
    """``ocm bench --suite align``: the alignment stage on real revisits and offset pairs."""
    from .evaluation.alignbench import format_align, run_align_suite
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    report = run_align_suite(detect=args.detect, log=log)
    print(format_align(report, "table" if args.format == "table" else args.format))
    if args.write:
        Path(args.write).parent.mkdir(parents=True, exist_ok=True)
        Path(args.write).write_text(format_align(report, "markdown") + "\n")
    if args.save_json:
        Path(args.save_json).write_text(format_align(report, "json"))
    return 0


def _cmd_bench(args) -> int:
    if args.suite == "align":
        return _cmd_bench_align(args)
    from .evaluation.bench import format_rows, results_markdown, run_suite
    from .pipeline import METHODS
    for m in args.methods or []:
        if m not in METHODS:
            raise InputError(f"bench: unknown method {m!r} (one of {', '.join(METHODS)})", "bad_config")
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    if args.merge or args.from_results:
        from .evaluation.bench import merge_reports, report_from_results
        reports = [json.loads(Path(p).read_text()) for p in args.merge or []]
        if args.from_results:
            reports.insert(0, report_from_results(args.suite, args.from_results, args.cache or "var/bench-cache",
                                                  args.methods))
        report = merge_reports(reports)
    else:
        try:
            k, n = (int(v) for v in args.shard.split("/"))
            assert 0 <= k < n
        except (ValueError, AssertionError):
            raise InputError(f"bench: --shard must be K/N with 0 <= K < N, not {args.shard!r}", "bad_config") from None
        cfg = _load_config(args.config, {"descriptor.name": args.descriptor} if args.descriptor else {})
        if cfg.descriptor.name != "fpfh":   # missing weights fail here, once, not on every pair
            from .features import get_descriptor
            get_descriptor(cfg.descriptor)
        report = run_suite(args.suite, args.methods, cache=args.cache, out_root=args.out, log=log,
                           semi_real=not args.no_semi_real, shard=(k, n), config=cfg)
    report["notes"] = list(args.note or [])
    rows = list(report["rows"])
    semi = report.get("semi_real") or {}
    from .evaluation.bench import summary_rows
    for c in semi.get("cases", []):
        rows += summary_rows([c], report["methods"], c["case"])
    if args.format == "markdown":
        text = results_markdown(report)
    else:
        text = format_rows(rows, args.format)
        if args.format == "table" and semi.get("note"):
            text += "\n" + semi["note"]
    print(text)
    if args.write:   # a real suite replaces only the file's real section
        from .evaluation.bench import write_results
        write_results(args.write, report)
    if args.save_json:
        Path(args.save_json).write_text(json.dumps(report, indent=1, default=float))
    return 0


def _cmd_eval_3rscan(args) -> int:
    from .evaluation.bench import format_rows
    from .evaluation.threerscan import eval_3rscan
    rescans = None
    if args.rescans:
        p = Path(args.rescans)
        if p.is_file():
            rescans = [line.strip() for line in p.read_text().splitlines() if line.strip()]
        else:
            rescans = [r for r in args.rescans.split(",") if r]
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    cfg = _load_config(args.config, {}) if args.config else None
    report = eval_3rscan(args.root, args.split, rescans, args.methods, args.out, cfg, log)
    text = format_rows(report["rows"], args.format, "" if args.format == "json" else report["suite"])
    print(text)
    for s in report["skipped"]:
        print(f"skipped {s}", file=sys.stderr)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "table.md").write_text(format_rows(report["rows"], "markdown", report["suite"]) + "\n")
        (out / "report.json").write_text(json.dumps(report, indent=1, default=float))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ocm", description="3D change detection: which objects moved, "
                                "were added or removed between two scans (Objects Can Move, ECCV 2022).",
                                epilog=EXIT_CODES)
    p.add_argument("--version", action="version", version=f"ocm {_version()}")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("detect", help="detect changed objects between two scans",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Detect the objects that moved, were added, removed or changed between a "
                       "reference scan and a rescan of one scene, and write them to the --out folder "
                       "(result.json, objects/, changes.ply; see the README).",
                       epilog=DETECT_EPILOG)
    d.add_argument("reference", help="reference scan, metres (mesh or point cloud file, or an RGB-D frame "
                   "folder; formats below)")
    d.add_argument("rescan", help="rescan of the same scene, metres (mesh or point cloud file, or an RGB-D "
                   "frame folder)")
    d.add_argument("--e57-scan", type=int, metavar="N", help="an E57 input with several scans: take scan N "
                   "(0-based) alone, in the file's frame (override input.e57_scan; default: all scans merged, "
                   "each placed by its pose)")
    d.add_argument("--poses", help="camera poses: a poses JSON or a 3RScan scene folder (default: viewpoints "
                   "generated over the scene)")
    d.add_argument("--rescan-to-reference", help="4x4 rescan-to-reference transform, row-major, translation in "
                   "metres (JSON or 16 numbers of text), applied to the rescan first (default: none)")
    d.add_argument("--config", help="JSON configuration (see `ocm config`)")
    d.add_argument("--descriptor", choices=["fpfh", "dgcnn"], help="override descriptor.name (default fpfh); "
                   "dgcnn reads its weights from descriptor.dgcnn_weights or OCM_DGCNN_WEIGHTS")
    d.add_argument("--optimizer", choices=["graphcut", "cutpursuit"],
                   help="override optimization.method (default graphcut)")
    d.add_argument("--align", choices=["auto", "refine", "off"],
                   help="override alignment.mode: auto (default; keep the pose when the scans agree, else a "
                   "global search, then robust refinement), refine (only the refinement), off")
    d.add_argument("--method", default="ours",
                   choices=["ours", "palazzolo", "taneja", "c2c", "ransac-inliers", "gt-transforms"],
                   help="ours (default) or a baseline of the paper (see pipeline/evaluation/baselines.py)")
    d.add_argument("--gt-transforms", help="for --method gt-transforms: the ground-truth result.json")
    d.add_argument("--out", required=True, help="result folder: new, empty, or holding an earlier result "
                   "(which is replaced)")
    d.add_argument("--debug", action="store_true", help="also write every stage's results under OUT/stages/")
    d.add_argument("--quiet", action="store_true", help="no progress, no table (errors still go to stderr)")
    d.set_defaults(func=_cmd_detect)
    c = sub.add_parser("config", help="print the default configuration as JSON")
    c.set_defaults(func=_cmd_config)
    s = sub.add_parser("synth", help="write a synthetic scan pair with ground truth",
                       description="Write a seeded synthetic room pair: reference.ply, rescan.ply, poses.json "
                       "and ground_truth/ (result.json and object points) for `ocm eval`. Reads no OCM_* variable.")
    s.add_argument("--out", required=True, help="folder to write the pair into (required; created when missing)")
    s.add_argument("--seed", type=int, default=0, help="random seed: the same seed gives the same pair (default 0)")
    s.add_argument("--point-cloud", action="store_true", help="point clouds instead of meshes (default: meshes)")
    s.add_argument("--quiet", action="store_true", help="no line saying what was written")
    s.set_defaults(func=_cmd_synth)
    e = sub.add_parser("eval", help="score a result folder against a ground-truth folder")
    e.add_argument("result_dir")
    e.add_argument("truth_dir")
    e.add_argument("--voxel", type=float, default=0.1, help="IoU voxel size (m)")
    e.add_argument("--point-tolerance", type=float, default=0.01, help="accuracy / completeness distance (m)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=_cmd_eval)
    b = sub.add_parser("bench", help="run a benchmark suite: every method on seeded synthetic pairs",
                       description="Run and score the methods on a benchmark suite. The only OCM_* variable read "
                       "is OCM_DGCNN_WEIGHTS (with --descriptor dgcnn).")
    b.add_argument("--suite", choices=["quick", "full", "semi-real", "real", "real-quick", "align"], default="quick",
                   help="(default quick) quick: 6 synthetic pairs, full: 34; both add the semi-real cases; "
                   "semi-real: those alone; "
                   "real: the real-scan suite built from ../shared/data (pipeline/evaluation/realscan.py), "
                   "real-quick: 12 of its pairs; align: the alignment stage (pipeline/evaluation/alignbench.py)")
    b.add_argument("--methods", nargs="+", help="methods to run (default: all on the synthetic suites; "
                   "ours palazzolo taneja c2c on the real suites)")
    b.add_argument("--detect", action="store_true", help="with --suite align: also run the detection on the real "
                   "revisits and on 2 synthetic pairs (slow)")
    b.add_argument("--descriptor", choices=["fpfh", "dgcnn"],
                   help="override descriptor.name (default fpfh; dgcnn reads its weights from OCM_DGCNN_WEIGHTS); "
                   "a non-default descriptor names its rows METHOD+DESCRIPTOR "
                   "(merge with an FPFH run for the descriptor table)")
    b.add_argument("--config", help="JSON configuration for every pair (see `ocm config`; default: the defaults)")
    b.add_argument("--format", choices=["table", "json", "markdown"], default="table",
                   help="how the report is printed (default table)")
    b.add_argument("--cache", help="folder for the generated pairs (default var/bench-cache)")
    b.add_argument("--out", help="keep every result folder under this folder (default: kept nowhere)")
    b.add_argument("--write", help="also write the markdown report (e.g. bench/RESULTS.md; default: not written)")
    b.add_argument("--save-json", help="also write the full report (every pair) as JSON (default: not written)")
    b.add_argument("--no-semi-real", action="store_true", help="skip the cases from ../shared/data "
                   "(default: included when present)")
    b.add_argument("--shard", default="0/1", help="K/N: run only the pairs i with i %% N == K (parallel runs; "
                   "default 0/1, all pairs)")
    b.add_argument("--merge", nargs="+", help="merge --save-json reports of shards instead of running")
    b.add_argument("--from-results", help="instead of running: score the result folders a run kept (--out) "
                   "for the pairs it finished")
    b.add_argument("--note", action="append", help="a line for the header of the markdown report (repeatable): "
                   "how the figures were made, e.g. which runs were merged")
    b.add_argument("--quiet", action="store_true", help="no per-pair progress on stderr")
    b.set_defaults(func=_cmd_bench)
    r = sub.add_parser("eval-3rscan", help="run and score the methods on 3RScan rescans")
    r.add_argument("root", help="folder with 3RScan.json and the scan folders")
    r.add_argument("--split", default="validation", help="train | validation | test | all")
    r.add_argument("--rescans", help="file with one rescan id a line (or ids separated by commas)")
    r.add_argument("--methods", nargs="+", help="methods to run (default: all)")
    r.add_argument("--config", help="JSON configuration (see `ocm config`)")
    r.add_argument("--out", help="write the ground truth, every result, table.md and report.json here")
    r.add_argument("--format", choices=["table", "json", "markdown"], default="table")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=_cmd_eval_3rscan)
    from .scene_cli import add_parser as add_scene_parser
    add_scene_parser(sub)   # ocm scene init|revisit|promote|history
    for name in SERVICE_COMMANDS:
        sub.add_parser(name, help=f"service: `ocm {name} --help`", add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    """``ocm``: the exit code. A reader that goes away (``ocm config | head``) ends the command
    quietly with 141, as SIGPIPE ends other Unix tools, never with a BrokenPipeError message."""
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)   # nothing more reaches the closed pipe at exit
        os.dup2(devnull, sys.stdout.fileno())
        return 141


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in SERVICE_COMMANDS:
        try:
            from service.cli import main as service_main
        except ImportError as exc:
            return _fail(f"the service is not installed ({exc}); pip install '.[service]'")
        return service_main(argv)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except InputError as exc:
        return _fail(str(exc).splitlines()[0] if str(exc) else "bad input")
    except KeyboardInterrupt:
        return _fail("interrupted", 130)
    except BrokenPipeError:
        raise
    except Exception as exc:  # internal error: one line, the traceback only on request
        if os.environ.get("OCM_TRACEBACK"):
            raise
        return _fail(f"internal error: {type(exc).__name__}: {exc} (set OCM_TRACEBACK=1 for details)", 1)


if __name__ == "__main__":
    sys.exit(main())
