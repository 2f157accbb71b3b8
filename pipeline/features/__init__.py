"""Per-point descriptors behind one small interface.

A descriptor is any object with a ``name`` and a ``describe`` method::

    describe(points (N, 3) float64 m, colors (N, 3) in [0, 1] or None,
             normals (N, 3) or None) -> (N, D) float32

It is called once per scan, on the whole (thinned) scan, so that descriptors that need
scene-level context (the DGCNN's room-normalised coordinates) have it. A descriptor with a
``context_radius`` (m) attribute is local: the pipeline may call it on a crop that holds
every point within that radius of the points it needs. A descriptor with ``regional =
True`` takes ``describe(..., where=mask)`` and computes only what the marked rows need
(the DGCNN runs only the blocks that hold them). Optional attributes the pipeline reads:
``yaw_views`` (the rescan is described that many times, turned about the vertical, for a
descriptor that is not rotation invariant) and ``skip_structure`` (the descriptor labels
points with ``describe_and_label`` and ``structure_labels()`` names the labels that never
move; those points stay out of the matching). Rows must be
comparable across the two scans with the L2 distance. :func:`get_descriptor` builds
the one a :class:`~pipeline.config.DescriptorConfig` names.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from ..config import DescriptorConfig


class Descriptor(Protocol):
    name: str

    def describe(self, points: np.ndarray, colors: np.ndarray | None,
                 normals: np.ndarray | None) -> np.ndarray: ...


def get_descriptor(config: DescriptorConfig) -> Descriptor:
    """The descriptor named by ``config.name`` ("fpfh" or "dgcnn")."""
    if config.name == "fpfh":
        from .fpfh import FPFHDescriptor
        return FPFHDescriptor(radius=config.fpfh_radius, normal_radius=config.normal_radius)
    if config.name == "dgcnn":
        from .dgcnn import DGCNNDescriptor
        return DGCNNDescriptor.from_config(config)
    raise ValueError(f"unknown descriptor {config.name!r}")
