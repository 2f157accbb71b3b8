"""Seconds per 100k points of the DGCNN descriptor on this machine.

Input: the ScanNet scene ``../shared/data/scannet_scene0000_00_mmdet3d/scene0000_00.bin``
(40,684 real points with colour) tiled side by side until there are at least ``--points``
points, so that the density stays that of the real scan; without it, a synthetic room.
Weights: ``--weights``, else $OCM_DGCNN_WEIGHTS, else ``../shared/models/dgcnn_semseg_s3dis_area6.t7``;
when none is found, randomly initialised weights (the cost does not depend on the values).

Prints one human line and one JSON line::

    .venv/bin/python bench/dgcnn_speed.py [--points 100000] [--device auto] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.features.dgcnn import DGCNNDescriptor, DGCNNSemSeg, WEIGHTS_ENV, _default_threads  # noqa: E402

SHARED = ROOT.parent / "shared"
SCANNET = SHARED / "data" / "scannet_scene0000_00_mmdet3d" / "scene0000_00.bin"
DEFAULT_WEIGHTS = SHARED / "models" / "dgcnn_semseg_s3dis_area6.t7"


def _scene(min_points: int) -> tuple[np.ndarray, np.ndarray, str]:
    if SCANNET.exists():
        raw = np.fromfile(SCANNET, dtype=np.float32).reshape(-1, 6).astype(np.float64)
        pts, rgb, source = raw[:, :3], raw[:, 3:] / 255.0, f"ScanNet scene0000_00 ({len(raw)} pts) tiled"
    else:
        rng = np.random.default_rng(0)
        n = 40_000
        # floor, two walls and some boxes of an 8 m x 8 m room, 3 m high
        floor = np.c_[rng.random((n // 2, 2)) * 8, np.zeros(n // 2)]
        wall = np.c_[rng.random(n // 4) * 8, np.zeros(n // 4), rng.random(n // 4) * 3]
        wall2 = np.c_[np.zeros(n // 4), rng.random(n // 4) * 8, rng.random(n // 4) * 3]
        pts = np.concatenate([floor, wall, wall2])
        rgb = rng.random(pts.shape)
        source = f"synthetic room ({len(pts)} pts; {SCANNET} absent) tiled"
    step = pts[:, 0].max() - pts[:, 0].min() + 0.5
    copies = int(np.ceil(min_points / len(pts)))
    tiled = np.concatenate([pts + np.array([i * step, 0.0, 0.0]) for i in range(copies)])
    return tiled, np.concatenate([rgb] * copies), source


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000, help="at least this many points (default 100k)")
    ap.add_argument("--weights", default=None)
    ap.add_argument("--device", default="auto", help="auto | cpu | cuda")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: CPUs available)")
    ap.add_argument("--layer", default="stages", help="stages (default) | conv7 | conv8")
    ap.add_argument("--stride", type=float, default=0.5)
    ap.add_argument("--repeat", type=int, default=1, help="timed runs; the best is reported")
    args = ap.parse_args(argv)

    weights = args.weights or os.environ.get(WEIGHTS_ENV) or (str(DEFAULT_WEIGHTS) if DEFAULT_WEIGHTS.exists() else None)
    if weights and Path(weights).is_file():
        desc = DGCNNDescriptor(weights=weights, layer=args.layer, stride=args.stride,
                               device=args.device, threads=args.threads)
        weights_note = weights
    else:
        torch.manual_seed(0)
        desc = DGCNNDescriptor(network=DGCNNSemSeg().eval(), layer=args.layer, stride=args.stride,
                               device=args.device, threads=args.threads)
        weights_note = "random (no weights found)"
    device = desc._device()
    threads = args.threads or _default_threads()

    pts, rgb, source = _scene(args.points)
    desc.describe(pts[:5000], rgb[:5000], None)          # warm-up: load weights, allocator, CUDA context
    times, cpu_times = [], []
    for _ in range(max(1, args.repeat)):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        feat = desc.describe(pts, rgb, None)
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    best = min(times)
    cpu = cpu_times[times.index(best)]
    try:
        load = os.getloadavg()[0]
    except OSError:  # pragma: no cover
        load = None
    per_100k = best * 100_000 / len(pts)
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or "cpu")
    print(f"DGCNN describe: {per_100k:.2f} s per 100k points ({len(pts)} points in {best:.2f} s; "
          f"layer {args.layer}, stride {args.stride} m, device {device.type} [{dev_name}], "
          f"torch threads {threads}, process CPU {cpu:.1f} s, load average {load}; {source}; weights {weights_note})")
    print(json.dumps({
        "bench": "dgcnn_speed", "seconds_per_100k_points": round(per_100k, 3), "seconds": round(best, 3),
        "points": int(len(pts)), "dim": int(feat.shape[1]), "layer": args.layer, "stride": args.stride,
        "device": device.type, "device_name": dev_name, "torch_threads": threads,
        "cpu_count": os.cpu_count(), "torch": torch.__version__, "source": source, "weights": weights_note,
        "runs": [round(t, 3) for t in times], "cpu_seconds": round(cpu, 3),
        "cpu_seconds_per_100k_points": round(cpu * 100_000 / len(pts), 3), "load_average_1min": load,
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
