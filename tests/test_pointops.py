"""Tests of model.pointops against brute-force numpy loops written here, and fast vs torch path."""

# ruff: noqa: E402
from __future__ import annotations

import os

# See model/__init__.py: passive OpenMP waiting, set before torch is first imported.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import pytest
import torch

from robocal.model import pointops as po

# ------------------------------------------------------------------------------------------
# brute-force references (float32 arithmetic in the reference kernels' order)
# ------------------------------------------------------------------------------------------


def sq_dists(points: np.ndarray, q: np.ndarray) -> np.ndarray:
    """float32 squared distances (n,) from q (3,) to points (n, 3), summed x, y, z in order."""
    points = points.astype(np.float32)
    q = q.astype(np.float32)
    d = np.zeros(len(points), np.float32)
    for a in range(3):
        diff = q[a] - points[:, a]
        d = d + diff * diff
    return d


def fps_brute(points: np.ndarray, npoint: int) -> np.ndarray:
    temp = np.full(len(points), np.inf, np.float32)
    out = np.zeros(npoint, np.int64)
    for j in range(1, npoint):
        temp = np.minimum(temp, sq_dists(points, points[out[j - 1]]))
        out[j] = int(np.argmax(temp))
    return out


def ball_query_brute(
    points: np.ndarray, queries: np.ndarray, radius: float, nsample: int
) -> np.ndarray:
    r2 = np.float32(radius) * np.float32(radius)
    out = np.zeros((len(queries), nsample), np.int64)
    for i, q in enumerate(queries):
        hits = np.flatnonzero(sq_dists(points, q) < r2)[:nsample]
        if len(hits):
            out[i] = hits[0]
            out[i, : len(hits)] = hits
    return out


