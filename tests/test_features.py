"""The descriptor interface (pipeline.features.Descriptor) and FPFH's answers to it.

The pipeline's descriptor stage uses only what the Protocol declares; these tests check
that both descriptors implement every member, and what FPFH (local, rotation invariant,
no frame, no labels) answers. The DGCNN's answers are in tests/test_dgcnn.py."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import DescriptorConfig
from pipeline.features import Descriptor, get_descriptor
from pipeline.features.fpfh import FPFHDescriptor

MEMBERS = ("name", "context_radius", "yaw_views", "with_frame", "describe", "describe_with_structure",
           "points_run")


def _box_room(rng: np.random.Generator) -> np.ndarray:
    """A 2 m x 2 m floor at 5 cm with a 0.4 m box on it, jittered."""
    g = np.arange(0.0, 2.0, 0.05)
    floor = np.array([(x, y, 0.0) for x in g for y in g])
    b = np.arange(0.0, 0.4, 0.04)
    box = np.array([(0.8 + x, 0.8 + y, 0.4) for x in b for y in b]
                   + [(0.8, 0.8 + y, z) for y in b for z in b] + [(0.8 + x, 0.8, z) for x in b for z in b])
    pts = np.concatenate([floor, box])
    return pts + rng.normal(0, 0.002, pts.shape)


def test_the_protocol_declares_what_the_stage_uses():
    declared = {m for m in dir(Descriptor) if not m.startswith("_")} | set(Descriptor.__annotations__)
    assert declared == set(MEMBERS)


def test_fpfh_and_dgcnn_implement_every_member():
    torch = pytest.importorskip("torch")   # a dependency of the project (pyproject): present
    from pipeline.features.dgcnn import DGCNNDescriptor, DGCNNSemSeg
    torch.manual_seed(0)
    fpfh = get_descriptor(DescriptorConfig(name="fpfh"))
    dgcnn = DGCNNDescriptor(network=DGCNNSemSeg().eval(), device="cpu")
    for d in (fpfh, dgcnn):
        assert isinstance(d, Descriptor), type(d).__name__
        for m in MEMBERS:
            assert hasattr(d, m), (type(d).__name__, m)
    assert not isinstance(object(), Descriptor)   # the check can fail


def test_fpfh_answers():
    rng = np.random.default_rng(0)
    pts = _box_room(rng)
    d = FPFHDescriptor(radius=0.2, normal_radius=0.08)
    assert d.context_radius == pytest.approx(0.28)   # local: crops with this margin change nothing
    assert d.yaw_views == 1                           # rotation invariant: no turned copies
    assert d.with_frame(pts, pts[:10]) is d           # no scene frame to share
    full = d.describe(pts, None, None)
    where = np.zeros(len(pts), bool)
    where[::7] = True
    part = d.describe(pts, None, None, where=where)
    np.testing.assert_array_equal(part[where], full[where])   # the rows of where: as computed whole
    assert not part[~where].any() and full[~where].any()      # the others are not computed
    desc, structure = d.describe_with_structure(pts, None, None, where=where)
    np.testing.assert_array_equal(desc, part)
    assert structure is None                          # FPFH does not tell the floor from the box
    assert d.points_run(pts, where) == where.sum() and d.points_run(pts) == len(pts)
    assert full.shape == (len(pts), 33) and full.dtype == np.float32
