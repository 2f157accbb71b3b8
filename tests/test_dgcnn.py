"""DGCNN descriptor: the network, its input preparation, and proof that the weights work.

The semantic checks run on real scans from ``../shared/data`` with the S3DIS weights from
``../shared/models``; they are skipped (naming the missing path) when those are absent.
Each check is also run with randomly initialised weights of the same architecture and
must then FAIL its threshold: that shows the checks can fail, i.e. that passing them is
evidence of the trained weights and not of the test setup.

The semantic checks use non-overlapping 1 m blocks (stride 1.0) to keep the file fast on
two CPU cores; the default overlapping tiling is exercised on synthetic data.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.config import DescriptorConfig
from pipeline.errors import InputError
from pipeline.features import get_descriptor
from pipeline.features.dgcnn import DGCNNDescriptor, DGCNNSemSeg, S3DIS_CLASSES, load_network

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
WEIGHTS = SHARED / "models" / "dgcnn_semseg_s3dis_area6.t7"
SUBSCAN = SHARED / "data" / "3rscan_sgaligner_subscans" / "scene_2_data.npy"
SCANNET = SHARED / "data" / "scannet_scene0000_00_mmdet3d" / "scene0000_00.bin"

WALL_MIN = 0.80     # share of NYU40-wall points predicted S3DIS wall
FLOOR_MIN = 0.80    # share of the lowest 8 cm predicted S3DIS floor
S3DIS_FLOOR, S3DIS_WALL = S3DIS_CLASSES.index("floor"), S3DIS_CLASSES.index("wall")


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"needs {path} (shared data/models are not part of the repository)")
    return path


def _random_network(seed: int = 0) -> DGCNNSemSeg:
    torch.manual_seed(seed)
    return DGCNNSemSeg().eval()


@pytest.fixture(scope="module")
def trained() -> DGCNNSemSeg:
    return load_network(_need(WEIGHTS))


@pytest.fixture(scope="module")
def wall_scan():
    data = np.load(_need(SUBSCAN))
    pts = np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)
    wall = data["NYU40"] == 1
    assert wall.sum() > 1000
    return pts, wall                    # colours are label colours: fed as grey (None)


@pytest.fixture(scope="module")
def floor_scan():
    raw = np.fromfile(_need(SCANNET), dtype=np.float32).reshape(-1, 6)
    pts, rgb = raw[:, :3].astype(np.float64), raw[:, 3:]
    assert rgb.min() >= 0 and 1.0 < rgb.max() <= 255.0, "ScanNet colours expected in 0..255"
    low = pts[:, 2] < pts[:, 2].min() + 0.08
    assert low.sum() > 1000
    return pts, rgb / 255.0, low


def _wall_share(net: DGCNNSemSeg, wall_scan) -> float:
    pts, wall = wall_scan
    labels = DGCNNDescriptor(network=net, stride=1.0).predict_labels(pts, None)
    return float(np.mean(labels[wall] == S3DIS_WALL))


def _floor_share(net: DGCNNSemSeg, floor_scan) -> float:
    pts, rgb, low = floor_scan
    labels = DGCNNDescriptor(network=net, stride=1.0).predict_labels(pts, rgb)
    return float(np.mean(labels[low] == S3DIS_FLOOR))


# --- proof that the weights work (and that the checks can fail) ----------------------------

@pytest.mark.shared_data
def test_trained_weights_find_walls_3rscan(trained, wall_scan):
    share = _wall_share(trained, wall_scan)
    assert share >= WALL_MIN, f"only {share:.1%} of wall points predicted wall"


@pytest.mark.shared_data
def test_trained_weights_find_floor_scannet(trained, floor_scan):
    share = _floor_share(trained, floor_scan)
    assert share >= FLOOR_MIN, f"only {share:.1%} of the lowest 8 cm predicted floor"


@pytest.mark.shared_data
def test_random_weights_fail_both_checks(wall_scan, floor_scan):
    net = _random_network(0)
    wall, floor = _wall_share(net, wall_scan), _floor_share(net, floor_scan)
    assert wall < WALL_MIN, f"random weights reach {wall:.1%} wall: the wall check cannot fail"
    assert floor < FLOOR_MIN, f"random weights reach {floor:.1%} floor: the floor check cannot fail"


# --- the network ---------------------------------------------------------------------------

@pytest.mark.shared_data
def test_state_dict_loads_strict(trained):
    state = torch.load(WEIGHTS, map_location="cpu", weights_only=True)
    assert len(state) == 89 and all(key.startswith("module.") for key in state)
    stripped = {key[len("module."):]: val for key, val in state.items()}
    net = DGCNNSemSeg()
    result = net.load_state_dict(stripped, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    assert torch.equal(trained.conv9.weight, stripped["conv9.weight"])
    assert not trained.training


def test_fast_forward_equals_reference_and_ignores_padding():
    net = _random_network(1).double()          # float64: no near-ties in the feature-space kNN
    # give the batch norms non-trivial statistics so that the folding is really tested
    gen = torch.Generator().manual_seed(2)
    for mod in net.modules():
        if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            mod.running_mean.copy_(torch.randn(mod.num_features, generator=gen, dtype=torch.float64) * 0.1)
            mod.running_var.copy_(torch.rand(mod.num_features, generator=gen, dtype=torch.float64) + 0.5)
            mod.weight.data.copy_(torch.rand(mod.num_features, generator=gen, dtype=torch.float64) + 0.5)
            mod.bias.data.copy_(torch.randn(mod.num_features, generator=gen, dtype=torch.float64) * 0.1)
    x = torch.rand(2, 9, 200, generator=gen, dtype=torch.float64)
    with torch.inference_mode():
        ref = net.forward_reference(x)
        ref_small = net.forward_reference(x[1:, :, :150])
        xt = x.transpose(1, 2).contiguous()
        valid = torch.ones(2, 200, dtype=torch.bool)
        valid[1, 150:] = False                        # second block: 150 real points + padding
        idx0 = net._knn_masked(xt[:, :, 6:9], valid, 20)
        fast = net.forward_blocks(xt, valid, idx0, want=("stages", "conv7", "conv8", "logits"))
    for name in ("stages", "conv7", "conv8", "logits"):
        torch.testing.assert_close(fast[name][0], ref[name][0].T, atol=1e-9, rtol=1e-9)
        torch.testing.assert_close(fast[name][1, :150], ref_small[name][0].T, atol=1e-9, rtol=1e-9)


# --- configuration -------------------------------------------------------------------------

def test_missing_weights_is_input_error(monkeypatch, tmp_path):
    monkeypatch.delenv("OCM_DGCNN_WEIGHTS", raising=False)
    for cfg in (DescriptorConfig(name="dgcnn"),
                DescriptorConfig(name="dgcnn", dgcnn_weights=str(tmp_path / "nope.t7"))):
        with pytest.raises(InputError) as err:
            get_descriptor(cfg)
        assert err.value.code == "missing_weights"
        assert "OCM_DGCNN_WEIGHTS" in str(err.value)
    monkeypatch.setenv("OCM_DGCNN_WEIGHTS", str(tmp_path / "nope.t7"))
    with pytest.raises(InputError) as err:
        DGCNNDescriptor.from_config(DescriptorConfig(name="dgcnn"))
    assert err.value.code == "missing_weights"


def test_unloadable_weights_is_input_error(tmp_path):
    bad = tmp_path / "bad.t7"
    torch.save({"module.conv1.0.weight": torch.zeros(3)}, bad)
    desc = DGCNNDescriptor(weights=str(bad))
    with pytest.raises(InputError) as err:
        desc.describe(np.random.default_rng(0).random((200, 3)), None, None)
    assert err.value.code == "bad_weights"


@pytest.mark.shared_data
def test_weights_from_config_and_environment(monkeypatch):
    _need(WEIGHTS)
    monkeypatch.delenv("OCM_DGCNN_WEIGHTS", raising=False)
    desc = get_descriptor(DescriptorConfig(name="dgcnn", dgcnn_weights=str(WEIGHTS)))
    assert isinstance(desc, DGCNNDescriptor) and desc.name == "dgcnn"
    monkeypatch.setenv("OCM_DGCNN_WEIGHTS", str(WEIGHTS))
    assert DGCNNDescriptor.from_config(DescriptorConfig(name="dgcnn")).weights == str(WEIGHTS)


# --- descriptors ---------------------------------------------------------------------------

def _synthetic_room(rng: np.random.Generator) -> np.ndarray:
    """A 3 m x 2.5 m room at 8 cm spacing: floor, two walls, a box; plus 5 stray points."""
    g = np.arange(0.0, 3.0, 0.08)
    h = np.arange(0.0, 2.5, 0.08)
    floor = np.array([(x, y, 0.0) for x in g for y in h])
    wall_a = np.array([(x, 0.0, z) for x in g for z in h])
    wall_b = np.array([(0.0, y, z) for y in h for z in h])
    box = np.array([(1.5 + x, 1.2 + y, 0.5) for x in np.arange(0, 0.5, 0.05) for y in np.arange(0, 0.5, 0.05)])
    stray = np.array([[6.0, 6.0, 1.0 + 0.01 * i] for i in range(5)])   # a block far below min_block_points
    pts = np.concatenate([floor, wall_a, wall_b, box, stray]) + rng.normal(0, 0.003, (1, 3))
    return pts + np.array([10.0, -4.0, 1.3])                          # arbitrary world offset


@pytest.mark.parametrize("layer,dim", [("conv8", 256), ("stages", 192), ("conv7", 512)])
def test_descriptor_shape_norm_determinism(layer, dim):
    rng = np.random.default_rng(0)
    pts = _synthetic_room(rng)
    colors = rng.random(pts.shape)
    desc = DGCNNDescriptor(network=_random_network(3), layer=layer, device="cpu", threads=2)
    assert desc.dim == dim
    before = torch.get_num_threads()
    f = desc.describe(pts, colors, None)
    assert torch.get_num_threads() == before          # the thread count is restored
    assert f.shape == (len(pts), dim) and f.dtype == np.float32
    assert np.isfinite(f).all()
    np.testing.assert_allclose(np.linalg.norm(f, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(f, desc.describe(pts, colors, None))
    # the stray points lie in no processed block: they take their nearest processed point's row
    far = pts[:, 0] > 14.0
    assert far.sum() == 5
    near = np.flatnonzero(~far)
    nearest = near[np.argmin(np.linalg.norm(pts[near][None] - pts[far][:, None], axis=2), axis=1)]
    np.testing.assert_array_equal(f[far], f[nearest])


def test_descriptor_edge_cases():
    desc = DGCNNDescriptor(network=_random_network(4), device="cpu")
    assert desc.layer == "stages" and desc.dim == 192
    assert desc.describe(np.zeros((0, 3)), None, None).shape == (0, 192)
    tiny = np.random.default_rng(1).random((12, 3))         # fewer points than k
    f = desc.describe(tiny, None, None)
    assert f.shape == (12, 192) and np.isfinite(f).all()
    labels = desc.predict_labels(tiny, None)
    assert labels.shape == (12,) and labels.min() >= 0 and labels.max() < 13
    with pytest.raises(InputError):
        desc.describe(np.full((30, 3), np.nan), None, None)
    with pytest.raises(ValueError):
        DGCNNDescriptor(network=_random_network(4), layer="conv9")


def test_shared_room_frame():
    rng = np.random.default_rng(2)
    room = _synthetic_room(rng)
    part = room[room[:, 0] < room[:, 0].min() + 1.2]          # a rescan covering a strip only
    desc = DGCNNDescriptor(network=_random_network(5), device="cpu")
    framed = desc.with_frame(room, part)
    np.testing.assert_allclose(framed.room_min, room.min(axis=0))
    np.testing.assert_allclose(framed.room_max, room.max(axis=0))
    # with the shared frame the part's points get the network inputs the full scan gives them
    _, n_full, _ = framed._inputs(room, None)
    _, n_part, _ = framed._inputs(part, None)
    np.testing.assert_allclose(n_part, n_full[room[:, 0] < room[:, 0].min() + 1.2])
    _, n_own, _ = desc._inputs(part, None)
    assert not np.allclose(n_own, n_part)                      # its own box differs
    f = framed.describe(part, None, None)
    assert f.shape == (len(part), 192) and np.isfinite(f).all()


def test_where_runs_only_the_needed_blocks_and_keeps_their_rows():
    rng = np.random.default_rng(6)
    pts = _synthetic_room(rng)
    colors = rng.random(pts.shape)
    desc = DGCNNDescriptor(network=_random_network(7), device="cpu", threads=2, stride=0.5)
    full = desc.describe(pts, colors, None)
    where = np.linalg.norm(pts[:, :2] - pts[:, :2].min(axis=0) - [0.3, 0.3], axis=1) < 0.3   # a corner
    assert 20 < where.sum() < len(pts) // 4
    part = desc.describe(pts, colors, None, where=where)
    # the needed rows are the ones a full run gives (each is a mean over the blocks holding it)
    np.testing.assert_allclose(part[where], full[where], atol=1e-5)
    assert not part[~where].any()                               # the rest are zero
    assert desc.points_run(pts, where) < desc.points_run(pts) / 3   # and far fewer points ran
    assert desc.points_run(pts) >= len(pts) - 5                  # every point but the strays, at least once
    with pytest.raises(ValueError):
        desc.describe(pts, colors, None, where=where[:-1])
    assert not desc.describe(pts, colors, None, where=np.zeros(len(pts), bool)).any()


def test_describe_and_label_is_describe_plus_predict_labels():
    rng = np.random.default_rng(11)
    pts = _synthetic_room(rng)
    desc = DGCNNDescriptor(network=_random_network(12), device="cpu", threads=2)
    feat, labels = desc.describe_and_label(pts, None, None)
    np.testing.assert_allclose(feat, desc.describe(pts, None, None), atol=1e-5)
    np.testing.assert_array_equal(labels, desc.predict_labels(pts, None))
    assert [S3DIS_CLASSES[i] for i in desc.structure_labels()] == ["ceiling", "floor", "wall", "beam", "column"]


@pytest.mark.shared_data
@pytest.mark.slow
def test_pipeline_leaves_structure_out_of_the_matching(tmp_path):
    # on a generated room the trained network labels the floor and the walls as such: with
    # skip_structure they do not enter the matching, without it they make up much of it
    from pipeline.pipeline import _Progress, _Run, _as_config
    from pipeline.evaluation.synth import SynthConfig, make_pair, write_pair
    _need(WEIGHTS)
    write_pair(make_pair(0, SynthConfig()), tmp_path)
    shares = {}
    for skip in (False, True):
        cfg = _as_config({"descriptor": {"name": "dgcnn", "dgcnn_weights": str(WEIGHTS), "dgcnn_yaw_views": 1,
                                         "dgcnn_skip_structure": skip}})
        run = _Run(tmp_path / "reference.ply", tmp_path / "rescan.ply", tmp_path / "poses.json", cfg,
                   _Progress(None), None)
        sides = run.descriptors()
        low = [np.mean(s.points[:, 2] < run.ref.points[:, 2].min() + 0.03) for s in sides]
        shares[skip] = (low, [len(s.points) for s in sides])
    (low_all, n_all), (low_skip, n_skip) = shares[False], shares[True]
    assert min(low_all) > 0.15, low_all           # the floor around the changes is matched ...
    assert max(low_skip) < 0.03, low_skip         # ... unless the network says it is floor
    assert all(0 < b < a for a, b in zip(n_all, n_skip))


def test_describe_with_structure_marks_structure_only_when_asked():
    """The DGCNN's answers to the descriptor interface (pipeline.features.Descriptor): the
    whole scan is context, and the building-structure mask comes with skip_structure only."""
    rng = np.random.default_rng(13)
    pts = _synthetic_room(rng)
    net = _random_network(14)
    plain = DGCNNDescriptor(network=net, device="cpu", threads=2)
    assert plain.context_radius is None
    feat, structure = plain.describe_with_structure(pts, None, None)
    assert structure is None
    np.testing.assert_allclose(feat, plain.describe(pts, None, None), atol=1e-5)
    skip = DGCNNDescriptor(network=net, device="cpu", threads=2, skip_structure=True)
    feat, structure = skip.describe_with_structure(pts, None, None)
    _, labels = skip.describe_and_label(pts, None, None)
    np.testing.assert_array_equal(structure, np.isin(labels, skip.structure_labels()))
    np.testing.assert_allclose(feat, plain.describe(pts, None, None), atol=1e-5)
