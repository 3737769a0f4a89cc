"""PointNet++ point operations (sampling, grouping, interpolation) for a CPU-first VoteNet.

Semantics follow the CUDA ops of facebookresearch/votenet (``pointnet2/_ext_src``), with the
documented differences below. Every op takes and returns torch tensors with the batch first.

* CPU tensors run numba kernels over numpy views: spatially bucketed furthest point sampling
  and uniform-grid ball query / 3-NN. All of them are exact: they return the same indices as a
  brute-force scan, bit for bit, including the tie-breaking.
* Other devices (CUDA) run the batched pure-torch ``*_naive`` functions, which return the same
  results as the CPU kernels for the same input (the tests check this on CPU tensors).
* Coordinates are cast to float32, as the reference kernels only take float, and squared
  distances are computed like theirs: ``(a-b)^2`` summed over x, y, z in that order.
* Index outputs are int64 and carry no gradient; ``group_points``, ``gather_points`` and
  ``three_interpolate`` are plain torch indexing, hence differentiable w.r.t. their features
  (and weights).
* The numba kernels read the coordinates without bounds checks, so the CPU path rejects
  non-finite coordinates with ``ValueError``; on other devices they give unspecified indices.
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import njit, prange

__all__ = [
    "ball_query",
    "ball_query_naive",
    "furthest_point_sample",
    "furthest_point_sample_naive",
    "gather_points",
    "group_points",
    "interpolate_features",
    "numba_threads",
    "region_select",
    "region_select_naive",
    "three_interpolate",
    "three_nn",
    "three_nn_naive",
]

_JIT = {"cache": True, "fastmath": False, "nogil": True, "error_model": "numpy"}
# FPS buckets: 32 consecutive points in grid-cell order (one cell per ~16 points), 16 buckets
# per group; tuned on 40k-point clouds.
_FPS_BUCKET = 32
_FPS_GROUP = 16
_FPS_CELLS_PER_POINT = 1.0 / 16.0
# Ball queries run in blocks of this many, sharing scratch space.
_QUERY_BLOCK = 64
# 3-NN grids: one cell per two known points (tuned on 40k clouds: coarser is as fast on
# surfaces and faster in dense volumes).
_NN_CELLS_PER_POINT = 0.5
# Skips must hold despite float rounding of the distances (relative error < 1e-6) and of the
# cell boundaries, so every pruning test below is loosened by these margins.
_REL_MARGIN = 1e-5
_CELL_EPS = 1e-6
# Elements per (chunk, N) distance matrix in the pure-torch path.
_TORCH_CHUNK_ELEMS = 1 << 24
_NO_INDEX = np.int64(1) << 62


def numba_threads() -> int:
    """Number of threads the numba kernels run with (numba's threading layer, not torch's)."""
    return numba.get_num_threads()


# --------------------------------------------------------------------------------------------
# numba helpers. They use scalar loops: numba compiles array expressions (slice reductions,
# row assignment, np.full) many times slower, and first-call compile time matters here.
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def _bounds(pts: np.ndarray) -> np.ndarray:
    """Bounding box [x0, x1, y0, y1, z0, z1] (float64) of points (n >= 1, 3)."""
    box = np.empty(6)
    for a in range(3):
        box[2 * a] = box[2 * a + 1] = pts[0, a]
    for k in range(1, pts.shape[0]):
        for a in range(3):
            box[2 * a] = min(box[2 * a], pts[k, a])
            box[2 * a + 1] = max(box[2 * a + 1], pts[k, a])
    return box


@njit(**_JIT)
def _box_gap2(box: np.ndarray, px: float, py: float, pz: float) -> float:
    """Squared distance from a point to the box [x0, x1, y0, y1, z0, z1] (0 inside)."""
    g = max(box[0] - px, px - box[1], 0.0)
    d = g * g
    g = max(box[2] - py, py - box[3], 0.0)
    d += g * g
    g = max(box[4] - pz, pz - box[5], 0.0)
    return d + g * g


@njit(**_JIT)
def _grid_shape(pts: np.ndarray, cell: float, max_cells: float, geom: np.ndarray) -> int:
    """Fit a uniform grid to points (n, 3): cells of at least ``cell``, at most ``max_cells``.

    Writes ``geom = [x0, y0, z0, size, nx, ny, nz]`` and returns nx * ny * nz.
    """
    box = _bounds(pts)
    ext = np.empty(3)
    for a in range(3):
        geom[a] = box[2 * a]
        ext[a] = box[2 * a + 1] - box[2 * a]
    size = max(cell, 1e-3 * max(ext[0], ext[1], ext[2]), 1e-30)
    while True:
        ncells = 1.0
        for a in range(3):
            ncells *= np.floor(ext[a] / size) + 1.0
        if ncells <= max_cells:
            break
        size *= 1.2599  # 2 ** (1/3): roughly halves the cell count per step
    geom[3] = size
    for a in range(3):
        geom[4 + a] = np.floor(ext[a] / size) + 1.0
    return np.int64(ncells)


@njit(**_JIT)
def _cell_range(v: float, origin: float, size: float, dim: int, reach: int) -> tuple[int, int]:
    """Cells [lo, hi] along one axis within ``reach`` cells of coordinate ``v`` (may be empty)."""
    f = min(max((v - origin) / size, -reach - 1.0), dim + reach + 1.0)
    c = np.int64(np.floor(f))
    return max(c - reach, 0), min(c + reach, dim - 1)


@njit(**_JIT)
def _grid_fill(
    pts: np.ndarray, geom: np.ndarray, starts: np.ndarray, order: np.ndarray, spts: np.ndarray
) -> None:
    """Counting-sort points (n, 3) into the grid ``geom``.

    ``starts`` (ncells + 1,) gets cell offsets, ``order`` (n,) the point indices by cell, in
    ascending index order within a cell, and ``spts`` (n, 3) the points in that order.
    """
    n = pts.shape[0]
    size = geom[3]
    ny = np.int64(geom[5])
    nz = np.int64(geom[6])
    keys = np.empty(n, np.int64)
    for k in range(n):
        key = 0
        for a, dim in ((0, np.int64(geom[4])), (1, ny), (2, nz)):
            c = min(max(np.int64(np.floor((pts[k, a] - geom[a]) / size)), 0), dim - 1)
            key = key * dim + c
        keys[k] = key
    ncells = starts.shape[0] - 1
    for c in range(ncells + 1):
        starts[c] = 0
    for k in range(n):
        starts[keys[k] + 1] += 1
    for c in range(ncells):
        starts[c + 1] += starts[c]
    fill = np.empty(ncells, np.int64)
    for c in range(ncells):
        fill[c] = starts[c]
    for k in range(n):
        pos = fill[keys[k]]
        fill[keys[k]] += 1
        order[pos] = k
        for a in range(3):
            spts[pos, a] = pts[k, a]


@njit(**_JIT)
def _build_grids(
    pts: np.ndarray, cell: float, cells_per_point: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One grid per batch of points (B, N, 3), concatenated.

    Returns geom (B, 7), cell offsets (B + 1,) into starts, starts, order (B, N), spts (B, N, 3).
    """
    nb, n = pts.shape[0], pts.shape[1]
    geom = np.empty((nb, 7))
    offsets = np.zeros(nb + 1, np.int64)
    max_cells = max(cells_per_point * n, 64.0)
    for b in range(nb):
        offsets[b + 1] = offsets[b] + _grid_shape(pts[b], cell, max_cells, geom[b]) + 1
    starts = np.empty(offsets[nb], np.int64)
    order = np.empty((nb, n), np.int64)
    spts = np.empty_like(pts)
    for b in range(nb):
        _grid_fill(pts[b], geom[b], starts[offsets[b] : offsets[b + 1]], order[b], spts[b])
    return geom, offsets, starts, order, spts


