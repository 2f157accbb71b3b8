"""How the method is measured: nothing here is part of the method itself (``pipeline/``).

- ``metrics``: the paper's evaluation (10 cm voxels, discovery at IoU > 20%, recall...) and
  this project's additions (transform errors, structure counts); ``ocm eval``.
- ``baselines``: the paper's comparison methods (``detect_changes(method=...)``: taneja,
  ransac-inliers, c2c; the dispatch is in ``pipeline/pipeline.py``).
- ``synth``: the synthetic scan-pair generator with ground truth; ``ocm synth``.
- ``semireal``: semi-real case builders from ``../shared/data`` (edited real scans).
- ``realscan``: the real-scan suite's case builders (furniture moved in real scans).
- ``bench``: the suites, running them, their tables and ``bench/RESULTS.md``; ``ocm bench``.
- ``alignbench``: the alignment stage's own suite; ``ocm bench --suite align``.
- ``threerscan``: the 3RScan evaluation; ``ocm eval-3rscan``.

Import order (no cycles): ``metrics``, ``synth``, ``baselines`` < ``semireal`` < ``realscan``
< ``bench`` < ``alignbench``, ``threerscan``. This package imports nothing heavy itself.
"""
