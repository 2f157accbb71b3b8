"""The benchmark: suites of seeded synthetic pairs (and semi-real cases when
``../shared/data`` is present), every method on every pair, one method x metric table.

    ocm bench --suite quick|full|real|real-quick [--methods ours palazzolo ...] [--format table|json|markdown]

A *case* is a named scenario with its :class:`~pipeline.evaluation.synth.SynthConfig` and a seed.
``quick`` has 6 pairs, ``full`` 34 (every scenario of :mod:`pipeline.evaluation.synth`). Each pair is generated
into a cache folder once, all methods run on it through
:func:`pipeline.pipeline.run_methods` (shared stages computed once; each method's
``seconds`` are the stages it needs, as if run alone), and each result is scored with
:func:`pipeline.evaluation.metrics.evaluate_pair`. Suite figures are :func:`pipeline.evaluation.metrics.aggregate`
over the pairs (object sides pooled; discovery_cc, recall, precision averaged per pair).

``real`` (and its 12-pair subset ``real-quick``) are the real-scan cases of
:mod:`pipeline.evaluation.realscan`, built from ``../shared/data`` into the same cache at run time; when
the data is absent they are skipped and the report says so.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from .metrics import aggregate, load_objects
from ..pipeline import DEFAULT_METHODS, METHODS

BENCH_VIEWS = 48       # poses per synthetic pair (the synth default is 80): a bench pair in about a minute


@dataclass(frozen=True)
class Case:
    """One benchmark pair: ``scenario`` name, synthetic config overrides and seed."""

    scenario: str
    seed: int
    synth: dict = field(default_factory=dict)
    kind: str = "synthetic"          # "synthetic", "semi-real" or "real" (synth = {"room": ...})

    @property
    def name(self) -> str:
        if self.kind == "real":
            return f"real-{self.scenario}-{self.synth['room'].replace(':', '-')}-{self.seed}"
        return f"{self.scenario}-{self.seed}"


NO_CHANGE = {"num_moved": 0, "num_added": 0, "num_removed": 0}

# scenario -> (synth overrides per case, seeds)
SCENARIOS: dict[str, list[dict]] = {
    "large-moves": [{}, {}, {}, {}],
    "small-moves": [{"move_range": (0.05, 0.10), "yaw_range_deg": (-5.0, 5.0)}] * 3,
    "rotation-in-place": [{"motion": "in_place", "yaw_range_deg": (30.0, 120.0)}] * 3,
    "slide-along-itself": [{"motion": "slide", "move_range": (0.15, 0.4)}] * 3,
    "touching": [{"num_moved": 3, "touching": True}] * 3,
    "non-rigid": [{"num_deformed": 1}] * 3,
    "partial-rescan": [{"rescan_coverage": 0.6}] * 3,
    "misalignment": [{"misalignment_m": 0.005, "misalignment_deg": 0.25},
                     {"misalignment_m": 0.01, "misalignment_deg": 0.5},
                     {"misalignment_m": 0.02, "misalignment_deg": 1.0}],
    "noise-holes": [{"noise_std": 0.006, "holes": 8}, {"noise_std": 0.01, "holes": 12}],
    "point-cloud": [{"point_cloud": True}] * 3,
    "no-change": [dict(NO_CHANGE), dict(NO_CHANGE), {**NO_CHANGE, "point_cloud": True},
                  {**NO_CHANGE, "misalignment_m": 0.01, "misalignment_deg": 0.5}],
}


def full_suite() -> list[Case]:
    out = []
    for k, (scenario, variants) in enumerate(SCENARIOS.items()):
        for j, synth in enumerate(variants):
            out.append(Case(scenario, 100 * (k + 1) + j, dict(synth)))
    return out


def quick_suite() -> list[Case]:
    keep = {"large-moves": 1, "small-moves": 1, "touching": 1, "non-rigid": 1, "partial-rescan": 1, "no-change": 1}
    out, seen = [], {}
    for c in full_suite():
        if seen.get(c.scenario, 0) < keep.get(c.scenario, 0):
            seen[c.scenario] = seen.get(c.scenario, 0) + 1
            out.append(c)
    return out


def real_suite() -> list[Case]:
    """The real-scan suite (:func:`pipeline.evaluation.realscan.suite_plan`)."""
    from .realscan import suite_plan
    return [Case(scen, seed, {"room": room}, "real") for scen, room, seed in suite_plan()]


def real_quick_suite() -> list[Case]:
    """About one real-scan pair per scenario over several rooms (a subset of ``real``)."""
    from .realscan import quick_plan
    return [Case(scen, seed, {"room": room}, "real") for scen, room, seed in quick_plan()]


SUITES: dict[str, Callable[[], list[Case]]] = {"quick": quick_suite, "full": full_suite,
                                               "semi-real": lambda: [],   # the semi-real cases alone
                                               "real": real_suite, "real-quick": real_quick_suite}


def prepare_real_case(case: Case, cache: Path, data_root: str | Path | None = None) -> Path:
    """A real-scan case's folder, built once from the shared data (:func:`pipeline.evaluation.realscan.build_case`);
    raises :class:`pipeline.evaluation.realscan.DataAbsent` / ``BuildError``."""
    import shutil
    from .realscan import build_case, build_version
    from .semireal import default_data_root
    folder = cache / case.name
    stamp = folder / "case.json"
    want = {"seed": case.seed, "scenario": case.scenario, "room": case.synth["room"],
            "version": build_version(case.scenario)}
    if stamp.is_file() and (folder / "ground_truth" / "result.json").is_file():
        if {k: v for k, v in json.loads(stamp.read_text()).items() if k in want} == want:
            return folder
    if folder.exists():
        shutil.rmtree(folder)
    root = Path(data_root) if data_root else default_data_root()
    info = build_case(root, case.scenario, case.synth["room"], case.seed, folder)
    stamp.write_text(json.dumps({**want, "build": info}, indent=1, default=float))
    return folder


def prepare_case(case: Case, cache: Path, data_root: str | Path | None = None) -> Path:
    """The pair's folder (reference.ply, rescan.ply, poses.json, ground_truth/), made once."""
    if case.kind == "real":
        return prepare_real_case(case, cache, data_root)
    from .synth import GENERATOR_VERSION, SynthConfig, make_pair, write_pair
    folder = cache / case.name
    stamp = folder / "case.json"
    want = json.dumps({"seed": case.seed, "synth": case.synth, "views": BENCH_VIEWS,
                       "generator": GENERATOR_VERSION}, sort_keys=True)
    if stamp.is_file() and stamp.read_text() == want:
        return folder
    cfg = SynthConfig(**{"num_views": BENCH_VIEWS, **case.synth})
    write_pair(make_pair(case.seed, cfg), folder)
    stamp.write_text(want)
    return folder