# --------------------------------------------------------------------------------------------
# furthest point sampling
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def _fps_one(pts: np.ndarray, out: np.ndarray) -> None:
    """Furthest point sampling of points (n, 3) into ``out`` (npoint,), starting at index 0.

    Points are sorted by grid cell and cut into buckets with bounding boxes, buckets into
    groups. A bucket is rescanned only when the new sample is closer to its box than its largest
    current distance (otherwise no distance in it can shrink), so results equal the brute-force
    O(n * npoint) scan.
    """
    n = pts.shape[0]
    npoint = out.shape[0]
    geom = np.empty(7)
    ncells = _grid_shape(pts, 0.0, max(_FPS_CELLS_PER_POINT * n, 1.0), geom)
    order = np.empty(n, np.int64)
    sp = np.empty_like(pts)
    _grid_fill(pts, geom, np.empty(ncells + 1, np.int64), order, sp)
    nbk = (n + _FPS_BUCKET - 1) // _FPS_BUCKET
    ngr = (nbk + _FPS_GROUP - 1) // _FPS_GROUP
    # Sorting each bucket by index makes "first maximum" mean "lowest index" inside a bucket.
    for b in range(nbk):
        lo, hi = b * _FPS_BUCKET, min(n, (b + 1) * _FPS_BUCKET)
        for i in range(lo + 1, hi):
            v = order[i]
            j = i - 1
            while j >= lo and order[j] > v:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = v
    for k in range(n):
        for a in range(3):
            sp[k, a] = pts[order[k], a]
    bbox = np.empty((nbk, 6))
    gbox = np.empty((ngr, 6))
    for b in range(nbk):
        for a in range(3):
            bbox[b, 2 * a] = np.inf
            bbox[b, 2 * a + 1] = -np.inf
    for g in range(ngr):
        for a in range(3):
            gbox[g, 2 * a] = np.inf
            gbox[g, 2 * a + 1] = -np.inf
    for k in range(n):
        b = k // _FPS_BUCKET
        g = b // _FPS_GROUP
        for a in range(3):
            bbox[b, 2 * a] = min(bbox[b, 2 * a], sp[k, a])
            bbox[b, 2 * a + 1] = max(bbox[b, 2 * a + 1], sp[k, a])
            gbox[g, 2 * a] = min(gbox[g, 2 * a], sp[k, a])
            gbox[g, 2 * a + 1] = max(gbox[g, 2 * a + 1], sp[k, a])

    temp = np.empty(n, pts.dtype)
    for k in range(n):
        temp[k] = np.inf
    bmax = np.empty(nbk)
    gmax = np.empty(ngr)
    for b in range(nbk):
        bmax[b] = np.inf
    for g in range(ngr):
        gmax[g] = np.inf
    barg = np.zeros(nbk, np.int64)
    garg = np.zeros(ngr, np.int64)
    keep = 1.0 - _REL_MARGIN
    old = 0
    out[0] = 0
    for j in range(1, npoint):
        x1, y1, z1 = pts[old, 0], pts[old, 1], pts[old, 2]
        best, besti = -1.0, 0
        for g in range(ngr):
            if _box_gap2(gbox[g], x1, y1, z1) * keep < gmax[g]:
                gbest, gbesti = -1.0, 0
                for b in range(g * _FPS_GROUP, min(nbk, (g + 1) * _FPS_GROUP)):
                    if _box_gap2(bbox[b], x1, y1, z1) * keep < bmax[b]:
                        lo, hi = b * _FPS_BUCKET, min(n, (b + 1) * _FPS_BUCKET)
                        for k in range(lo, hi):
                            dx = sp[k, 0] - x1
                            dy = sp[k, 1] - y1
                            dz = sp[k, 2] - z1
                            temp[k] = min(temp[k], dx * dx + dy * dy + dz * dz)
                        bk = lo
                        for k in range(lo + 1, hi):
                            if temp[k] > temp[bk]:
                                bk = k
                        bmax[b] = temp[bk]
                        barg[b] = order[bk]
                    if bmax[b] > gbest or (bmax[b] == gbest and barg[b] < gbesti):
                        gbest, gbesti = bmax[b], barg[b]
                gmax[g] = gbest
                garg[g] = gbesti
            if gmax[g] > best or (gmax[g] == best and garg[g] < besti):
                best, besti = gmax[g], garg[g]
        old = besti
        out[j] = old


