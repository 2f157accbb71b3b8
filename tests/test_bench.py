"""The benchmark's suite definitions and output formats (pipeline/bench.py); no pipeline runs."""

from __future__ import annotations

import json

from pipeline.bench import JSON_KEYS, SCENARIOS, format_rows, full_suite, quick_suite, results_markdown
from pipeline.metrics import EvalObject, evaluate_pair
from pipeline.synth import SynthConfig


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
    from pipeline.bench import summary_rows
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
