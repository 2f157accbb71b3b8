"""Objects Can Move: 3D change detection by geometric transformation consistency.

    >>> from pipeline import detect_changes
    >>> result = detect_changes("reference.ply", "rescan.ply", poses="poses.json")
    >>> result.write("out/")

Stages, one module each (docs/PIPELINE.md): ``io`` and ``views`` (inputs), ``render`` and
``detection`` with ``threshold`` (step 1), ``supervoxels`` (VCCS), ``features``
(descriptors), ``registration`` (step 2), ``optimization`` (step 3), ``objects`` (step 4),
``result`` (the result folder); ``pipeline`` strings them together. How the method is
measured (metrics, baselines, synthetic and real-scan cases, the benchmark) is apart, in
``pipeline.evaluation``.
"""

from .config import PipelineConfig, default_config_dict
from .errors import Cancelled, InputError

__all__ = ["detect_changes", "ChangeResult", "PipelineConfig", "default_config_dict", "InputError",
           "Cancelled"]


def __getattr__(name):  # heavy imports (open3d) only when the pipeline itself is used
    if name == "detect_changes":
        from .pipeline import detect_changes
        return detect_changes
    if name == "ChangeResult":
        from .result import ChangeResult
        return ChangeResult
    raise AttributeError(name)