@njit(parallel=True, **_JIT)
def _fps_kernel(pts: np.ndarray, out: np.ndarray) -> None:
    """FPS of each batch of points (B, N, 3) into ``out`` (B, npoint), one thread per batch."""
    for b in prange(pts.shape[0]):
        _fps_one(pts[b], out[b])


# --------------------------------------------------------------------------------------------
# ball query
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def _axis_gap(v: float, origin: float, size: float, cell: int) -> float:
    """Distance along one axis from v to grid cell ``cell``, the cell grown by _CELL_EPS."""
    lo = origin + (cell - _CELL_EPS) * size
    hi = origin + (cell + 1 + _CELL_EPS) * size
    return max(lo - v, v - hi, 0.0)


@njit(**_JIT)
def _ball_query_one(
    q: np.ndarray,
    r2: float,
    geom: np.ndarray,
    starts: np.ndarray,
    order: np.ndarray,
    spts: np.ndarray,
    heads: np.ndarray,
    ends: np.ndarray,
    out: np.ndarray,
) -> None:
    """First ``len(out)`` points (by index) with squared distance < r2 from query q (3,).

    Grid cells are at least 1.01 radius wide, so hits lie in the 3x3x3 cells around q. Each
    cell lists its points by ascending index; merging the lists visits candidates in index
    order, which stops the scan after the first nsample hits exactly like the reference loop.
    ``heads`` and ``ends`` (27,) are scratch space.
    """
    nsample = out.shape[0]
    size = geom[3]
    ny, nz = np.int64(geom[5]), np.int64(geom[6])
    x0, x1 = _cell_range(q[0], geom[0], size, np.int64(geom[4]), 1)
    y0, y1 = _cell_range(q[1], geom[1], size, ny, 1)
    z0, z1 = _cell_range(q[2], geom[2], size, nz, 1)
    limit = np.float64(r2) * (1.0 + _REL_MARGIN)
    ncand = 0
    for ix in range(x0, x1 + 1):
        gx = _axis_gap(q[0], geom[0], size, ix) ** 2
        for iy in range(y0, y1 + 1):
            gxy = gx + _axis_gap(q[1], geom[1], size, iy) ** 2
            for iz in range(z0, z1 + 1):
                c = (ix * ny + iy) * nz + iz
                if starts[c] == starts[c + 1]:
                    continue
                if gxy + _axis_gap(q[2], geom[2], size, iz) ** 2 < limit:
                    heads[ncand] = starts[c]
                    ends[ncand] = starts[c + 1]
                    ncand += 1
    cnt = 0
    while cnt < nsample and ncand > 0:
        best = 0
        for c in range(1, ncand):
            if order[heads[c]] < order[heads[best]]:
                best = c
        pos = heads[best]
        heads[best] += 1
        if heads[best] == ends[best]:
            ncand -= 1
            heads[best] = heads[ncand]
            ends[best] = ends[ncand]
        dx = q[0] - spts[pos, 0]
        dy = q[1] - spts[pos, 1]
        dz = q[2] - spts[pos, 2]
        if dx * dx + dy * dy + dz * dz < r2:
            if cnt == 0:
                for j in range(nsample):
                    out[j] = order[pos]
            out[cnt] = order[pos]
            cnt += 1