def run_case(folder: Path, methods: list[str], out_root: Path | None = None, config=None) -> dict[str, dict]:
    """All methods on one prepared pair folder: method -> {"eval": evaluate_pair result, "seconds"}."""
    from ..pipeline import run_methods
    poses = folder / "poses.json"
    gt = folder / "ground_truth"
    results = run_methods(folder / "reference.ply", folder / "rescan.ply", methods,
                          poses=poses if poses.is_file() else None, config=config,
                          gt_transforms=gt / "result.json")
    out = {}
    for m, r in results.items():
        if out_root is not None:
            r.write(out_root / folder.name / m)
            pred = load_objects(out_root / folder.name / m)
        else:
            import tempfile
            with tempfile.TemporaryDirectory() as tmp:
                r.write(tmp)
                pred = load_objects(tmp)
        out[m] = {"eval": evaluate_case(pred, gt), "seconds": float(r.timings_s["total"]),
                  **descriptor_cost(r.timings_s, r.inputs)}
    return out


def evaluate_case(pred: list, gt_dir: Path) -> dict:
    """The evaluation of predicted objects against a case's ground_truth folder: on structure
    (:func:`pipeline.evaluation.metrics.evaluate_structure_pair`) when it holds ``structure_reference.ply``
    (a real revisit without change labels), else :func:`pipeline.evaluation.metrics.evaluate_pair`."""
    from .metrics import evaluate_against
    return evaluate_against(pred, gt_dir)


def descriptor_cost(timings_s: dict, inputs: dict) -> dict:
    """{"descriptor_seconds", "described_points"} of a result that computed descriptors, else {}."""
    d = inputs.get("descriptor")
    if not d or "descriptors" not in timings_s:
        return {}
    return {"descriptor_seconds": float(timings_s["descriptors"]), "described_points": int(d["points"])}


