"""Upper (and a few lower) bounds on pipeline config values that the service accepts.

The pipeline's own config (``pipeline/config.py``) only says what is meaningful; a job queue
shared by tenants must also refuse what the workers cannot run in reasonable time and memory
(``ransac_iterations`` at 3,000,000 took three times as long as the default and held a worker).
Values are checked on the validated config, so defaults always pass; bounds are generous:
about 10x the defaults for cost-driving counts and sizes.
"""

from __future__ import annotations

from pipeline.config import PipelineConfig  # pydantic only

# (section, field): (minimum or None, maximum or None)
BOUNDS: dict[tuple[str, str], tuple[float | None, float | None]] = {
    ("input", "sample_spacing"): (0.002, 1.0),
    ("input", "max_points"): (None, 5_000_000),
    ("views", "width"): (None, 2048),
    ("views", "height"): (None, 2048),
    ("views", "yaw_steps"): (None, 72),
    ("views", "max_views"): (None, 1000),
    ("views", "grid_spacing"): (0.1, None),
    ("detection", "histogram_bins"): (None, 65536),
    ("detection", "dedup_voxel"): (0.001, None),
    ("supervoxels", "seed_resolution"): (0.01, None),
    ("supervoxels", "refinement_iterations"): (None, 20),
    ("descriptor", "voxel_size"): (0.005, None),
    ("descriptor", "fpfh_radius"): (None, 2.0),
    ("descriptor", "normal_radius"): (None, 1.0),
    ("descriptor", "dgcnn_threads"): (None, 64),
    ("registration", "region_radius"): (None, 5.0),
    ("registration", "max_keypoints"): (None, 50_000),
    ("registration", "ransac_iterations"): (None, 20_000),
    ("registration", "max_rounds"): (None, 50),
    ("registration", "top_k"): (None, 20),
    ("objects", "voxel_size"): (0.01, None),
    ("objects", "icp_iterations"): (None, 500),
    ("alignment", "max_points"): (None, 400_000),
    ("alignment", "icp_points"): (None, 100_000),
    ("alignment", "screen_points"): (None, 30_000),
    ("alignment", "probe_points"): (None, 50_000),
    ("alignment", "icp_iterations"): (None, 300),
    ("alignment", "ransac_iterations"): (None, 1_000_000),
    ("alignment", "refine_hypotheses"): (None, 30),
    ("alignment", "translations_per_yaw"): (None, 20),
    ("alignment", "voxel"): (0.005, None),
    ("alignment", "fpfh_voxel"): (0.01, None),
    ("alignment", "correlation_cell"): (0.02, None),
    ("input", "rgbd.voxel_size"): (0.005, None),
    ("input", "rgbd.max_resolution"): (None, 384),   # 384^3 voxels of 32 bytes: 1.8 GB
    ("input", "rgbd.max_frames"): (None, 5000),
    ("input", "rgbd.max_views"): (None, 1000),
}
MAX_LIST = {("views", "pitch_deg"): 16}
# a zip of an RGB-D frame folder (service/archives.py): what its entries may be
ARCHIVE_MAX_FILES = 20_000            # entries (7-Scenes: 3 files a frame)
ARCHIVE_MAX_UNPACKED_BYTES = 8 << 30  # all entries unpacked, declared and as they come out
ARCHIVE_MAX_RATIO = 100.0             # unpacked / packed, of the whole and of any entry over 1 MiB (a zip bomb)
ARCHIVE_MAX_DEPTH = 8                 # folders deep
ARCHIVE_MAX_NAME = 255                # characters of one path part
# paths on the worker's machine are the operator's business (OCM_DGCNN_WEIGHTS), never a client's
OPERATOR_ONLY = {("descriptor", "dgcnn_weights")}


def violations(config: PipelineConfig, given: dict) -> list[dict]:
    """What is out of bounds, as [{"loc": [section, field], "msg": ...}] (empty when all is well)."""
    out = []
    for (sec, name), (lo, hi) in BOUNDS.items():
        value = getattr(config, sec)
        for part in name.split("."):   # a nested model: input.rgbd.voxel_size
            value = getattr(value, part)
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            continue  # None, 'auto'
        if hi is not None and value > hi:
            out.append({"loc": [sec, *name.split(".")], "msg": f"at most {hi:g} on this service (got {value:g})"})
        if lo is not None and value < lo:
            out.append({"loc": [sec, *name.split(".")], "msg": f"at least {lo:g} on this service (got {value:g})"})
    vr = config.supervoxels.voxel_resolution
    if isinstance(vr, (int, float)) and vr < 0.002:
        out.append({"loc": ["supervoxels", "voxel_resolution"], "msg": f"at least 0.002 on this service (got {vr:g})"})
    for (sec, name), n in MAX_LIST.items():
        value = getattr(getattr(config, sec), name)
        if len(value) > n:
            out.append({"loc": [sec, name], "msg": f"at most {n} values on this service (got {len(value)})"})
    for sec, name in OPERATOR_ONLY:
        if isinstance(given.get(sec), dict) and name in given[sec]:
            out.append({"loc": [sec, name], "msg": "set by the operator only (not per job)"})
    return out