def three_nn_brute(unknown: np.ndarray, known: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dist = np.full((len(unknown), 3), np.inf, np.float32)
    idx = np.zeros((len(unknown), 3), np.int64)
    for i, q in enumerate(unknown):
        d = sq_dists(known, q)
        order = np.argsort(d, kind="stable")[:3]
        dist[i, : len(order)] = d[order]
        idx[i, : len(order)] = order
    return dist, idx


def batched(fn, *arrays, **kwargs):
    """Apply a single-cloud reference to each batch of (B, ...) tensors; stack the results."""
    results = [fn(*(a[b].numpy() for a in arrays), **kwargs) for b in range(arrays[0].shape[0])]
    if isinstance(results[0], tuple):
        return tuple(torch.from_numpy(np.stack(r)) for r in zip(*results, strict=True))
    return torch.from_numpy(np.stack(results))


# ------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------


def rand_points(b: int, n: int, seed: int, scale: float = 1.0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return scale * torch.rand(b, n, 3, generator=gen)


def lattice(step: float = 1.0, size: int = 6) -> torch.Tensor:
    """(1, size^3, 3) integer lattice scaled by step: many exactly tied distances."""
    r = torch.arange(size, dtype=torch.float32) * step
    return torch.cartesian_prod(r, r, r)[None]


def with_duplicates(seed: int) -> torch.Tensor:
    """(2, 120, 3): 30 distinct points, each four times, shuffled."""
    gen = torch.Generator().manual_seed(seed)
    base = torch.rand(2, 30, 3, generator=gen).repeat(1, 4, 1)
    return base[:, torch.randperm(120, generator=gen)]


def flat_points(seed: int) -> torch.Tensor:
    """(1, 200, 3) points on the plane z = 0.5 (a degenerate grid axis)."""
    pts = rand_points(1, 200, seed)
    pts[..., 2] = 0.5
    return pts


CLOUDS = {
    "random": lambda: rand_points(2, 300, 0),
    "lattice": lattice,
    "lattice_fine": lambda: lattice(0.1),
    "duplicates": lambda: with_duplicates(1),
    "flat": lambda: flat_points(2),
    "offset_far": lambda: rand_points(2, 200, 3) * 0.5 + 100.0,
}


@pytest.fixture(params=sorted(CLOUDS))
def cloud(request: pytest.FixtureRequest) -> torch.Tensor:
    return CLOUDS[request.param]()


# ------------------------------------------------------------------------------------------
# furthest point sampling
# ------------------------------------------------------------------------------------------


def test_fps_matches_brute_force_and_torch_path(cloud: torch.Tensor) -> None:
    npoint = min(64, cloud.shape[1])
    idx = po.furthest_point_sample(cloud, npoint)
    assert idx.shape == (cloud.shape[0], npoint) and idx.dtype == torch.int64
    assert torch.equal(idx, batched(fps_brute, cloud, npoint=npoint))
    assert torch.equal(idx, po.furthest_point_sample_naive(cloud, npoint))


def test_fps_many_points_exercises_bucket_pruning() -> None:
    xyz = rand_points(1, 6000, 4) * torch.tensor([4.0, 3.0, 0.5])
    idx = po.furthest_point_sample(xyz, 300)
    assert torch.equal(idx, batched(fps_brute, xyz, npoint=300))


def test_fps_npoint_equal_n_is_a_permutation() -> None:
    xyz = rand_points(2, 50, 5)
    idx = po.furthest_point_sample(xyz, 50)
    for row in idx:
        assert sorted(row.tolist()) == list(range(50))
    assert torch.equal(idx, batched(fps_brute, xyz, npoint=50))


def test_fps_pads_with_index_zero_when_n_below_npoint() -> None:
    xyz = rand_points(2, 10, 6)
    idx = po.furthest_point_sample(xyz, 25)
    assert idx[:, 0].eq(0).all()
    for row in idx:
        assert sorted(row[:10].tolist()) == list(range(10))
        assert row[10:].eq(0).all()
    assert torch.equal(idx, po.furthest_point_sample_naive(xyz, 25))


def test_fps_duplicates_take_every_location_once_first() -> None:
    xyz = with_duplicates(7)
    idx = po.furthest_point_sample(xyz, 30)
    for b in range(2):
        assert torch.unique(xyz[b, idx[b]], dim=0).shape[0] == 30


def test_fps_single_point_and_odd_inputs() -> None:
    assert torch.equal(po.furthest_point_sample(torch.zeros(1, 1, 3), 4), torch.zeros(1, 4).long())
    xyz = rand_points(2, 80, 8)
    ref = po.furthest_point_sample(xyz, 16)
    strided = torch.cat([xyz, xyz], dim=-1)[..., :3]  # non-contiguous view
    assert torch.equal(po.furthest_point_sample(strided, 16), ref)
    assert torch.equal(po.furthest_point_sample(xyz.double().requires_grad_(), 16), ref)


# ------------------------------------------------------------------------------------------
# ball query
# ------------------------------------------------------------------------------------------


def check_ball_query(xyz: torch.Tensor, queries: torch.Tensor, radius: float, k: int) -> None:
    idx = po.ball_query(xyz, queries, radius, k)
    assert idx.shape == (*queries.shape[:2], k) and idx.dtype == torch.int64
    assert torch.equal(idx, batched(ball_query_brute, xyz, queries, radius=radius, nsample=k))
    assert torch.equal(idx, po.ball_query_naive(xyz, queries, radius, k))


@pytest.mark.parametrize("fraction", [0.05, 0.2, 0.6])
def test_ball_query_matches_brute_force_and_torch_path(
    cloud: torch.Tensor, fraction: float
) -> None:
    extent = float((cloud.amax(dim=1) - cloud.amin(dim=1)).max())
    check_ball_query(cloud, cloud[:, ::5] + 0.01, fraction * extent, 16)


def test_ball_query_boundary_is_strict() -> None:
    xyz = lattice()
    idx = po.ball_query(xyz, xyz[:, :1], 1.0, 8)  # neighbours at exactly 1.0 are outside
    assert idx.eq(0).all()
    check_ball_query(xyz, xyz[:, ::7], 1.0, 8)
    check_ball_query(lattice(0.1), lattice(0.1)[:, ::7], 0.1, 8)


def test_ball_query_fewer_hits_repeat_the_first() -> None:
    xyz = torch.tensor([[[0.0, 0, 0], [5, 5, 5], [0.1, 0, 0], [0, 0.1, 0], [9, 9, 9]]])
    idx = po.ball_query(xyz, torch.tensor([[[0.05, 0.05, 0.0]]]), 0.2, 6)
    assert idx.tolist() == [[[0, 2, 3, 0, 0, 0]]]


def test_ball_query_no_hit_gives_zeros() -> None:
    xyz = rand_points(2, 100, 9)
    queries = torch.full((2, 4, 3), 50.0)
    assert po.ball_query(xyz, queries, 0.2, 8).eq(0).all()
    check_ball_query(xyz, queries, 0.2, 8)


def test_ball_query_nsample_above_n_and_outside_queries() -> None:
    xyz = rand_points(2, 20, 10)
    check_ball_query(xyz, rand_points(2, 30, 11, scale=3.0) - 1.0, 0.7, 40)


def test_ball_query_dense_cloud_stops_at_first_hits() -> None:
    xyz = rand_points(1, 20000, 12)
    queries = xyz[:, :: 20000 // 64]
    check_ball_query(xyz, queries, 0.2, 64)


def test_ball_query_duplicates() -> None:
    xyz = with_duplicates(13)
    check_ball_query(xyz, xyz[:, :10], 0.15, 12)


def test_ball_query_empty_queries() -> None:
    xyz, queries = rand_points(2, 10, 14), torch.zeros(2, 0, 3)
    assert po.ball_query(xyz, queries, 0.2, 4).shape == (2, 0, 4)
    assert po.ball_query_naive(xyz, queries, 0.2, 4).shape == (2, 0, 4)


# ------------------------------------------------------------------------------------------
# three nearest neighbours
# ------------------------------------------------------------------------------------------


def check_three_nn(unknown: torch.Tensor, known: torch.Tensor) -> None:
    dist, idx = po.three_nn(unknown, known)
    assert dist.shape == idx.shape == (*unknown.shape[:2], 3)
    assert dist.dtype == torch.float32 and idx.dtype == torch.int64
    ref_dist, ref_idx = batched(three_nn_brute, unknown, known)
    assert torch.equal(idx, ref_idx)
    assert torch.equal(dist, ref_dist)
    naive_dist, naive_idx = po.three_nn_naive(unknown, known)
    assert torch.equal(idx, naive_idx)
    assert torch.equal(dist, naive_dist)


def test_three_nn_matches_brute_force_and_torch_path(cloud: torch.Tensor) -> None:
    check_three_nn(cloud, cloud[:, ::4])
    check_three_nn(cloud[:, ::3] + 0.013, cloud)


def test_three_nn_larger_and_outside_points() -> None:
    known = rand_points(2, 2000, 15)
    check_three_nn(rand_points(2, 1500, 16, scale=1.6) - 0.3, known)
    check_three_nn(torch.full((2, 3, 3), -40.0), known)


def test_three_nn_fewer_than_three_known() -> None:
    unknown = rand_points(2, 7, 17)
    for m in (1, 2):
        known = rand_points(2, m, 18)
        dist, idx = po.three_nn(unknown, known)
        assert torch.isinf(dist[..., m:]).all() and idx[..., m:].eq(0).all()
        check_three_nn(unknown, known)


def test_three_nn_ties_go_to_lower_index() -> None:
    known = torch.tensor([[[1.0, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]]])
    dist, idx = po.three_nn(torch.zeros(1, 1, 3), known)
    assert idx.tolist() == [[[0, 1, 2]]] and dist.eq(1).all()
    check_three_nn(torch.zeros(1, 1, 3), known.repeat(1, 3, 1))


# ------------------------------------------------------------------------------------------
# gather, group, interpolate
# ------------------------------------------------------------------------------------------


def test_gather_and_group_points_match_loops() -> None:
    gen = torch.Generator().manual_seed(19)
    feats = torch.randn(2, 5, 40, generator=gen)
    idx2 = torch.randint(0, 40, (2, 7), generator=gen)
    idx3 = torch.randint(0, 40, (2, 7, 4), generator=gen)
    gathered = po.gather_points(feats, idx2)
    grouped = po.group_points(feats, idx3)
    assert gathered.shape == (2, 5, 7) and grouped.shape == (2, 5, 7, 4)
    for b in range(2):
        for c in range(5):
            for i in range(7):
                assert gathered[b, c, i] == feats[b, c, idx2[b, i]]
                for k in range(4):
                    assert grouped[b, c, i, k] == feats[b, c, idx3[b, i, k]]
    assert torch.equal(po.group_points(feats, idx3.int()), grouped)


def test_three_interpolate_matches_loop() -> None:
    gen = torch.Generator().manual_seed(20)
    feats = torch.randn(2, 4, 10, generator=gen, dtype=torch.float64)
    idx = torch.randint(0, 10, (2, 6, 3), generator=gen)
    weight = torch.rand(2, 6, 3, generator=gen, dtype=torch.float64)
    out = po.three_interpolate(feats, idx, weight)
    ref = torch.zeros(2, 4, 6, dtype=torch.float64)
    for b in range(2):
        for i in range(6):
            for j in range(3):
                ref[b, :, i] += weight[b, i, j] * feats[b, :, idx[b, i, j]]
    torch.testing.assert_close(out, ref)


def test_gradients_through_group_points_and_three_interpolate() -> None:
    gen = torch.Generator().manual_seed(21)
    feats = torch.randn(2, 3, 8, generator=gen, dtype=torch.float64, requires_grad=True)
    # Repeated indices make the backward accumulate into the same feature.
    group_idx = torch.randint(0, 8, (2, 5, 4), generator=gen)
    nn_idx = torch.randint(0, 8, (2, 6, 3), generator=gen)
    weight = torch.rand(2, 6, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f: po.group_points(f, group_idx), (feats,))
    assert torch.autograd.gradcheck(lambda f: po.gather_points(f, nn_idx[..., 0]), (feats,))
    assert torch.autograd.gradcheck(
        lambda f, w: po.three_interpolate(f, nn_idx, w), (feats, weight)
    )


def test_interpolate_features_inverse_distance() -> None:
    unknown = rand_points(2, 50, 22)
    known = rand_points(2, 12, 23)
    feats = torch.randn(2, 6, 12, dtype=torch.float64, requires_grad=True)
    out = po.interpolate_features(unknown, known, feats)
    dist2, idx = batched(three_nn_brute, unknown, known)
    recip = 1.0 / (dist2.double().sqrt() + 1e-8)
    weight = recip / recip.sum(-1, keepdim=True)
    ref = torch.einsum("bcnk,bnk->bcn", po.group_points(feats.detach(), idx), weight)
    torch.testing.assert_close(out, ref, rtol=1e-6, atol=1e-6)
    out.sum().backward()
    assert feats.grad is not None and torch.isfinite(feats.grad).all()
    exact = po.interpolate_features(known, known, feats.detach())  # at a known point: its value
    torch.testing.assert_close(exact, feats.detach(), rtol=1e-6, atol=1e-6)
    single = po.interpolate_features(unknown, known[:, :1], feats[:, :, :1].detach())
    torch.testing.assert_close(single, feats[:, :, :1].detach().expand(-1, -1, 50))


# ------------------------------------------------------------------------------------------
# argument checks and devices
# ------------------------------------------------------------------------------------------


def test_bad_arguments_raise() -> None:
    xyz = rand_points(2, 10, 24)
    with pytest.raises(ValueError):
        po.furthest_point_sample(xyz[..., :2], 4)
    with pytest.raises(ValueError):
        po.furthest_point_sample(xyz, 0)
    with pytest.raises(ValueError):
        po.furthest_point_sample(torch.zeros(1, 0, 3), 4)
    with pytest.raises(TypeError):
        po.furthest_point_sample(xyz.long(), 4)
    with pytest.raises(ValueError):
        po.ball_query(xyz, xyz, 0.0, 4)
    with pytest.raises(ValueError):
        po.ball_query(xyz, xyz, 0.2, 0)
    with pytest.raises(ValueError):
        po.ball_query(xyz, xyz[:1], 0.2, 4)
    with pytest.raises(ValueError):
        po.three_nn(xyz, torch.zeros(2, 0, 3))
    bad = xyz.clone()
    bad[1, 3, 0] = float("nan")
    for call in (
        lambda: po.furthest_point_sample(bad, 4),
        lambda: po.ball_query(xyz, bad, 0.2, 4),
        lambda: po.three_nn(bad, xyz),
    ):
        with pytest.raises(ValueError, match="non-finite"):
            call()


def test_numba_threads() -> None:
    assert po.numba_threads() >= 1


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    xyz = rand_points(2, 3000, 25)
    gpu = xyz.cuda()
    assert torch.equal(po.furthest_point_sample(gpu, 256).cpu(), po.furthest_point_sample(xyz, 256))
    queries = xyz[:, ::10]
    assert torch.equal(
        po.ball_query(gpu, queries.cuda(), 0.2, 32).cpu(), po.ball_query(xyz, queries, 0.2, 32)
    )
    dist, idx = po.three_nn(gpu, queries.cuda())
    ref_dist, ref_idx = po.three_nn(xyz, queries)
    assert torch.equal(idx.cpu(), ref_idx) and torch.equal(dist.cpu(), ref_dist)
