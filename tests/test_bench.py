"""The benchmark's suite definitions and output formats (pipeline/evaluation/bench.py); no pipeline runs."""

from __future__ import annotations

import json

from pipeline.evaluation.bench import JSON_KEYS, SCENARIOS, format_rows, full_suite, quick_suite, results_markdown
from pipeline.evaluation.metrics import EvalObject, evaluate_pair
from pipeline.evaluation.synth import SynthConfig


def test_suites():
    full, quick = full_suite(), quick_suite()
    assert len(full) >= 30 and 5 <= len(quick) <= 7
    assert len({c.seed for c in full}) == len(full)           # every pair its own seed
    assert {c.name for c in quick} <= {c.name for c in full}
    for scen in ("large-moves", "small-moves", "rotation-in-place", "slide-along-itself", "touching", "non-rigid",
                 "partial-rescan", "misalignment", "noise-holes", "point-cloud", "no-change"):
        assert scen in SCENARIOS
    for c in full:
        SynthConfig(**c.synth)                                  # every case is a valid config


def _rows():
    import numpy as np
    g = np.random.default_rng(0).uniform(0, 1, (200, 3))
    e = evaluate_pair([EvalObject("added", None, None, g)], [EvalObject("added", None, None, g)])
    case = {"case": "x-1", "scenario": "x", "kind": "synthetic", "results": {"ours": {"eval": e, "seconds": 2.0}}}
    return case


def test_formats():
    from pipeline.evaluation.bench import summary_rows
    case = _rows()
    rows = summary_rows([case], ["ours"], "quick")
    data = json.loads(format_rows(rows, "json"))
    assert data[0]["method"] == "ours" and tuple(data[0]) == JSON_KEYS
    assert data[0]["discovery"] == 1.0 and data[0]["seconds"] == 2.0
    assert "| method |" in format_rows(rows, "markdown")
    assert format_rows(rows, "table").splitlines()[1].startswith("ours")
    md = results_markdown({"suite": "quick", "methods": ["ours"], "cases": [case], "rows": rows,
                           "semi_real": {"cases": [], "note": "semi-real cases skipped: /x is absent"}})
    for needle in ("date:", "machine:", "commit:", "semi-real cases skipped"):
        assert needle in md


def _case(name: str, method: str, t_err: float, desc_s: float, points: int) -> dict:
    """A pair on which ``method`` recovered one transform ``t_err`` m off (of one moved object)."""
    import numpy as np
    g = np.random.default_rng(1).uniform(0, 1, (200, 3))
    shift = np.eye(4)
    shift[0, 3] = 1.0
    off = shift.copy()
    off[0, 3] += t_err
    truth = [EvalObject("moved", shift, g, g + [1.0, 0, 0])]
    pred = [EvalObject("moved", off, g, g + [1.0, 0, 0])]
    return {"case": name, "scenario": "x", "kind": "synthetic",
            "results": {method: {"eval": evaluate_pair(pred, truth), "seconds": 3.0,
                                 "descriptor_seconds": desc_s, "described_points": points}}}


def test_descriptor_comparison_merges_runs_by_pair():
    from pipeline.evaluation.bench import descriptor_rows, merge_reports, summary_rows, variant
    assert variant("ours", "fpfh") == "ours" and variant("ours", "dgcnn") == "ours+dgcnn"
    fp = {"suite": "quick", "methods": ["ours"], "semi_real": None, "failed": [],
          "cases": [_case("a-1", "ours", 0.15, 1.0, 50_000), _case("b-1", "ours", 0.01, 1.0, 50_000)]}
    dg = {"suite": "quick", "methods": ["ours+dgcnn"], "semi_real": None, "failed": [],
          "cases": [_case("a-1", "ours+dgcnn", 0.02, 20.0, 50_000)]}       # only one pair finished
    for r in (fp, dg):
        r["rows"] = summary_rows(r["cases"], r["methods"], "quick")
    merged = merge_reports([fp, dg])
    assert merged["methods"] == ["ours", "ours+dgcnn"]
    assert len(merged["cases"]) == 2 and set(merged["cases"][0]["results"]) == {"ours", "ours+dgcnn"}
    rows = {r["method"]: r for r in descriptor_rows(merged)}
    # like for like: only pair a-1, where FPFH missed (15 cm > 10 cm) and DGCNN did not
    assert rows["ours"]["suite"] == "1 synthetic"
    assert rows["ours"]["transform_recall_10cm_10deg"] == 0.0
    assert rows["ours+dgcnn"]["transform_recall_10cm_10deg"] == 1.0
    assert abs(rows["ours+dgcnn"]["descriptor_s_per_100k"] - 40.0) < 1e-9     # 20 s on 50k points
    assert abs(summary_rows(fp["cases"], ["ours"], "q")[0]["descriptor_s_per_100k"] - 2.0) < 1e-9
    md = results_markdown({**merged, "notes": ["two shards merged"]})
    assert "## Descriptors: FPFH (default) against DGCNN" in md and "| ours+dgcnn | 1 synthetic |" in md
    assert "- two shards merged\n" in md
