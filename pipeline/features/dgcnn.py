"""Learned per-point descriptors: DGCNN (Wang et al. 2019) trained for S3DIS semantic segmentation.

The paper (step 2, registration; ``docs/PIPELINE.md``) matches points with features from the encoder
of a DGCNN pretrained for semantic segmentation. This module holds

* :class:`DGCNNSemSeg`, the semantic-segmentation network written here in torch with the
  parameter names of the public S3DIS checkpoints (AnTao97/dgcnn.pytorch), so that such a
  state_dict loads with ``strict=True``;
* the input preparation used in its training: 1 m x 1 m blocks in x-y (here with overlap),
  at most 4096 points per block, 9 channels (x, y minus the block centre, z; r, g, b in
  [0, 1]; x, y, z divided by the room's maximum coordinates after shifting the room's
  minimum to 0);
* :class:`DGCNNDescriptor`, the :class:`~pipeline.features.Descriptor` that runs the
  network block by block and stitches an encoder layer back to every point.

Sparse blocks
-------------
The training data were resampled to exactly 4096 points per block, with replacement when
a block had fewer. On our scans (thinned to a few cm) almost every block is sparser than
that, and duplicated points would fill the k = 20 nearest neighbours with copies of the
centre point. So no block is ever padded with duplicates: a block is run on its real
points only (blocks of different sizes share a batch through a validity mask that keeps
padding out of every neighbourhood and out of the global max, so a block's output does
not depend on what it is batched with); a block with more than ``num_points`` points is
split into disjoint random subsets of at most ``num_points`` (every point is used); a
block with fewer than ``min_block_points`` points (default 100, the cut-off of the
training data preparation) is skipped, and points that lie in no processed block take
the output of their nearest processed point.

Speed
-----
The first neighbourhood is found with a k-d tree (scipy ``cKDTree``) on the normalised
xyz instead of dense distances; the later ones, in feature space, densely per block. The
first 1x1 convolution of each EdgeConv acts on [neighbour - centre, centre], which is
linear, so it is computed once per point and gathered (``W [a - b; b] = W1 a + (W2 - W1) b``)
instead of once per edge; likewise conv7's input part that is the block's global feature
is computed once per block. Both are exact rewrites (see :meth:`DGCNNSemSeg.forward_reference`
for the plain form, which the tests compare against).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn
from torch.nn import functional as F

from ..errors import InputError

#: S3DIS classes, in the order of the network's 13 outputs.
S3DIS_CLASSES = ("ceiling", "floor", "wall", "beam", "column", "window", "door", "table",
                 "chair", "sofa", "bookcase", "board", "clutter")

#: Classes of the building itself: points the network gives one of these never move, so the
#: pipeline leaves them out of the matching (``descriptor.dgcnn_skip_structure``).
STRUCTURE_CLASSES = ("ceiling", "floor", "wall", "beam", "column")

#: Encoder layers :class:`DGCNNDescriptor` can return, with their widths.
LAYERS = {"stages": 192, "conv7": 512, "conv8": 256}

WEIGHTS_ENV = "OCM_DGCNN_WEIGHTS"
_SLOPE = 0.2


# ---------------------------------------------------------------------------------------
# network
# ---------------------------------------------------------------------------------------

def _knn_dense(x: torch.Tensor, k: int) -> torch.Tensor:
    """(B, C, N) -> (B, N, k) indices of the k nearest points (self included), dense."""
    inner = -2 * torch.matmul(x.transpose(2, 1), x)
    xx = torch.sum(x ** 2, dim=1, keepdim=True)
    neg_dist = -xx - inner - xx.transpose(2, 1)
    return neg_dist.topk(k=k, dim=-1)[1]


def _graph_feature(x: torch.Tensor, k: int, idx: torch.Tensor) -> torch.Tensor:
    """(B, C, N) -> (B, 2C, N, k) edge features [neighbour - centre, centre]."""
    b, c, n = x.shape
    base = torch.arange(b, device=x.device).view(-1, 1, 1) * n
    flat = (idx + base).reshape(-1)
    xt = x.transpose(2, 1).contiguous()
    nbr = xt.reshape(b * n, c)[flat].view(b, n, k, c)
    ctr = xt.view(b, n, 1, c).expand(-1, -1, k, -1)
    return torch.cat((nbr - ctr, ctr), dim=3).permute(0, 3, 1, 2).contiguous()


class DGCNNSemSeg(nn.Module):
    """DGCNN for semantic segmentation on 9-channel S3DIS blocks (13 classes).

    Parameter names follow the public checkpoints: ``conv1`` .. ``conv8`` are
    (convolution, batch norm, LeakyReLU 0.2) sequences whose batch norms are also
    registered as ``bn1`` .. ``bn8``; ``conv9`` is the bias-free classifier.
    """

    def __init__(self, k: int = 20, emb_dims: int = 1024, num_classes: int = 13):
        super().__init__()
        self.k = k
        self.bn1 = nn.BatchNorm2d(64)
        self.bn2 = nn.BatchNorm2d(64)
        self.bn3 = nn.BatchNorm2d(64)
        self.bn4 = nn.BatchNorm2d(64)
        self.bn5 = nn.BatchNorm2d(64)
        self.bn6 = nn.BatchNorm1d(emb_dims)
        self.bn7 = nn.BatchNorm1d(512)
        self.bn8 = nn.BatchNorm1d(256)

        def edge(cin: int, cout: int, bn: nn.Module) -> nn.Sequential:
            return nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), bn, nn.LeakyReLU(_SLOPE))

        def point(cin: int, cout: int, bn: nn.Module) -> nn.Sequential:
            return nn.Sequential(nn.Conv1d(cin, cout, 1, bias=False), bn, nn.LeakyReLU(_SLOPE))

        self.conv1 = edge(18, 64, self.bn1)
        self.conv2 = edge(64, 64, self.bn2)
        self.conv3 = edge(128, 64, self.bn3)
        self.conv4 = edge(64, 64, self.bn4)
        self.conv5 = edge(128, 64, self.bn5)
        self.conv6 = point(192, emb_dims, self.bn6)
        self.conv7 = point(emb_dims + 192, 512, self.bn7)
        self.conv8 = point(512, 256, self.bn8)
        self.conv9 = nn.Conv1d(256, num_classes, 1, bias=False)

    # -- plain form, as the network was trained (used by the tests as the reference) --
    def forward_reference(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, 9, N) full blocks -> dict of channel-first layers (dense kNN everywhere)."""
        k = self.k
        n = x.shape[2]
        e = _graph_feature(x, k, _knn_dense(x[:, 6:9], k))
        x1 = self.conv2(self.conv1(e)).max(dim=-1)[0]
        e = _graph_feature(x1, k, _knn_dense(x1, k))
        x2 = self.conv4(self.conv3(e)).max(dim=-1)[0]
        e = _graph_feature(x2, k, _knn_dense(x2, k))
        x3 = self.conv5(e).max(dim=-1)[0]
        stages = torch.cat((x1, x2, x3), dim=1)
        g = self.conv6(stages).max(dim=-1, keepdim=True)[0].repeat(1, 1, n)
        c7 = self.conv7(torch.cat((g, stages), dim=1))
        c8 = self.conv8(c7)
        return {"stages": stages, "conv7": c7, "conv8": c8, "logits": self.conv9(c8)}

    # -- fast form used for inference ---------------------------------------------------
    @staticmethod
    def _affine(bn: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        return scale, bn.bias - bn.running_mean * scale

    def _edge_first(self, conv: nn.Sequential, x: torch.Tensor, idx: torch.Tensor,
                    reduce: bool = False) -> torch.Tensor:
        """First EdgeConv layer, computed per point then gathered: (B, N, C) -> (B, N, k, O).

        conv(W) of [nbr - ctr, ctr] = W1 nbr + (W2 - W1) ctr; the batch norm's scale is
        folded into both terms and its shift into the centre term. With ``reduce`` the
        max over the neighbours is returned, (B, N, O): LeakyReLU(. + ctr) is increasing,
        so it is applied after the max.
        """
        b, n, c = x.shape
        w = conv[0].weight[:, :, 0, 0]
        scale, shift = self._affine(conv[1])
        w_nbr = w[:, :c] * scale[:, None]
        w_ctr = (w[:, c:] - w[:, :c]) * scale[:, None]
        a = F.linear(x, w_nbr).reshape(b * n, -1)
        ctr = F.linear(x, w_ctr, shift)
        base = torch.arange(b, device=x.device).view(-1, 1, 1) * n
        out = a.index_select(0, (idx + base).reshape(-1)).view(b, n, idx.shape[2], -1)
        if reduce:
            return F.leaky_relu_(out.amax(dim=2).add_(ctr), _SLOPE)
        out.add_(ctr.unsqueeze(2))
        return F.leaky_relu_(out, _SLOPE)

    def _edge_second(self, conv: nn.Sequential, e: torch.Tensor) -> torch.Tensor:
        """Second EdgeConv layer and the max over neighbours: (B, N, k, C) -> (B, N, O).

        max_k LeakyReLU(W e_k + b) = LeakyReLU(max_k W e_k + b) (increasing), so the shift
        and activation act on N rows instead of N x k.
        """
        w = conv[0].weight.reshape(conv[0].weight.shape[0], -1)
        scale, shift = self._affine(conv[1])
        z = F.linear(e, w * scale[:, None]).amax(dim=2)
        return F.leaky_relu_(z.add_(shift), _SLOPE)

    def _pointwise(self, conv: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """1x1 convolution + eval batch norm (folded) + LeakyReLU on the last axis."""
        w = conv[0].weight.reshape(conv[0].weight.shape[0], -1)
        scale, shift = self._affine(conv[1])
        return F.leaky_relu_(F.linear(x, w * scale[:, None], shift), _SLOPE)

    @staticmethod
    def _knn_masked(x: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
        """(B, N, C) -> (B, N, k) nearest valid points in feature space (self included)."""
        # argmax_j of 2 x_i.x_j - |x_j|^2 = argmin_j |x_i - x_j|^2; padding columns get -inf
        col = (x * x).sum(-1).neg_().masked_fill_(~valid, float("-inf"))
        score = torch.baddbmm(col.unsqueeze(1), x, x.transpose(1, 2), alpha=2.0)
        return score.topk(k, dim=-1)[1]

    def forward_blocks(self, x: torch.Tensor, valid: torch.Tensor, idx0: torch.Tensor,
                       k: int | None = None, want: tuple[str, ...] = ("conv8",)) -> dict[str, torch.Tensor]:
        """Channel-last inference on padded blocks.

        x (B, N, 9), valid (B, N) bool, idx0 (B, N, k) neighbours of each point on the
        normalised xyz (valid points only; rows of padding may point anywhere valid).
        Returns the layers named in ``want`` ("stages", "conv7", "conv8", "logits"),
        each (B, N, D); rows of padding are meaningless.
        """
        k = k or self.k
        e = self._edge_first(self.conv1, x, idx0)
        x1 = self._edge_second(self.conv2, e)
        del e
        e = self._edge_first(self.conv3, x1, self._knn_masked(x1, valid, k))
        x2 = self._edge_second(self.conv4, e)
        del e
        x3 = self._edge_first(self.conv5, x2, self._knn_masked(x2, valid, k), reduce=True)
        stages = torch.cat((x1, x2, x3), dim=2)
        out = {"stages": stages}
        if not set(want) - {"stages"}:
            return out
        g = self._pointwise(self.conv6, stages)
        g = g.masked_fill_(~valid.unsqueeze(2), float("-inf")).amax(dim=1, keepdim=True)
        # conv7 on [global, stages]: the global part once per block
        scale, shift = self._affine(self.conv7[1])
        w7 = self.conv7[0].weight[:, :, 0] * scale[:, None]
        emb = g.shape[2]
        c7 = F.linear(stages, w7[:, emb:]).add_(F.linear(g, w7[:, :emb], shift))
        c7 = F.leaky_relu_(c7, _SLOPE)
        out["conv7"] = c7
        c8 = self._pointwise(self.conv8, c7)
        out["conv8"] = c8
        if "logits" in want:
            out["logits"] = c8 @ self.conv9.weight[:, :, 0].t()
        return out


def load_network(path: str | os.PathLike, device: str | torch.device = "cpu") -> DGCNNSemSeg:
    """The network with the state_dict at ``path`` (``module.`` prefixes stripped), strict, eval."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unreadable, not a state_dict, pickled code...
        raise InputError(f"DGCNN weights unreadable: {path}: {exc}", code="bad_weights") from exc
    if isinstance(state, dict) and "model_state_dict" in state:
        state = state["model_state_dict"]
    if not isinstance(state, dict):
        raise InputError(f"DGCNN weights are not a state_dict: {path}", code="bad_weights")
    state = {(key[len("module."):] if key.startswith("module.") else key): val for key, val in state.items()}
    net = DGCNNSemSeg()
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(f"DGCNN weights do not fit the S3DIS semantic-segmentation DGCNN: {path}: "
                         f"{str(exc).splitlines()[0]}", code="bad_weights") from exc
    return net.eval().to(device)


_CACHE: dict[tuple, DGCNNSemSeg] = {}


def _cached_network(path: str, device: torch.device) -> DGCNNSemSeg:
    p = Path(path).resolve()
    key = (str(p), p.stat().st_mtime_ns, str(device))
    if key not in _CACHE:
        _CACHE.clear()
        _CACHE[key] = load_network(p, device)
    return _CACHE[key]


# ---------------------------------------------------------------------------------------
# blocks
# ---------------------------------------------------------------------------------------

def _ranges(sorted_vals: np.ndarray, begins: np.ndarray, size: float) -> tuple[np.ndarray, np.ndarray]:
    lo = np.searchsorted(sorted_vals, begins, side="left")
    hi = np.searchsorted(sorted_vals, begins + size, side="right")
    return lo, hi


def make_blocks(xyz: np.ndarray, block_size: float = 1.0, stride: float = 0.5) -> list[np.ndarray]:
    """Indices of the points in each block of the x-y grid (room2blocks of the S3DIS tools).

    ``xyz`` has its minimum at 0. Blocks start at multiples of ``stride`` and hold the
    points with ``begin <= x, y <= begin + block_size``; empty blocks are left out.
    """
    limit = xyz.max(axis=0)
    nx = max(1, int(math.ceil((limit[0] - block_size) / stride)) + 1)
    ny = max(1, int(math.ceil((limit[1] - block_size) / stride)) + 1)
    order_x = np.argsort(xyz[:, 0], kind="stable")
    xs = xyz[order_x, 0]
    lo, hi = _ranges(xs, np.arange(nx) * stride, block_size)
    blocks = []
    for i in range(nx):
        col = order_x[lo[i]:hi[i]]
        if col.size == 0:
            continue
        order_y = np.argsort(xyz[col, 1], kind="stable")
        ys = xyz[col[order_y], 1]
        ylo, yhi = _ranges(ys, np.arange(ny) * stride, block_size)
        for j in range(ny):
            if yhi[j] > ylo[j]:
                blocks.append(np.sort(col[order_y[ylo[j]:yhi[j]]]))
    return blocks


# ---------------------------------------------------------------------------------------
# descriptor
# ---------------------------------------------------------------------------------------

def _unit_rows(feat: np.ndarray) -> np.ndarray:
    """``feat`` with every non-zero row scaled to unit L2 norm, in place."""
    norm = np.linalg.norm(feat, axis=1, keepdims=True)
    np.divide(feat, norm, out=feat, where=norm > 0)
    return feat


def _default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@dataclass
class DGCNNDescriptor:
    """Per-point features of the S3DIS semantic-segmentation DGCNN.

    Parameters
    ----------
    weights : str or None
        Path of the state_dict (``torch.load(..., weights_only=True)``).
    layer : str
        Which layer becomes the descriptor: "stages" (default; 192-d concatenation of the
        three EdgeConv outputs, the local part, before the block's global feature),
        "conv7" (512-d) or "conv8" (256-d, the last layer before the classifier).
        "stages" matched best on the 3RScan sub-scan pair (share of descriptor nearest
        neighbours within 10 cm, 4 cm voxels, shared room frame: static overlap 55.5% vs
        conv7 18.2%, conv8 4.7%, FPFH 3.3%; points of an object moved by 0.72 m / 40 deg,
        mean over 3 objects: 11.3% vs 6.2%, 1.5%, FPFH 0.7%), and it skips conv6 - conv9.
    block_size, stride : float
        Blocks of ``block_size`` x ``block_size`` m in x-y, every ``stride`` m (overlap).
    num_points : int
        At most this many points per network pass (4096 as in training); larger blocks
        are split into disjoint random subsets.
    min_block_points : int
        Blocks with fewer points are skipped (their points take the output of the nearest
        processed point).
    batch_points : int
        Padded points per batch (memory: about 40 kB per point at the widest layer).
    device : str
        "auto" (CUDA when available), "cpu" or "cuda".
    threads : int or None
        torch CPU threads during a call (restored after); None = the CPUs this process may use.
    seed : int
        Seed of the subset draw of large blocks (results are deterministic for a seed).
    room_min, room_max : 3-tuples or None
        The room frame: coordinates are shifted by ``room_min`` and divided by
        ``room_max - room_min`` (the normalised-xyz channels, and z). None = the scan's own
        bounding box, as in training. Descriptors of two scans are only comparable when
        both use the same frame (the normalised xyz enter every layer): use
        :meth:`with_frame` with both scans before describing them.
    network : DGCNNSemSeg or None
        A network to use instead of loading ``weights`` (tests: random weights).
    yaw_views : int
        How many turned copies of the rescan the pipeline describes (``describe`` itself always
        describes the points as given). The network is not rotation invariant: the S3DIS rooms
        it learnt from are axis-aligned, and an object turned by 40 degrees or more no longer
        matches itself. See :func:`pipeline.pipeline.yaw_turns`.
    skip_structure : bool
        :meth:`describe_with_structure` also labels the points (:meth:`describe_and_label`) and
        marks those labelled as building structure (:data:`STRUCTURE_CLASSES`): the pipeline
        leaves them out of the matching.
    """

    weights: str | None = None
    layer: str = "stages"
    block_size: float = 1.0
    stride: float = 0.5
    num_points: int = 4096
    min_block_points: int = 100
    k: int = 20
    batch_points: int = 16384
    device: str = "auto"
    threads: int | None = None
    seed: int = 0
    room_min: tuple[float, float, float] | None = None
    room_max: tuple[float, float, float] | None = None
    network: DGCNNSemSeg | None = field(default=None, repr=False, compare=False)
    yaw_views: int = 1
    skip_structure: bool = False
    name: str = "dgcnn"

    def __post_init__(self) -> None:
        if self.layer not in LAYERS:
            raise ValueError(f"unknown DGCNN layer {self.layer!r}; one of {sorted(LAYERS)}")
        if self.network is None:
            if not self.weights or not Path(self.weights).is_file():
                raise InputError(f"DGCNN weights not found: set {WEIGHTS_ENV} or descriptor.dgcnn_weights",
                                 code="missing_weights")

    @classmethod
    def from_config(cls, config) -> "DGCNNDescriptor":
        """From a :class:`~pipeline.config.DescriptorConfig`: weights = ``dgcnn_weights`` or $OCM_DGCNN_WEIGHTS."""
        path = getattr(config, "dgcnn_weights", None) or os.environ.get(WEIGHTS_ENV) or None
        if not path or not Path(path).is_file():
            raise InputError(f"DGCNN weights not found: set {WEIGHTS_ENV} or descriptor.dgcnn_weights",
                             code="missing_weights")
        kwargs = {}
        for attr, key in (("dgcnn_layer", "layer"), ("dgcnn_device", "device"), ("dgcnn_threads", "threads"),
                          ("dgcnn_yaw_views", "yaw_views"), ("dgcnn_skip_structure", "skip_structure")):
            val = getattr(config, attr, None)
            if val is not None:
                kwargs[key] = val
        return cls(weights=str(path), **kwargs)

    def with_frame(self, *scans: np.ndarray) -> "DGCNNDescriptor":
        """A copy whose room frame is the joint bounding box of ``scans`` ((N, 3) arrays).

        The pipeline describes the reference and the rescan separately; with a shared frame
        a static point gets (nearly) the same input channels in both, whatever part of the
        room each scan covers.
        """
        pts = [np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in scans]
        pts = [p for p in pts if len(p)]
        if not pts:
            return self
        lo = np.min([p.min(axis=0) for p in pts], axis=0)
        hi = np.max([p.max(axis=0) for p in pts], axis=0)
        return replace(self, room_min=tuple(map(float, lo)), room_max=tuple(map(float, hi)))

    @property
    def dim(self) -> int:
        return LAYERS[self.layer]

    @property
    def context_radius(self) -> None:
        """None: the network sees whole blocks in the room frame, so the whole scan is context
        (``describe(..., where=)`` runs only the blocks that hold the needed points)."""
        return None

    # -- public ---------------------------------------------------------------------------
    def describe(self, points: np.ndarray, colors: np.ndarray | None = None,
                 normals: np.ndarray | None = None, where: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) points (m, z up), colours in [0, 1] or None -> (N, D) float32, rows L2-normalised.

        Normals are not used (the network takes xyz and colour only). ``where`` ((N,) bool,
        optional): only these rows are needed; only the blocks that hold one of them are run
        (a row's value is the mean over the blocks that hold it, so the needed rows are the
        same as without ``where``), and the other rows are zero.
        """
        return _unit_rows(self._run(points, colors, (self.layer,), where)[self.layer])

    def points_run(self, points: np.ndarray, where: np.ndarray | None = None) -> int:
        """How many points :meth:`describe` (with ``where``) passes through the network (a point
        counts once per block that holds it): the measure of its work, for seconds per point."""
        xyz, _, _ = self._inputs(points, None)
        if len(xyz) == 0:
            return 0
        return int(sum(len(it) for it in self._work_items(xyz, None if where is None else np.asarray(where, bool))))

    def describe_and_label(self, points: np.ndarray, colors: np.ndarray | None = None,
                           normals: np.ndarray | None = None, where: np.ndarray | None = None
                           ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`describe` and :meth:`predict_labels` in one pass: ((N, D) float32, (N,) int64).

        With ``where``, the labels of the other rows are meaningless (0).
        """
        out = self._run(points, colors, (self.layer, "logits"), where)
        return _unit_rows(out[self.layer]), out["logits"].argmax(axis=1).astype(np.int64)

    def describe_with_structure(self, points: np.ndarray, colors: np.ndarray | None = None,
                                normals: np.ndarray | None = None, where: np.ndarray | None = None
                                ) -> tuple[np.ndarray, np.ndarray | None]:
        """:meth:`describe`, and with ``skip_structure`` the (N,) mask of the points labelled as
        building structure (:data:`STRUCTURE_CLASSES`, one pass: :meth:`describe_and_label`);
        without it None (and no labels are computed)."""
        if not self.skip_structure:
            return self.describe(points, colors, normals, where), None
        desc, labels = self.describe_and_label(points, colors, normals, where)
        return desc, np.isin(labels, self.structure_labels())

    @staticmethod
    def structure_labels() -> np.ndarray:
        """Indices of :data:`STRUCTURE_CLASSES` among the network's outputs."""
        return np.array([S3DIS_CLASSES.index(c) for c in STRUCTURE_CLASSES])

    def predict_labels(self, points: np.ndarray, colors: np.ndarray | None = None) -> np.ndarray:
        """(N,) S3DIS class per point (argmax of the logits averaged over blocks), see :data:`S3DIS_CLASSES`."""
        logits = self._run(points, colors, ("logits",))["logits"]
        return logits.argmax(axis=1).astype(np.int64)

    # -- internals -----------------------------------------------------------------------
    def _device(self) -> torch.device:
        if self.device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(self.device)

    def _net(self, device: torch.device) -> DGCNNSemSeg:
        if self.network is not None:
            return self.network.eval().to(device)
        return _cached_network(self.weights, device)

    def _inputs(self, points: np.ndarray, colors: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"points must be (N, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise InputError("points contain NaN or infinite coordinates")
        if len(pts) == 0:
            return pts.copy(), pts.copy(), np.zeros((0, 3), dtype=np.float32)
        lo = pts.min(axis=0) if self.room_min is None else np.asarray(self.room_min, dtype=np.float64)
        xyz = pts - lo                                    # the room's minimum at 0, as in S3DIS
        room_max = xyz.max(axis=0) if self.room_max is None else np.asarray(self.room_max, dtype=np.float64) - lo
        room_max = np.where(room_max > 1e-9, room_max, 1.0)
        if colors is None:
            rgb = np.full((len(pts), 3), 0.5, dtype=np.float32)
        else:
            rgb = np.asarray(colors, dtype=np.float32)
            if rgb.shape != pts.shape:
                raise InputError(f"colors must be (N, 3) like points, got {rgb.shape}")
            rgb = np.clip(np.nan_to_num(rgb, nan=0.5), 0.0, 1.0)
        return xyz, xyz / room_max, rgb

    def _work_items(self, xyz: np.ndarray, where: np.ndarray | None = None) -> list[np.ndarray]:
        """Index arrays the network runs on: the grid's blocks, large ones split into disjoint
        random subsets (seeded per block, so a block's subsets do not depend on which other
        blocks are run); with ``where``, only blocks that hold a needed point."""
        # the grid starts at the frame's origin (so two scans in one frame share blocks),
        # moved down by whole strides where points lie below it
        shift = np.floor(np.minimum(xyz.min(axis=0), 0.0) / self.stride) * self.stride
        blocks = make_blocks(xyz - shift, self.block_size, self.stride)
        kept = [(i, b) for i, b in enumerate(blocks) if b.size >= max(self.min_block_points, self.k)]
        if not kept:                                      # a tiny scan: one block of everything
            kept = [(0, np.arange(len(xyz)))]
        elif where is not None:   # (needed points only in sparse, skipped blocks: run them all)
            kept = [(i, b) for i, b in kept if where[b].any()] or kept
        items = []
        for i, b in kept:
            parts = int(math.ceil(b.size / self.num_points))
            if parts == 1:
                items.append(b)
            else:
                perm = b[np.random.default_rng((self.seed, i)).permutation(b.size)]
                items.extend(np.sort(p) for p in np.array_split(perm, parts))
        return items

    def _run(self, points: np.ndarray, colors: np.ndarray | None, layers: tuple[str, ...],
             where: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The named layers ("stages", "conv7", "conv8", "logits") averaged over blocks, per point
        (with ``where``: the rows it marks; the others are zero)."""
        widths = {name: (13 if name == "logits" else LAYERS[name]) for name in layers}
        xyz, nxyz, rgb = self._inputs(points, colors)
        n_all = len(xyz)
        if n_all == 0:
            return {name: np.zeros((0, w), dtype=np.float32) for name, w in widths.items()}
        device = self._device()
        net = self._net(device)
        if where is not None:
            where = np.asarray(where, dtype=bool).reshape(-1)
            if where.shape != (n_all,):
                raise ValueError(f"where must be ({n_all},) bool, got {where.shape}")
            if not where.any():
                return {name: np.zeros((n_all, w), dtype=np.float32) for name, w in widths.items()}
        items = self._work_items(xyz, where)
        # one sort by size keeps padding small; batches hold at most batch_points padded points
        items.sort(key=len)
        k_all = min(self.k, min(len(it) for it in items))

        prev_threads = torch.get_num_threads()
        torch.set_num_threads(self.threads or _default_threads())
        try:
            acc = {name: torch.zeros((n_all, w), dtype=torch.float32) for name, w in widths.items()}
            cnt = torch.zeros(n_all, dtype=torch.float32)
            start = 0
            while start < len(items):
                stop = start + 1
                while stop < len(items) and (stop - start + 1) * len(items[stop]) <= self.batch_points:
                    stop += 1
                batch = items[start:stop]
                n_max = len(batch[-1])
                x, valid, idx0 = self._pack(batch, n_max, xyz, nxyz, rgb, k_all)
                with torch.inference_mode():
                    out = net.forward_blocks(x.to(device), valid.to(device), idx0.to(device),
                                             k=k_all, want=layers)
                flat_idx = torch.from_numpy(np.concatenate(batch))
                keep = valid.reshape(-1).to(device)
                for name in layers:
                    rows = out[name].reshape(-1, widths[name])[keep].float().cpu()
                    acc[name].index_add_(0, flat_idx, rows)
                cnt.index_add_(0, flat_idx, torch.ones(len(flat_idx)))
                start = stop
        finally:
            torch.set_num_threads(prev_threads)

        counts = cnt.numpy()
        done = counts > 0
        fill = ~done if where is None else where & ~done  # needed points only in skipped blocks
        nearest = None
        if fill.any():
            _, nearest = cKDTree(xyz[done]).query(xyz[fill])
            nearest = np.flatnonzero(done)[nearest]
        result = {}
        for name in layers:
            res = acc[name].numpy()
            res[done] /= counts[done, None]
            if nearest is not None:
                res[fill] = res[nearest]
            if where is not None:
                res[~where] = 0.0
            result[name] = res
        return result

    def _pack(self, batch: list[np.ndarray], n_max: int, xyz: np.ndarray, nxyz: np.ndarray,
              rgb: np.ndarray, k: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Padded (B, n_max, 9) inputs, validity mask and first-stage neighbours (k-d tree)."""
        bsz = len(batch)
        x = np.zeros((bsz, n_max, 9), dtype=np.float32)
        valid = np.zeros((bsz, n_max), dtype=bool)
        idx0 = np.zeros((bsz, n_max, k), dtype=np.int64)
        half = self.block_size / 2.0
        for b, it in enumerate(batch):
            n = len(it)
            p = xyz[it]
            # as in training: x, y minus (the block's minimum + half a block), z as is
            x[b, :n, 0] = p[:, 0] - (p[:, 0].min() + half)
            x[b, :n, 1] = p[:, 1] - (p[:, 1].min() + half)
            x[b, :n, 2] = p[:, 2]
            x[b, :n, 3:6] = rgb[it]
            x[b, :n, 6:9] = nxyz[it]
            valid[b, :n] = True
            _, nb = cKDTree(nxyz[it]).query(nxyz[it], k=k)
            idx0[b, :n] = nb.reshape(n, k)
        return torch.from_numpy(x), torch.from_numpy(valid), torch.from_numpy(idx0)