@njit(parallel=True, **_JIT)
def _ball_query_kernel(xyz: np.ndarray, new_xyz: np.ndarray, r2: float, out: np.ndarray) -> None:
    """Ball query of queries (B, M, 3) in points (B, N, 3) into zeroed ``out`` (B, M, K)."""
    geom, offsets, starts, order, spts = _build_grids(xyz, np.sqrt(np.float64(r2)) * 1.01, 4.0)
    nb, m = new_xyz.shape[0], new_xyz.shape[1]
    nblk = (m + _QUERY_BLOCK - 1) // _QUERY_BLOCK
    for t in prange(nb * nblk):
        b, blk = t // nblk, t % nblk
        heads = np.empty(27, np.int64)
        ends = np.empty(27, np.int64)
        for i in range(blk * _QUERY_BLOCK, min(m, (blk + 1) * _QUERY_BLOCK)):
            _ball_query_one(
                new_xyz[b, i],
                r2,
                geom[b],
                starts[offsets[b] : offsets[b + 1]],
                order[b],
                spts[b],
                heads,
                ends,
                out[b, i],
            )


# --------------------------------------------------------------------------------------------
# three nearest neighbours
# --------------------------------------------------------------------------------------------


@njit(**_JIT)
def _three_nn_one(
    q: np.ndarray,
    geom: np.ndarray,
    starts: np.ndarray,
    order: np.ndarray,
    spts: np.ndarray,
    dist: np.ndarray,
    idx: np.ndarray,
) -> None:
    """The 3 nearest points to q (3,), ordered by (squared distance, index), like the reference.

    Cells are visited in rings of growing Chebyshev radius around q's cell until no unvisited
    cell can hold a point at a distance <= the third best one.
    """
    size = geom[3]
    nx, ny, nz = np.int64(geom[4]), np.int64(geom[5]), np.int64(geom[6])
    cx, _ = _cell_range(q[0], geom[0], size, nx, 0)
    cy, _ = _cell_range(q[1], geom[1], size, ny, 0)
    cz, _ = _cell_range(q[2], geom[2], size, nz, 0)
    # Queries outside the grid start from the nearest border cell.
    cx, cy, cz = min(cx, nx - 1), min(cy, ny - 1), min(cz, nz - 1)
    d1 = d2 = d3 = np.inf
    i1 = i2 = i3 = _NO_INDEX
    keep = 1.0 - _REL_MARGIN
    ring = 0
    while True:
        x0, x1 = max(cx - ring, 0), min(cx + ring, nx - 1)
        y0, y1 = max(cy - ring, 0), min(cy + ring, ny - 1)
        z0, z1 = max(cz - ring, 0), min(cz + ring, nz - 1)
        for ix in range(x0, x1 + 1):
            gx = _axis_gap(q[0], geom[0], size, ix) ** 2
            for iy in range(y0, y1 + 1):
                gxy = gx + _axis_gap(q[1], geom[1], size, iy) ** 2
                # Off the ring's faces in x and y, only its two z caps are new cells.
                on_ring = abs(ix - cx) == ring or abs(iy - cy) == ring
                for iz in range(cz - ring, cz + ring + 1, 1 if on_ring else 2 * ring):
                    if iz < z0 or iz > z1:
                        continue
                    c = (ix * ny + iy) * nz + iz
                    if starts[c] == starts[c + 1]:
                        continue
                    if (gxy + _axis_gap(q[2], geom[2], size, iz) ** 2) * keep > d3:
                        continue
                    for pos in range(starts[c], starts[c + 1]):
                        dx = q[0] - spts[pos, 0]
                        dy = q[1] - spts[pos, 1]
                        dz = q[2] - spts[pos, 2]
                        d = dx * dx + dy * dy + dz * dz
                        k = order[pos]
                        if d < d3 or (d == d3 and k < i3):
                            if d < d2 or (d == d2 and k < i2):
                                d3, i3 = d2, i2
                                if d < d1 or (d == d1 and k < i1):
                                    d2, i2 = d1, i1
                                    d1, i1 = d, k
                                else:
                                    d2, i2 = d, k
                            else:
                                d3, i3 = d, k
        # Distance from q to the nearest cell outside the visited block (inf: none is left).
        reach = np.inf
        for a, lo, hi, dim in ((0, x0, x1, nx), (1, y0, y1, ny), (2, z0, z1, nz)):
            if lo > 0:
                reach = min(reach, _axis_gap(q[a], geom[a], size, lo - 1))
            if hi < dim - 1:
                reach = min(reach, _axis_gap(q[a], geom[a], size, hi + 1))
        if reach == np.inf or reach * reach * keep > d3:
            break
        ring += 1
    dist[0], dist[1], dist[2] = d1, d2, d3
    idx[0] = 0 if i1 == _NO_INDEX else i1
    idx[1] = 0 if i2 == _NO_INDEX else i2
    idx[2] = 0 if i3 == _NO_INDEX else i3