def semi_real_cases(methods, data_root=None, cache=None, out_root=None, log=None, config=None) -> dict:
    """Run the semi-real cases (:mod:`pipeline.evaluation.semireal`) that the data allows:
    {"cases": [per-case dicts], "note": str}."""
    from .semireal import KITCHEN, SUBSCANS, build_3rscan_case, build_kitchen_case, default_data_root
    root = Path(data_root) if data_root else default_data_root()
    cache = Path(cache or "var/bench-cache")
    if not root.is_dir():
        return {"cases": [], "note": f"semi-real cases skipped: {root} is absent"}
    builders = []
    for k in (1, 2):
        npy = root / SUBSCANS / f"scene_{k}_data.npy"
        builders.append((f"3rscan-scene{k}", npy.is_file(), lambda f, npy=npy: build_3rscan_case(npy, f, seed=0)))
    builders.append(("7scenes-kitchen-nochange", (root / KITCHEN / "frames").is_dir(),
                     lambda f: build_kitchen_case(root / KITCHEN, f)))
    out, notes = [], []
    for name, present, build in builders:
        if not present:
            notes.append(f"{name}: skipped, its data is absent under {root}")
            continue
        folder = cache / name
        if not (folder / "ground_truth" / "result.json").is_file():
            if build(folder) is None:
                notes.append(f"{name}: skipped, the data did not give a case")
                continue
        try:
            res = run_case(folder, list(methods), Path(out_root) if out_root else None, config)
        except Exception as exc:  # reported, the others go on
            notes.append(f"{name}: FAILED {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            if log:
                log(f"[semi-real] {name}: FAILED {type(exc).__name__}: {exc}")
            continue
        out.append({"case": name, "scenario": name, "kind": "semi-real", "results": res})
        if log:
            log(f"[semi-real] {name}: " + ", ".join(
                f"{m} disc {r['eval']['discovery']} fp {r['eval']['fp_objects']}" for m, r in res.items()))
    return {"cases": out, "note": "; ".join(notes)}


def default_methods(suite: str) -> list[str]:
    """The methods a suite runs unless told: every method on the synthetic suites (c2c included);
    on the real suites ``ours``, ``palazzolo``, ``taneja`` and ``c2c`` (:data:`pipeline.pipeline.DEFAULT_METHODS`;
    ``gt-transforms`` and ``ransac-inliers`` on request), so that ``make bench-real`` stays within
    about 40 minutes on two cores."""
    return list(DEFAULT_METHODS if suite.startswith("real") else METHODS)


def run_suite(suite: str, methods: list[str] | None = None, cache: str | Path | None = None,
              out_root: str | Path | None = None, log: Callable[[str], None] | None = None,
              semi_real: bool = True, data_root: str | Path | None = None, shard: tuple[int, int] = (0, 1),
              config=None) -> dict:
    """Run a suite; returns {"suite", "methods", "descriptor", "cases": [...], "rows": [...], "semi_real": ...}.

    ``config`` (a :class:`~pipeline.config.PipelineConfig`, dict or path; None = defaults) is used
    for every pair, e.g. ``{"descriptor": {"name": "dgcnn"}}`` for the descriptor comparison.
    """
    from ..pipeline import _as_config
    cfg = _as_config(config)
    methods = list(methods or default_methods(suite))
    cache = Path(cache or os.environ.get("OCM_BENCH_CACHE", "var/bench-cache"))
    cache.mkdir(parents=True, exist_ok=True)
    out_root = Path(out_root) if out_root else None
    cases = [c for i, c in enumerate(SUITES[suite]()) if i % shard[1] == shard[0]]   # shard k of n
    per_case, failed, absent = [], [], []
    for i, case in enumerate(cases):
        t0 = time.perf_counter()
        try:
            folder = prepare_case(case, cache, data_root)
        except Exception as exc:   # a real case whose data is absent or does not give the case
            from .realscan import DataAbsent
            if isinstance(exc, DataAbsent):
                absent.append(str(exc))
            else:
                failed.append(f"{case.name}: not built: {type(exc).__name__}: {exc}")
            if log:
                log(f"[{i + 1}/{len(cases)}] {case.name}: skipped: {type(exc).__name__}: {exc}")
            continue
        try:
            res = _label(run_case(folder, methods, out_root, cfg), cfg.descriptor.name)
        except Exception as exc:  # one broken pair is reported, the suite goes on
            if log:
                log(f"[{i + 1}/{len(cases)}] {case.name}: FAILED {type(exc).__name__}: {exc}")
            failed.append(f"{case.name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
            continue
        per_case.append({"case": case.name, "scenario": case.scenario, "kind": case.kind, "results": res,
                         **({"room": case.synth["room"]} if case.kind == "real" else {})})
        if log:
            log(f"[{i + 1}/{len(cases)}] {case.name}: {time.perf_counter() - t0:.0f} s; "
                + ", ".join(f"{m} disc {_f(r['eval']['discovery'])} iou {_f(r['eval']['mean_iou'])} "
                            f"fp {r['eval']['fp_objects']}" + _struct(r['eval']) for m, r in res.items()))
    semi = None
    if absent:   # the real suites: say clearly that (and why) pairs were not run
        semi = {"cases": [], "note": f"real-scan cases skipped ({len(absent)} of {len(cases)}): the shared data is "
                                     f"absent: {'; '.join(sorted(set(absent)))}"}
    elif semi_real and not suite.startswith("real"):   # the real suites hold their own semi-real cases
        semi = semi_real_cases(methods, data_root, cache, out_root, log, cfg)
        for c in semi.get("cases", []):
            c["results"] = _label(c["results"], cfg.descriptor.name)
    methods = [variant(m, cfg.descriptor.name) for m in methods]
    return {"suite": suite, "methods": methods, "descriptor": cfg.descriptor.name, "cases": per_case, "failed": failed,
            "rows": summary_rows(per_case, methods, suite), "semi_real": semi}


DEFAULT_DESCRIPTOR = "fpfh"


def variant(method: str, descriptor: str) -> str:
    """The method's name in a report: ``ours`` with the default descriptor, ``ours+dgcnn`` otherwise."""
    return method if descriptor == DEFAULT_DESCRIPTOR else f"{method}+{descriptor}"


def _label(results: dict, descriptor: str) -> dict:
    return {variant(m, descriptor): r for m, r in results.items()}


def _struct(e: dict) -> str:
    v = e.get("structure_share")
    return "" if v is None else f" struct {100 * v:.2f}%"


def _f(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def summary_rows(per_case: list[dict], methods: list[str], suite: str, label: str | None = None) -> list[dict]:
    """One row per method: the suite metrics and mean seconds per pair."""
    rows = []
    for m in methods:
        evals = [c["results"][m]["eval"] for c in per_case if m in c["results"]]
        if not evals:
            continue
        agg = aggregate(evals)
        secs = [c["results"][m]["seconds"] for c in per_case if m in c["results"]]
        row = {"method": m, "suite": label or suite, **{k: v for k, v in agg.items()}}
        row["seconds"] = sum(secs) / len(secs)
        cost = [c["results"][m] for c in per_case if "described_points" in c["results"].get(m, {})]
        npts = sum(r["described_points"] for r in cost)
        row["descriptor_s_per_100k"] = (1e5 * sum(r["descriptor_seconds"] for r in cost) / npts) if npts else None
        rows.append(row)
    return rows


def scenario_rows(per_case: list[dict], methods: list[str]) -> list[dict]:
    out = []
    for scen in dict.fromkeys(c["scenario"] for c in per_case):
        out += summary_rows([c for c in per_case if c["scenario"] == scen], methods, scen)
    return out


JSON_KEYS = ("method", "suite", "mean_iou", "discovery", "discovery_cc", "recall", "precision", "fp_objects",
             "seconds", "transform_recall_10cm_10deg", "transform_recall_20cm_20deg", "median_translation_error_m",
             "median_rotation_error_deg", "descriptor_s_per_100k", "structure_share")
TABLE_COLUMNS = [("method", "method"), ("suite", "suite"), ("mean_iou", "mIoU"), ("discovery", "disc"), ("discovery_cc", "disc_cc"),
                 ("recall", "recall"), ("precision", "prec"), ("accuracy", "acc@1cm"), ("completeness", "comp@1cm"),
                 ("transform_recall_10cm_10deg", "T@10"), ("transform_recall_20cm_20deg", "T@20"),
                 ("median_translation_error_m", "t_err m"), ("median_rotation_error_deg", "r_err deg"),
                 ("type_accuracy", "type"), ("fp_objects", "fp/pair"), ("nochange_false_volume_m3", "nc fp m3"),
                 ("nochange_clean_share", "nc clean"), ("structure_share", "struct in"), ("seconds", "s/pair"),
                 ("descriptor_s_per_100k", "desc s/100k")]


def _cell(v, key) -> str:
    if v is None:
        return "-"
    if key in ("method", "suite"):
        return str(v)
    if key in ("seconds", "descriptor_s_per_100k"):
        return f"{v:.1f}"
    if key in ("median_translation_error_m", "nochange_false_volume_m3"):
        return f"{v:.3f}"
    if key == "structure_share":
        return f"{100 * v:.2f}%"
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def format_rows(rows: list[dict], fmt: str, title: str = "") -> str:
    if fmt == "json":
        return json.dumps([{k: r.get(k) for k in JSON_KEYS} for r in rows], indent=2)
    heads = [h for _, h in TABLE_COLUMNS]
    cells = [[_cell(r.get(k), k) for k, _ in TABLE_COLUMNS] for r in rows]
    if fmt == "markdown":
        lines = ["| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
        lines += ["| " + " | ".join(c) + " |" for c in cells]
        return ((f"**{title}**\n\n" if title else "") + "\n".join(lines))
    widths = [max(len(h), *(len(c[i]) for c in cells)) if cells else len(h) for i, h in enumerate(heads)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(heads, widths))]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in cells]
    return ((title + "\n") if title else "") + "\n".join(lines)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.node()}, {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


def commit() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=10)
        return rev.stdout.strip() + (" (with uncommitted changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


REAL_BEGIN, REAL_END = "<!-- real-suite:begin -->", "<!-- real-suite:end -->"


def real_section(report: dict) -> str:
    """The ``real`` section of bench/RESULTS.md (suites ``real`` / ``real-quick``): header, the
    table over all pairs (pairs scored on structure only count for ``struct in`` alone), one
    table per scenario (every method), skipped and failed pairs."""
    from datetime import datetime, timezone
    from .realscan import room_of
    cases = report["cases"]
    rooms = sorted({room_of(c["room"]) for c in cases if c.get("room")})
    lines = [REAL_BEGIN, f"## Real scans: suite `{report['suite']}`", "",
             f"- date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
             f"- machine: {machine()}", f"- commit: {commit()}",
             f"- pairs: {len(cases)} ({len(rooms)} rooms); methods: {', '.join(report['methods'])}",
             f"- command: `ocm bench --suite {report['suite']} --format markdown` (`make bench-real`: two shards, "
             "merged)",
             *[f"- {line}" for line in report.get("notes", [])], "",
             "Cases are built from the real scans in `../shared/data` (ScanNet, 3RScan, 7-Scenes) at run time, "
             "as `pipeline/evaluation/realscan.py` describes: furniture moved / turned / slid / removed / added by its "
             "instance labels, the floor filled where it stood, and the rescan a new resampling of the surface "
             "with 3-8 mm noise, holes, 10-25 % unscanned and a 0.2-0.5 deg / 1-2 cm misalignment (the ground "
             "truth is without it). `kitchen-no-change` is a real TSDF-fused revisit of one kitchen (partly "
             "overlapping frame ranges). `revisit` pairs are real ScanNet revisits (furniture really moved, no "
             "labels), aligned once: scored ONLY on structure (`struct in` = share of wall/floor/ceiling points "
             "within 2 cm of a reported object; target <= 1 %).", ""]
    semi = report.get("semi_real") or {}
    if semi.get("note"):
        lines += [semi["note"], ""]
    if not cases:
        return "\n".join(lines + ["No pair ran.", "", REAL_END]) + "\n"
    lines += ["### All pairs", "", format_rows(summary_rows(cases, report["methods"], report["suite"]), "markdown"), ""]
    if report.get("failed"):
        lines += [f"Failed pairs (left out of the figures): {'; '.join(report['failed'])}", ""]
    lines += ["### Per scenario", ""]
    for row_group in _group(scenario_rows(cases, report["methods"])):
        n = sum(1 for c in cases if c["scenario"] == row_group[0]["suite"])
        lines += [format_rows(row_group, "markdown", f"{row_group[0]['suite']} ({n} pairs)"), ""]
    return "\n".join(lines + [REAL_END]) + "\n"


def write_results(path: str | Path, report: dict) -> None:
    """Write the markdown report to ``path``: a real suite replaces (or appends) the file's real
    section and keeps the rest; another suite rewrites the file but keeps its real section."""
    path = Path(path)
    old = path.read_text() if path.is_file() else ""
    b, e = old.find(REAL_BEGIN), old.find(REAL_END)
    has_real = b >= 0 and e > b
    if report["suite"].startswith("real"):
        section = real_section(report)
        if has_real:
            text = old[:b] + section.rstrip("\n") + old[e + len(REAL_END):]
        else:
            text = old.rstrip("\n") + ("\n\n" if old else "") + section
    else:
        text = results_markdown(report)
        if has_real:
            text = text.rstrip("\n") + "\n\n" + old[b:e + len(REAL_END)] + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def results_markdown(report: dict) -> str:
    """bench/RESULTS.md: date, machine, commit, the suite table, per-scenario tables, semi-real rows
    (for the real suites: :func:`real_section`)."""
    from datetime import datetime, timezone
    if report["suite"].startswith("real"):
        return real_section(report)
    lines = [f"# Benchmark results: suite `{report['suite']}`", "",
             f"- date: {datetime.now(timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}",
             f"- machine: {machine()}", f"- commit: {commit()}",
             f"- pairs: {len(report['cases'])} synthetic ({BENCH_VIEWS} poses each); methods: "
             f"{', '.join(report['methods'])}",
             "- command: `ocm bench --suite " + report["suite"] + " --format markdown`",
             *[f"- {line}" for line in report.get("notes", [])], "",
             "Metric names (docs in `pipeline/evaluation/metrics.py`): mIoU = mean best IoU per ground-truth object side "
             "(0.1 m voxels); disc = share of sides with IoU > 0.2; disc_cc = the paper's protocol (components "
             "of all ground-truth voxels vs components of all predicted voxels; what the authors' code prints "
             "as \"Mean IoU\"); recall / prec = voxel recall / precision per pair, averaged; acc/comp = point "
             "accuracy / completeness at 1 cm; T@10, T@20 = transform recall at (10 cm, 10 deg), (20 cm, 20 deg); "
             "type = change-type accuracy; fp/pair = predicted objects sharing no voxel with the truth; nc = "
             "no-change pairs (false volume m^3 per pair, share of pairs without a false object > 0.02 m^3); "
             "s/pair = seconds per pair for that method alone (shared stages counted for each method).", "",
             "## All synthetic pairs", "", format_rows(report["rows"], "markdown"), "",
             *([f"Failed pairs (left out of the figures): {'; '.join(report['failed'])}", ""]
               if report.get("failed") else []),
             "## Per scenario", ""]
    for row_group in _group(scenario_rows(report["cases"], report["methods"])):
        lines += [format_rows(row_group, "markdown", row_group[0]["suite"]), ""]
    lines += descriptor_section(report)
    lines += ["## Semi-real cases (../shared/data)", ""]
    semi = report.get("semi_real")
    if not semi or not semi.get("cases"):
        lines.append((semi or {}).get("note", "not run"))
    else:
        if semi.get("note"):
            lines += [semi["note"], ""]
        for c in semi["cases"]:
            lines += [format_rows(summary_rows([c], report["methods"], c["case"]), "markdown", c["case"]), ""]
    return "\n".join(lines) + "\n"


DESCRIPTOR_COLUMNS = [("method", "method"), ("suite", "pairs"), ("transform_recall_10cm_10deg", "T@10"),
                      ("transform_recall_20cm_20deg", "T@20"), ("median_translation_error_m", "t_err m"),
                      ("median_rotation_error_deg", "r_err deg"), ("mean_iou", "mIoU"), ("discovery", "disc"),
                      ("descriptor_s_per_100k", "desc s/100k"), ("seconds", "s/pair")]


def descriptor_rows(report: dict) -> list[dict]:
    """For each method run with several descriptors (``ours``, ``ours+dgcnn``, ...): one row per
    variant over the synthetic pairs that every variant finished (a like-for-like comparison)."""
    rows = []
    bases = dict.fromkeys(m.split("+")[0] for m in report["methods"])
    for base in bases:
        variants = [m for m in report["methods"] if m.split("+")[0] == base]
        if len(variants) < 2:
            continue
        common = [c for c in report["cases"] if all(v in c["results"] for v in variants)]
        rows += summary_rows(common, variants, f"{len(common)} synthetic")
        semi = (report.get("semi_real") or {}).get("cases", [])
        common_semi = [c for c in semi if all(v in c["results"] for v in variants)]
        if common_semi:
            rows += summary_rows(common_semi, variants, f"{len(common_semi)} semi-real")
    return rows


def descriptor_section(report: dict) -> list[str]:
    rows = descriptor_rows(report)
    if not rows:
        return []
    heads = [h for _, h in DESCRIPTOR_COLUMNS]
    lines = ["## Descriptors: FPFH (default) against DGCNN", "",
             "Transform recall and median errors of the recovered transforms, each variant on the same pairs; "
             "desc s/100k = seconds of the descriptor stage per 100k described points (both sides) on this "
             "machine.", "", "| " + " | ".join(heads) + " |", "|" + "|".join("---" for _ in heads) + "|"]
    lines += ["| " + " | ".join(_cell(r.get(k), k if k != "suite" else "method") for k, _ in DESCRIPTOR_COLUMNS)
              + " |" for r in rows]
    return lines + [""]


def report_from_results(suite: str, out_root: str | Path, cache: str | Path, methods: list[str] | None = None) -> dict:
    """A report rebuilt from the result folders a run kept (``--out``): every pair of the suite
    whose methods all have a result.json there (a run that was stopped still gives figures)."""
    import json as _json
    methods = list(methods or default_methods(suite))
    out_root, cache = Path(out_root), Path(cache)
    per_case, missing = [], []
    for case in SUITES[suite]():
        gt = cache / case.name / "ground_truth"
        dirs = {m: out_root / case.name / m for m in methods}
        if not gt.is_dir() or not all((d / "result.json").is_file() for d in dirs.values()):
            missing.append(case.name)
            continue
        res = {}
        for m, d in dirs.items():
            rj = _json.loads((d / "result.json").read_text())
            name = variant(m, rj.get("config", {}).get("descriptor", {}).get("name", DEFAULT_DESCRIPTOR))
            res[name] = {"eval": evaluate_case(load_objects(d), gt), "seconds": float(rj["timings_s"]["total"]),
                         **descriptor_cost(rj["timings_s"], rj.get("inputs", {}))}
        per_case.append({"case": case.name, "scenario": case.scenario, "kind": case.kind, "results": res,
                         **({"room": case.synth["room"]} if case.kind == "real" else {})})
    failed = [f"{n}: not run" for n in missing]
    methods = list(dict.fromkeys(m for c in per_case for m in c["results"])) or methods
    return {"suite": suite, "methods": methods, "cases": per_case, "failed": failed,
            "rows": summary_rows(per_case, methods, suite), "semi_real": None}


def merge_reports(reports: list[dict]) -> dict:
    """One report from the reports of several shards of one suite (``--shard k/n`` runs)."""
    first = reports[0]
    methods = list(dict.fromkeys(m for r in reports for m in r["methods"]))
    cases = _merge_cases(c for r in reports for c in r["cases"])
    order = {c.name: i for i, c in enumerate(SUITES[first["suite"]]())}
    cases.sort(key=lambda c: order.get(c["case"], len(order)))
    semis = [r["semi_real"] for r in reports if r.get("semi_real") and r["semi_real"].get("cases")]
    semi = ({"cases": _merge_cases(c for s in semis for c in s["cases"]), "note": semis[0].get("note", "")}
            if semis else first.get("semi_real"))
    return {"suite": first["suite"], "methods": methods, "cases": cases,
            "failed": [f for r in reports for f in r.get("failed", [])],
            "rows": summary_rows(cases, methods, first["suite"]), "semi_real": semi}


def _merge_cases(cases) -> list[dict]:
    """Cases of several reports, one per pair: the results of every method (variant) that ran on it."""
    out: dict[str, dict] = {}
    for c in cases:
        if c["case"] in out:
            out[c["case"]]["results"].update(c["results"])
        else:
            out[c["case"]] = {**c, "results": dict(c["results"])}
    return list(out.values())


def _group(rows):
    out, cur = [], []
    for r in rows:
        if cur and r["suite"] != cur[0]["suite"]:
            out.append(cur)
            cur = []
        cur.append(r)
    if cur:
        out.append(cur)
    return out
