"""Per-point descriptors behind one explicit interface, :class:`Descriptor`.

The pipeline's descriptor stage (``_Run.descriptors`` in ``pipeline/pipeline.py``) uses
only what :class:`Descriptor` declares, and every descriptor implements all of it: FPFH
(``fpfh.py``) with the plain answers (no shared frame, local, rotation invariant, no
labels), the DGCNN (``dgcnn.py``) with its own (a room frame shared by both scans, the
whole scan as context, blocks run only where needed, turned copies of the rescan, points
labelled as building structure). Rows must be comparable across the two scans with the L2
distance. :func:`get_descriptor` builds the one a :class:`~pipeline.config.DescriptorConfig`
names.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from ..config import DescriptorConfig


@runtime_checkable
class Descriptor(Protocol):
    """Per-point descriptors of one scan pair, as the descriptor stage uses them.

    ``points`` are (N, 3) float64 m (z up), ``colors`` (N, 3) in [0, 1] or None,
    ``normals`` (N, 3) or None, ``where`` an (N,) bool mask of the rows the caller needs
    (None: all). Rows outside ``where`` may be anything (zero, or computed anyway).
    """

    name: str

    @property
    def context_radius(self) -> float | None:
        """A local descriptor's context (m): the stage may describe a crop that holds the points
        it needs and this margin (FPFH: nearly the same rows, see ``fpfh.py``). None: the whole
        scan is context."""
        ...

    @property
    def yaw_views(self) -> int:
        """How many copies of the rescan the stage describes, turned about the vertical by
        360 / n degrees each (:func:`pipeline.pipeline.yaw_turns`): 1 for a rotation-invariant
        descriptor."""
        ...

    def with_frame(self, *scans: np.ndarray) -> "Descriptor":
        """The descriptor to describe these scans ((N, 3) arrays: the reference, the rescan) with,
        so that their rows are comparable: one that normalises its input by the scene gives both
        the same frame; others return themselves."""
        ...

    def describe(self, points: np.ndarray, colors: np.ndarray | None, normals: np.ndarray | None,
                 where: np.ndarray | None = None) -> np.ndarray:
        """(N, D) float32 rows."""
        ...

    def describe_with_structure(self, points: np.ndarray, colors: np.ndarray | None,
                                normals: np.ndarray | None, where: np.ndarray | None = None
                                ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`describe` and an (N,) bool mask of the points that are building structure
        (floor, walls...: they never move, the stage leaves them out of the matching), or None
        when the descriptor does not tell."""
        ...

    def points_run(self, points: np.ndarray, where: np.ndarray | None = None) -> int:
        """The work :meth:`describe` does on these points (points processed), for seconds per point."""
        ...


def get_descriptor(config: DescriptorConfig) -> Descriptor:
    """The descriptor named by ``config.name`` ("fpfh" or "dgcnn")."""
    if config.name == "fpfh":
        from .fpfh import FPFHDescriptor
        return FPFHDescriptor(radius=config.fpfh_radius, normal_radius=config.normal_radius)
    if config.name == "dgcnn":
        from .dgcnn import DGCNNDescriptor
        return DGCNNDescriptor.from_config(config)
    raise ValueError(f"unknown descriptor {config.name!r}")