@njit(parallel=True, **_JIT)
def _three_nn_kernel(
    unknown: np.ndarray, known: np.ndarray, dist: np.ndarray, idx: np.ndarray
) -> None:
    """3-NN of unknown (B, n, 3) among known (B, m, 3) into dist, idx (B, n, 3)."""
    # Cell size 0: the grid gets as fine as the cell budget per known point allows.
    geom, offsets, starts, order, spts = _build_grids(known, 0.0, _NN_CELLS_PER_POINT)
    nb, n = unknown.shape[0], unknown.shape[1]
    for t in prange(nb * n):
        b, i = t // n, t % n
        _three_nn_one(
            unknown[b, i],
            geom[b],
            starts[offsets[b] : offsets[b + 1]],
            order[b],
            spts[b],
            dist[b, i],
            idx[b, i],
        )



@njit(parallel=True, **_JIT)
def _region_select_kernel(xyz: np.ndarray, frames: np.ndarray, order: np.ndarray,
                          idx: np.ndarray, count: np.ndarray) -> None:
    # xyz (B,N,3); frames (B,M,8): box centre x y z, cos yaw, sin yaw, region half extents;
    # the region's centre offset is folded into the box centre by the caller (see
    # region_select). One (b, m) per task: a scan in ``order``, the first K inside kept.
    nb, nm, k = idx.shape
    for t in prange(nb * nm):
        b, m = t // nm, t % nm
        cx, cy, cz = frames[b, m, 0], frames[b, m, 1], frames[b, m, 2]
        c, s = frames[b, m, 3], frames[b, m, 4]
        hx, hy, hz = frames[b, m, 5], frames[b, m, 6], frames[b, m, 7]
        taken = 0
        for j in range(order.shape[0]):
            p = order[j]
            dx = xyz[b, p, 0] - cx
            dy = xyz[b, p, 1] - cy
            lx = c * dx + s * dy
            if abs(lx) > hx:
                continue
            ly = -s * dx + c * dy
            if abs(ly) > hy or abs(xyz[b, p, 2] - cz) > hz:
                continue
            if taken < k:
                idx[b, m, taken] = p
            taken += 1
        count[b, m] = taken


# --------------------------------------------------------------------------------------------
# argument handling
# --------------------------------------------------------------------------------------------


def _check_points(t: torch.Tensor, name: str, allow_empty: bool = False) -> None:
    if t.dim() != 3 or t.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, N, 3), got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise TypeError(f"{name} must be a floating point tensor, got {t.dtype}")
    if t.shape[1] == 0 and not allow_empty:
        raise ValueError(f"{name} must hold at least one point")


def _check_pair(a: torch.Tensor, b: torch.Tensor, names: tuple[str, str]) -> None:
    if a.shape[0] != b.shape[0]:
        raise ValueError(f"{names[0]} and {names[1]} have different batch sizes")
    if a.device != b.device:
        raise ValueError(f"{names[0]} and {names[1]} are on different devices")


def _points32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32)


def _numpy_points(t: torch.Tensor, name: str) -> np.ndarray:
    """Contiguous float32 numpy view/copy of CPU points; rejects non-finite values."""
    t = _points32(t).contiguous()
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} has non-finite coordinates")
    return t.numpy()


def _squared_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances (B, n, m) between a (B, n, 3) and b (B, m, 3), reference arithmetic."""
    d = None
    for k in range(3):
        diff = a[:, :, None, k] - b[:, None, :, k]
        d = diff * diff if d is None else d + diff * diff
    return d


def _chunk(rows: int, cols: int) -> int:
    return max(1, _TORCH_CHUNK_ELEMS // max(rows * cols, 1))


# --------------------------------------------------------------------------------------------
# public ops
# --------------------------------------------------------------------------------------------


def furthest_point_sample(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """Iterative furthest point sampling.

    Args:
        xyz: (B, N, 3) points.
        npoint: number of samples (>= 1).

    Returns:
        (B, npoint) int64 indices into N. The first sample is index 0; each next one is the
        point with the largest squared distance to the samples so far, ties going to the lowest
        index. Once every distinct location is taken (always when npoint > N) all distances are
        0 and the remaining slots repeat index 0, as in the reference kernel. Unlike the
        reference, points within ~0.03 of the origin are not skipped.
    """
    _check_fps_args(xyz, npoint)
    if xyz.device.type != "cpu":
        return furthest_point_sample_naive(xyz, npoint)
    pts = _numpy_points(xyz, "xyz")
    out = np.empty((pts.shape[0], npoint), np.int64)
    if pts.shape[0] == 1:
        _fps_one(pts[0], out[0])  # a parallel region would only add thread wake-ups
    else:
        _fps_kernel(pts, out)
    return torch.from_numpy(out)


def _check_fps_args(xyz: torch.Tensor, npoint: int) -> None:
    _check_points(xyz, "xyz")
    if npoint < 1:
        raise ValueError(f"npoint must be >= 1, got {npoint}")


def furthest_point_sample_naive(xyz: torch.Tensor, npoint: int) -> torch.Tensor:
    """Pure-torch FPS, batched over B, a loop of npoint steps; same result as
    :func:`furthest_point_sample`. Used for non-CPU tensors.

    Args:
        xyz: (B, N, 3) points.
        npoint: number of samples (>= 1).

    Returns:
        (B, npoint) int64 indices.
    """
    _check_fps_args(xyz, npoint)
    pts = _points32(xyz)
    nb, n, _ = pts.shape
    out = torch.zeros(nb, npoint, dtype=torch.int64, device=pts.device)
    temp = torch.full((nb, n), float("inf"), dtype=pts.dtype, device=pts.device)
    rows = torch.arange(nb, device=pts.device)
    last = torch.zeros(nb, dtype=torch.int64, device=pts.device)
    for j in range(1, npoint):
        d = _squared_dists(pts, pts[rows, last][:, None, :])[..., 0]
        temp = torch.minimum(temp, d)
        last = temp.argmax(dim=1)  # first maximum, i.e. lowest index on ties
        out[:, j] = last
    return out


def ball_query(
    xyz: torch.Tensor, new_xyz: torch.Tensor, radius: float, nsample: int
) -> torch.Tensor:
    """Indices of points within ``radius`` of each query.

    Args:
        xyz: (B, N, 3) points.
        new_xyz: (B, M, 3) query centres.
        radius: ball radius (> 0); a point is inside when its squared distance < radius^2.
        nsample: number of indices per query (>= 1).

    Returns:
        (B, M, nsample) int64: the first nsample points inside the ball in index order. A query
        with fewer hits repeats its first hit in the remaining slots; a query with no hit gets
        all zeros (index 0 although point 0 may be far away), both as in the reference kernel.
    """
    _check_ball_query_args(xyz, new_xyz, radius, nsample)
    if xyz.device.type != "cpu":
        return ball_query_naive(xyz, new_xyz, radius, nsample)
    pts = _numpy_points(xyz, "xyz")
    queries = _numpy_points(new_xyz, "new_xyz")
    r = np.float32(radius)
    out = np.zeros((pts.shape[0], queries.shape[1], nsample), np.int64)
    _ball_query_kernel(pts, queries, r * r, out)
    return torch.from_numpy(out)


def _check_ball_query_args(
    xyz: torch.Tensor, new_xyz: torch.Tensor, radius: float, nsample: int
) -> None:
    _check_points(xyz, "xyz")
    _check_points(new_xyz, "new_xyz", allow_empty=True)
    _check_pair(xyz, new_xyz, ("xyz", "new_xyz"))
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be positive and finite, got {radius}")
    if nsample < 1:
        raise ValueError(f"nsample must be >= 1, got {nsample}")


def ball_query_naive(
    xyz: torch.Tensor, new_xyz: torch.Tensor, radius: float, nsample: int
) -> torch.Tensor:
    """Pure-torch ball query over dense distance chunks; same result as :func:`ball_query`.

    Used for non-CPU tensors.

    Args:
        xyz: (B, N, 3) points.
        new_xyz: (B, M, 3) query centres.
        radius: ball radius (> 0).
        nsample: number of indices per query (>= 1).

    Returns:
        (B, M, nsample) int64 indices.
    """
    _check_ball_query_args(xyz, new_xyz, radius, nsample)
    pts, queries = _points32(xyz), _points32(new_xyz)
    nb, n, _ = pts.shape
    r = torch.tensor(radius, dtype=torch.float32, device=pts.device)
    r2 = r * r
    k = min(nsample, n)
    arange = torch.arange(n, device=pts.device)
    parts = []
    step = _chunk(nb, n)
    for q in torch.split(queries, step, dim=1):
        # Index of every hit, n for misses: the k smallest are the first k hits in index order.
        keys = torch.where(_squared_dists(q, pts) < r2, arange, n)
        first = keys.topk(k, dim=-1, largest=False, sorted=True).values
        first = torch.where(first < n, first, first[..., :1])
        parts.append(torch.where(first < n, first, 0))
    out = torch.cat(parts, dim=1) if parts else queries.new_zeros((nb, 0, k), dtype=torch.int64)
    if nsample > n:
        out = torch.cat([out, out[..., :1].expand(-1, -1, nsample - n)], dim=-1)
    return out


def three_nn(unknown: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The three nearest known points of each unknown point.

    Args:
        unknown: (B, n, 3) points to locate.
        known: (B, m, 3) candidate neighbours.

    Returns:
        dist2 (B, n, 3) float32 squared distances, ascending, and idx (B, n, 3) int64; ties go
        to the lower index. With m < 3 the missing neighbours get dist2 = inf and idx = 0. The
        reference's Python wrapper returns the square roots; this one returns them squared.
    """
    _check_three_nn_args(unknown, known)
    if unknown.device.type != "cpu":
        return three_nn_naive(unknown, known)
    u = _numpy_points(unknown, "unknown")
    k = _numpy_points(known, "known")
    dist = np.empty(u.shape, np.float32)
    idx = np.empty(u.shape, np.int64)
    _three_nn_kernel(u, k, dist, idx)
    return torch.from_numpy(dist), torch.from_numpy(idx)


def _check_three_nn_args(unknown: torch.Tensor, known: torch.Tensor) -> None:
    _check_points(unknown, "unknown", allow_empty=True)
    _check_points(known, "known")
    _check_pair(unknown, known, ("unknown", "known"))


def three_nn_naive(unknown: torch.Tensor, known: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pure-torch 3-NN over dense distance chunks; same result as :func:`three_nn`.

    Used for non-CPU tensors.

    Args:
        unknown: (B, n, 3) points to locate.
        known: (B, m, 3) candidate neighbours.

    Returns:
        dist2 (B, n, 3) and idx (B, n, 3) int64.
    """
    _check_three_nn_args(unknown, known)
    u, kn = _points32(unknown), _points32(known)
    nb, n, _ = u.shape
    m = kn.shape[1]
    k = min(3, m)
    dists, idxs = [], []
    for q in torch.split(u, _chunk(nb, m), dim=1):
        d = _squared_dists(q, kn)
        # Squared distances are >= 0, so their float32 bit patterns sort like the values; the
        # index packed below them makes keys unique, so topk breaks ties on the lower index.
        keys = (d.view(torch.int32).to(torch.int64) << 32) | torch.arange(m, device=d.device)
        sel = keys.topk(k, dim=-1, largest=False, sorted=True).values & 0xFFFFFFFF
        idxs.append(sel)
        dists.append(d.gather(-1, sel))
    if not idxs:
        return u.new_zeros((nb, 0, 3)), u.new_zeros((nb, 0, 3), dtype=torch.int64)
    dist, idx = torch.cat(dists, dim=1), torch.cat(idxs, dim=1)
    if k < 3:
        dist = torch.cat([dist, dist.new_full((nb, n, 3 - k), float("inf"))], dim=-1)
        idx = torch.cat([idx, idx.new_zeros((nb, n, 3 - k))], dim=-1)
    return dist, idx


def gather_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather features (B, C, N) at idx (B, M) -> (B, C, M); differentiable w.r.t. features."""
    nb, c, _ = features.shape
    flat = idx.to(device=features.device, dtype=torch.int64)
    return features.gather(2, flat[:, None, :].expand(nb, c, flat.shape[1]))


def group_points(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Group features (B, C, N) by idx (B, M, K) -> (B, C, M, K); differentiable w.r.t.
    features."""
    nb, m, k = idx.shape
    return gather_points(features, idx.reshape(nb, m * k)).reshape(nb, features.shape[1], m, k)


def three_interpolate(
    features: torch.Tensor, idx: torch.Tensor, weight: torch.Tensor
) -> torch.Tensor:
    """Weighted sum of three features: features (B, C, m), idx, weight (B, n, 3) -> (B, C, n).

    Differentiable w.r.t. features and weight (the reference only gives features a gradient).
    """
    out = None
    for j in range(3):
        term = gather_points(features, idx[..., j]) * weight[:, None, :, j]
        out = term if out is None else out + term
    return out


def interpolate_features(
    unknown: torch.Tensor, known: torch.Tensor, known_feats: torch.Tensor
) -> torch.Tensor:
    """Inverse-distance interpolation of known_feats onto unknown points (PointnetFPModule).

    Args:
        unknown: (B, n, 3) target points.
        known: (B, m, 3) source points.
        known_feats: (B, C, m) source features.

    Returns:
        (B, C, n) features. Weights are 1 / (d + 1e-8) over the 3 nearest neighbours with the
        Euclidean (not squared) distance d, normalised to sum 1, as in the reference. They carry
        no gradient, so only known_feats receives one.
    """
    dist2, idx = three_nn(unknown, known)
    recip = 1.0 / (dist2.to(known_feats.device).sqrt() + 1e-8)
    weight = (recip / recip.sum(dim=-1, keepdim=True)).to(known_feats.dtype)
    return three_interpolate(known_feats, idx.to(known_feats.device), weight)


def _region_frames(boxes: torch.Tensor, offset: torch.Tensor, half: torch.Tensor
                   ) -> torch.Tensor:
    """(B,M,7) boxes, (B,M,3) region centre in the box frame, (B,M,3) half extents ->
    (B,M,8) float32: the region's centre in the cloud's frame, cos yaw, sin yaw, half."""
    c, s = torch.cos(boxes[..., 6]), torch.sin(boxes[..., 6])
    centre = boxes[..., :3] + torch.stack([c * offset[..., 0] - s * offset[..., 1],
                                           s * offset[..., 0] + c * offset[..., 1],
                                           offset[..., 2]], dim=-1)
    return torch.cat([centre, c[..., None], s[..., None], half], dim=-1).float()


def region_select(xyz: torch.Tensor, boxes: torch.Tensor, offset: torch.Tensor,
                  half: torch.Tensor, order: torch.Tensor, k: int
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """The first k points of each oriented region, scanning the cloud in a given order.

    Args:
        xyz: (B, N, 3) points.
        boxes: (B, M, 7) boxes ``[cx, cy, cz, l, w, h, yaw]``; only centre and yaw are used.
        offset: (B, M, 3) the region's centre in the box's frame (x along the yaw).
        half: (B, M, 3) the region's half extents, in the box's frame.
        order: (N,) int64, a permutation of the points: the scan order (a random one makes
            the first k a uniform draw).
        k: points to keep per region.

    Returns:
        idx (B, M, k) int64: the first count (at most k) slots hold the inside points' indices
        in scan order, the rest are 0; count (B, M) int64: all points inside (|local| <= half
        on every axis). CPU tensors run a numba scan, others ``region_select_naive``.
    """
    _check_points(xyz, "xyz", allow_empty=True)
    if xyz.device.type != "cpu":
        return region_select_naive(xyz, boxes, offset, half, order, k)
    B, M = boxes.shape[:2]
    idx = np.zeros((B, M, k), np.int64)
    count = np.zeros((B, M), np.int64)
    if xyz.shape[1] > 0 and M > 0:
        frames = _region_frames(boxes, offset, half).detach().contiguous().numpy()
        _region_select_kernel(_numpy_points(xyz, "xyz"), frames,
                              order.detach().to(torch.int64).contiguous().numpy(), idx, count)
    return torch.from_numpy(idx), torch.from_numpy(count)


def region_select_naive(xyz: torch.Tensor, boxes: torch.Tensor, offset: torch.Tensor,
                        half: torch.Tensor, order: torch.Tensor, k: int
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """region_select in batched torch (any device): every point against every region."""
    B, N = xyz.shape[:2]
    M = boxes.shape[1]
    f = _region_frames(boxes, offset, half).to(xyz.device)
    d = _points32(xyz)[:, None, :, :] - f[:, :, None, :3]  # (B,M,N,3)
    c, s = f[..., 3:4], f[..., 4:5]
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    inside = ((lx.abs() <= f[..., 5:6]) & (ly.abs() <= f[..., 6:7])
              & (d[..., 2].abs() <= f[..., 7:8]))  # (B,M,N)
    count = inside.sum(-1)
    ins = inside[..., order]  # in scan order
    rank = ins.cumsum(-1) - 1
    slot = torch.where(ins & (rank < k), rank, torch.full_like(rank, k))  # k: not kept
    idx = torch.zeros(B, M, k + 1, dtype=torch.long, device=xyz.device)
    idx.scatter_(-1, slot, order.to(xyz.device).expand(B, M, N))
    return idx[..., :k], count
