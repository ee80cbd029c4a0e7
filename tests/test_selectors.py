"""Selectors: contracts, tie rules and agreement with independent brute-force computations."""

from __future__ import annotations

import math
import re
import warnings

import numpy as np
import pytest
import torch

from torchpref.selectors import SELECTORS, select
from torchpref.selectors.base import top_indices
from torchpref.selectors.boundary import hull_vertices, support_points
from torchpref.selectors.clustering import kmedoids

from .conftest import random_pool


def ConvexHull(points):  # noqa: N802  (scipy's class, imported at the first call)
    """``scipy.spatial.ConvexHull(points)``: scipy.spatial is imported here, not at collection
    (0.5 CPU s in every pytest-xdist worker, most of which run no test of this file)."""
    from scipy.spatial import ConvexHull as hull

    return hull(points)


METHODS = ["boundary_medoids", "dpp", "greedy", "medoids", "random", "successive_elimination"]
KEEPS_BEST = ["greedy", "successive_elimination", "dpp"]


def reference_top(values: torch.Tensor, B: int) -> list[int]:
    """Top-B pool indices by (value descending, index ascending), excluded (-inf) left out."""
    v = values.tolist()
    order = sorted((i for i in range(len(v)) if v[i] != -math.inf), key=lambda i: (-v[i], i))
    return order[:B]


def assert_valid(chosen: torch.Tensor, b: int, values: torch.Tensor) -> None:
    assert chosen.dtype == torch.long
    assert chosen.shape == (b,)
    assert chosen.device == values.device
    got = chosen.tolist()
    assert len(set(got)) == b, f"repeated indices {got}"
    assert all(0 <= i < values.shape[0] for i in got)
    assert all(values[i] != -math.inf for i in got), "an excluded query was selected"


# --------------------------------------------------------------------------- registry / contract


def test_registry_holds_exactly_the_six_methods():
    assert SELECTORS.names() == METHODS


def test_unknown_method_lists_the_known_ones():
    psi, values = random_pool(K=50, d=2)
    with pytest.raises(
        ValueError, match=re.escape("unknown selector 'fastest'; known: " + ", ".join(METHODS))
    ):
        select("fastest", psi, values, 3)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("d", [2, 4, 6])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_selector_returns_b_distinct_non_excluded_indices(method, d, seed):
    psi, values = random_pool(K=300, d=d, seed=seed)
    g = torch.Generator().manual_seed(100 + seed)
    excluded = torch.randperm(300, generator=g)[:40]
    values[excluded] = -math.inf
    values[values.argmax()] = -math.inf  # exclude the best one too
    b = 7
    chosen = select(method, psi, values, b, generator=torch.Generator().manual_seed(seed))
    assert_valid(chosen, b, values)
    if method != "random":  # every other selector picks from the top-B shortlist (B = 20 b = 140)
        assert set(chosen.tolist()) <= set(reference_top(values, 20 * b))


@pytest.mark.parametrize("method", METHODS)
def test_b_equal_to_the_available_pool_returns_all_of_it(method):
    psi, values = random_pool(K=30, d=3, seed=4)
    values[:10] = -math.inf
    chosen = select(method, psi, values, 20)
    assert sorted(chosen.tolist()) == list(range(10, 30))


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("d", [1, 2, 3, 6])
def test_duplicate_psi_still_gives_b_distinct_indices(method, d):
    psi, values = random_pool(K=40, d=d, seed=5)
    psi = torch.cat([psi, psi, psi])  # every point three times
    values = torch.cat([values, values, values * 0.5])
    chosen = select(method, psi, values, 12, prefilter=60)
    assert_valid(chosen, 12, values)


@pytest.mark.parametrize("method", METHODS)
def test_all_identical_psi_and_values(method):
    psi = torch.ones(50, 4)
    values = torch.full((50,), 0.3)
    chosen = select(method, psi, values, 6)
    assert_valid(chosen, 6, values)


# --------------------------------------------------------------------------- shortlist and greedy


def test_top_indices_break_ties_by_lower_index():
    values = torch.tensor([0.5, 0.9, 0.5, 0.9, 0.1, 0.5, -math.inf, 0.9, 0.5])
    for B in range(1, 9):
        assert top_indices(values, B).tolist() == reference_top(values, B)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greedy_equals_the_top_b_best_first(seed):
    psi, values = random_pool(K=1000, d=4, seed=seed)
    values = (values * 20).round() / 20  # many ties
    values[::7] = -math.inf
    chosen = select("greedy", psi, values, 25)
    assert chosen.tolist() == reference_top(values, 25)


@pytest.mark.parametrize("method", KEEPS_BEST)
@pytest.mark.parametrize("d", [2, 4, 6])
@pytest.mark.parametrize("seed", range(5))
def test_top_query_always_survives(method, d, seed):
    # The paper's convergence guarantee rests on this: the highest-objective query is in the batch.
    psi, values = random_pool(K=500, d=d, seed=seed)
    values[values.argmax()] = -math.inf  # the best is excluded, so the best remaining one counts
    best = int(values.argmax())
    for b in (2, 10):
        assert best in select(method, psi, values, b).tolist()


# --------------------------------------------------------------------------- successive elimination


def brute_force_elimination(psi: torch.Tensor, values: torch.Tensor, b: int, B: int) -> list[int]:
    """Pure-Python successive elimination with the documented tie rules."""
    order = reference_top(values, B)  # best first, ties by lower pool index
    pts = {i: [float(c) for c in psi[i]] for i in order}
    v = values.tolist()
    alive = list(order)
    while len(alive) > b:
        best = None
        for a in range(len(alive)):  # row-major over shortlist positions, strict < keeps the first pair
            for c in range(a + 1, len(alive)):
                dist = math.dist(pts[alive[a]], pts[alive[c]])
                if best is None or dist < best[0]:
                    best = (dist, a, c)
        _, a, c = best
        i, j = alive[a], alive[c]
        if v[i] < v[j] or (v[i] == v[j] and order.index(i) > order.index(j)):
            alive.remove(i)
        else:
            alive.remove(j)
    return alive


@pytest.mark.parametrize("backend", ["auto", "numpy", "torch"])
@pytest.mark.parametrize("d", [1, 2, 3, 5])
@pytest.mark.parametrize("seed", range(4))
def test_successive_elimination_matches_brute_force(d, seed, backend):
    psi, values = random_pool(K=60, d=d, seed=seed)
    values[seed::9] = -math.inf
    got = select("successive_elimination", psi, values, 6, prefilter=30, backend=backend)
    assert got.tolist() == brute_force_elimination(psi, values, 6, 30)


@pytest.mark.parametrize("backend", ["numpy", "torch"])
def test_successive_elimination_matches_brute_force_with_ties(backend):
    # Integer grid points and a few distinct values: many equal distances and equal values.
    g = torch.Generator().manual_seed(7)
    for _ in range(5):
        psi = torch.randint(0, 4, (40, 2), generator=g).float()
        values = torch.randint(0, 3, (40,), generator=g).float()
        got = select("successive_elimination", psi, values, 5, prefilter=25, backend=backend)
        assert got.tolist() == brute_force_elimination(psi, values, 5, 25)


def test_successive_elimination_equal_values_drop_the_higher_pool_index():
    # The closest pair (indices 3 and 7, distance 1) has equal values: 7 (later in the shortlist) goes.
    psi = torch.zeros(8, 2)
    values = torch.full((8,), -math.inf)
    psi[0], values[0] = torch.tensor([0.0, 0.0]), 1.0
    psi[3], values[3] = torch.tensor([10.0, 0.0]), 0.5
    psi[7], values[7] = torch.tensor([10.0, 1.0]), 0.5
    assert sorted(select("successive_elimination", psi, values, 2).tolist()) == [0, 3]
    psi[3], psi[7] = psi[7].clone(), psi[3].clone()  # geometry swapped: still the higher index goes
    assert sorted(select("successive_elimination", psi, values, 2).tolist()) == [0, 3]


def test_successive_elimination_equal_distances_take_the_first_pair_row_major():
    # Shortlist order a, c, e, x, y; pairs (a, x) and (c, y) are both at distance 1.
    # Row-major first is (a, x) at positions (0, 3): x is dropped, y stays.
    psi = torch.tensor([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [0.0, 1.0], [10.0, 1.0]])
    values = torch.tensor([0.9, 0.8, 0.7, 0.5, 0.4])
    assert select("successive_elimination", psi, values, 4).tolist() == [0, 1, 2, 4]
    # y ranks above x: positions a, c, e, y, x; pairs (a, x) = (0, 4) and (c, y) = (1, 3): row 0 first.
    values = torch.tensor([0.9, 0.8, 0.7, 0.4, 0.5])
    assert select("successive_elimination", psi, values, 4).tolist() == [0, 1, 2, 4]
    values = torch.tensor([0.5, 0.8, 0.7, 0.9, 0.4])  # x ranks first: pairs (x, a) = (0, 3), (c, y)
    assert select("successive_elimination", psi, values, 4).tolist() == [3, 1, 2, 4]


def test_successive_elimination_result_is_best_first():
    psi, values = random_pool(K=400, d=3, seed=11)
    chosen = select("successive_elimination", psi, values, 10)
    v = values[chosen]
    assert bool((v[:-1] >= v[1:]).all())


# --------------------------------------------------------------------------- medoids


def brute_force_medoid_check(points: np.ndarray, medoids: list[int]) -> None:
    """Each medoid minimises the summed distance to the members of its (nearest-medoid) cluster."""
    dist = np.linalg.norm(points[:, None] - points[None], axis=-1)
    labels = np.argmin(dist[:, medoids], axis=1)
    for c, m in enumerate(medoids):
        members = np.flatnonzero(labels == c)
        assert m in members
        sums = dist[np.ix_(members, members)].sum(axis=1)
        assert sums[list(members).index(m)] <= sums.min() + 1e-9, f"cluster {c}: {m} is not its medoid"


@pytest.mark.parametrize("d", [2, 3, 5])
@pytest.mark.parametrize("seed", range(3))
def test_medoids_are_true_medoids_of_their_clusters(d, seed):
    psi, values = random_pool(K=80, d=d, seed=seed)
    chosen = select("medoids", psi, values, 5, prefilter=80).tolist()
    brute_force_medoid_check(psi.double().numpy(), chosen)


def test_medoids_find_well_separated_clusters():
    g = torch.Generator().manual_seed(3)
    centres = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [10.0, 10.0]])
    psi = centres.repeat_interleave(25, 0) + 0.1 * torch.randn(100, 2, generator=g)
    values = torch.rand(100, generator=g)
    chosen = select("medoids", psi, values, 4, prefilter=100)
    assert sorted((chosen // 25).tolist()) == [0, 1, 2, 3]  # one medoid per blob
    brute_force_medoid_check(psi.double().numpy(), chosen.tolist())


def test_kmedoids_labels_are_consistent():
    psi, _ = random_pool(K=50, d=2, seed=8)
    dist = torch.cdist(psi.double(), psi.double())
    medoids, labels = kmedoids(dist, 6)
    assert labels[medoids].tolist() == list(range(6))
    assert labels.tolist() == torch.argmin(dist[:, medoids], dim=1).tolist()


# --------------------------------------------------------------------------- boundary medoids


def top_psi(psi: torch.Tensor, values: torch.Tensor, B: int) -> tuple[list[int], np.ndarray]:
    index = reference_top(values, B)
    return index, psi[index].double().numpy()


@pytest.mark.parametrize("d", [2, 3, 4, 5])
@pytest.mark.parametrize("seed", range(3))
def test_boundary_medoids_are_exact_hull_vertices(d, seed):
    psi, values = random_pool(K=500, d=d, seed=seed)
    b = 5
    index, pts = top_psi(psi, values, 20 * b)
    vertices = {index[v] for v in ConvexHull(pts).vertices}
    assert len(vertices) >= b
    chosen = select("boundary_medoids", psi, values, b).tolist()
    assert set(chosen) <= vertices


def shell_and_core_pool(seed: int, K: int = 400, d: int = 6, shell: int = 24, core: int = 56):
    """A pool whose shortlist (the top 80 values) is ``shell`` unit vectors around ``core``
    points near the origin: only the shell are hull vertices, and the core holds the best values.
    """
    g = torch.Generator().manual_seed(seed)
    psi = torch.randn(K, d, generator=g)
    psi = psi / psi.norm(dim=1, keepdim=True)
    psi[shell:] *= 0.05
    values = torch.rand(K, generator=g)
    values[:shell] += 1.0
    values[shell : shell + core] += 2.0
    return psi, values


@pytest.mark.parametrize("seed", range(2))
def test_boundary_medoids_from_d6_are_hull_vertices(seed):
    # Most of the shortlist is inside the hull: a random pick of 4 of its 80 points passes with
    # probability C(24, 4) / C(80, 4) < 1 %, and the 4 best values are all inside.
    psi, values = shell_and_core_pool(seed)
    b = 4
    index, pts = top_psi(psi, values, 20 * b)
    vertices = {index[v] for v in ConvexHull(pts).vertices}
    assert len(vertices) == 24 and math.comb(24, b) / math.comb(20 * b, b) < 0.01
    assert not set(index[:b]) & vertices  # the greedy choice would fail
    chosen = select("boundary_medoids", psi, values, b, generator=torch.Generator().manual_seed(seed))
    assert hull_vertices(torch.as_tensor(pts))[1] == "support"  # d = 6: the approximate method
    assert set(chosen.tolist()) <= vertices


@pytest.mark.parametrize(
    ("d", "method"), [(1, "segment"), (2, "qhull"), (5, "qhull"), (6, "support"), (8, "support")]
)
def test_hull_method_by_dimension(d, method):
    pts = torch.rand(60, d, generator=torch.Generator().manual_seed(d), dtype=torch.float64)
    assert hull_vertices(pts)[1] == method
    assert hull_vertices(pts, exact_max_dim=d - 1)[1] == ("segment" if d == 1 else "support")


def test_support_points_at_d4_are_exact_hull_vertices_too():
    psi, values = random_pool(K=400, d=4, seed=3)
    index, pts = top_psi(psi, values, 100)
    vertices = {index[v] for v in ConvexHull(pts).vertices}
    chosen = select("boundary_medoids", psi, values, 5, exact_max_dim=3)  # forces support points
    assert set(chosen.tolist()) <= vertices


def test_support_points_are_hull_vertices_and_find_most_of_them():
    g = torch.Generator().manual_seed(2)
    pts = torch.rand(150, 4, generator=g, dtype=torch.float64) * 2 - 1
    true = set(ConvexHull(pts.numpy()).vertices.tolist())
    found = set(support_points(pts, 2048).tolist())
    assert found <= true
    assert len(found) >= 0.5 * len(true)


def test_boundary_medoids_clusters_the_vertices():
    # The medoids are medoids of a K-medoids clustering of the hull vertices.
    psi, values = random_pool(K=300, d=2, seed=6)
    b = 4
    index, pts = top_psi(psi, values, 20 * b)
    hull = sorted(ConvexHull(pts).vertices.tolist())
    chosen = select("boundary_medoids", psi, values, b).tolist()
    vertex_index = [index[v] for v in hull]
    brute_force_medoid_check(pts[hull], [vertex_index.index(c) for c in chosen])


def test_boundary_fallback_fewer_vertices_than_b_fills_with_the_best_others():
    # A triangle of low-valued corners around interior points: 3 vertices, b = 5.
    corners = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]])
    inner = torch.tensor([[1.0, 1.0], [1.5, 0.5], [0.5, 2.0], [1.2, 1.7], [0.7, 0.6]])
    psi = torch.cat([inner, corners])
    values = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.5, 0.1, 0.2, 0.3])
    chosen = select("boundary_medoids", psi, values, 5).tolist()
    # vertices in shortlist order (by value: 7, 6, 5), then the two best interior points
    assert chosen == [7, 6, 5, 0, 1]


def test_boundary_fallback_d1_takes_the_end_points_then_the_best():
    psi, values = random_pool(K=100, d=1, seed=9)
    index, pts = top_psi(psi, values, 40)
    ends = {index[int(np.argmin(pts[:, 0]))], index[int(np.argmax(pts[:, 0]))]}
    chosen = select("boundary_medoids", psi, values, 2).tolist()  # B = 40
    assert set(chosen) == ends
    chosen = select("boundary_medoids", psi, values, 4, prefilter=40).tolist()
    assert set(chosen[:2]) == ends
    assert chosen[2:] == [i for i in index if i not in ends][:2]


def test_boundary_degenerate_flat_points_use_the_lower_dimensional_hull():
    # 3-D points that all lie in the plane z = 0.5: qhull fails; the result is a vertex of the 2-D hull.
    psi, values = random_pool(K=200, d=3, seed=10)
    psi[:, 2] = 0.5
    b = 5
    index, pts = top_psi(psi, values, 20 * b)
    with pytest.raises(Exception, match="(?i)qhull|flat|simplex"):
        ConvexHull(pts)
    vertices = {index[v] for v in ConvexHull(pts[:, :2]).vertices}
    assert len(vertices) >= b
    positions, method = hull_vertices(torch.from_numpy(pts))
    assert method == "support"
    assert {index[p] for p in positions.tolist()} <= vertices
    assert set(select("boundary_medoids", psi, values, b).tolist()) <= vertices


def test_boundary_too_few_points_for_qhull():
    # B = 3 points in d = 4 (qhull needs d + 1): all three are vertices of their (flat) hull.
    psi, values = random_pool(K=20, d=4, seed=12)
    chosen = select("boundary_medoids", psi, values, 3, prefilter=3)
    assert sorted(chosen.tolist()) == sorted(reference_top(values, 3))


# --------------------------------------------------------------------------- dpp


def brute_force_dpp(
    psi: torch.Tensor, values: torch.Tensor, b: int, B: int, gamma: float, bandwidth: float | None
) -> list[int]:
    """Greedy MAP by trying every candidate with torch.logdet (the kernel built independently)."""
    index = reference_top(values, B)
    x = psi[index].double().numpy()
    q = np.maximum(values[index].double().numpy(), 1e-12) ** gamma
    sq = ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    if bandwidth is None:
        nn = np.sqrt(np.where(np.eye(B, dtype=bool), np.inf, sq).min(1))
        bandwidth = float(np.median(nn))
    L = torch.from_numpy(q[:, None] * np.exp(-sq / (2 * bandwidth**2)) * q[None, :])
    chosen: list[int] = []
    for _ in range(b):
        scores = [
            (torch.logdet(L[np.ix_(chosen + [c], chosen + [c])]).item(), -c)
            for c in range(B)
            if c not in chosen
        ]
        chosen.append(-max(scores)[1])
    return [index[c] for c in chosen]


@pytest.mark.parametrize("gamma", [0.0, 1.0, 2.5])
@pytest.mark.parametrize("bandwidth", [None, 0.8])
@pytest.mark.parametrize("seed", range(3))
def test_dpp_matches_brute_force_greedy_logdet(gamma, bandwidth, seed):
    psi, values = random_pool(K=100, d=3, seed=seed)
    got = select("dpp", psi, values, 6, prefilter=30, gamma=gamma, bandwidth=bandwidth)
    assert got.tolist() == brute_force_dpp(psi, values, 6, 30, gamma, bandwidth)


@pytest.mark.parametrize("gamma", [0.0, 0.3, 1.0, 4.0])
def test_dpp_first_pick_is_the_top_query(gamma):
    psi, values = random_pool(K=500, d=4, seed=13)
    chosen = select("dpp", psi, values, 8, gamma=gamma)
    assert int(chosen[0]) == int(values.argmax())


def test_dpp_is_more_diverse_than_greedy_and_gamma_trades_quality():
    psi, values = random_pool(K=2000, d=4, seed=14)
    values = values + 2.0 * (psi[:, 0] > 0.8)  # the best queries are crowded in one corner

    def min_pair_distance(idx):
        return torch.pdist(psi[idx]).min().item()

    greedy = select("greedy", psi, values, 10)
    diverse = select("dpp", psi, values, 10, gamma=0.0, bandwidth=1.0)
    quality = select("dpp", psi, values, 10, gamma=20.0, bandwidth=1.0)
    assert min_pair_distance(diverse) > min_pair_distance(greedy)
    assert values[quality].mean() > values[diverse].mean()


def test_dpp_singular_kernel_fills_with_the_best_remaining():
    # Only two distinct points: after two picks every gain is 0, the rest are the best remaining.
    psi = torch.tensor([[0.0, 0.0], [1.0, 1.0]]).repeat(5, 1)  # indices alternate between the points
    values = torch.linspace(1.0, 0.1, 10)
    assert select("dpp", psi, values, 5, bandwidth=0.5).tolist() == [0, 1, 2, 3, 4]


def test_dpp_rejects_bad_options():
    psi, values = random_pool(K=50, d=2)
    with pytest.raises(ValueError, match="gamma"):
        select("dpp", psi, values, 3, gamma=-1.0)
    with pytest.raises(ValueError, match="bandwidth"):
        select("dpp", psi, values, 3, bandwidth=0.0)


def test_dpp_handles_non_positive_values():
    psi, values = random_pool(K=200, d=3, seed=15)
    values = values - 0.5  # half negative: clamped to the positive floor
    chosen = select("dpp", psi, values, 10)
    assert_valid(chosen, 10, values)
    assert int(chosen[0]) == int(values.argmax())


# --------------------------------------------------------------------------- random


def test_random_is_reproducible_under_a_seed():
    psi, values = random_pool(K=500, d=4)
    a = select("random", psi, values, 10, generator=torch.Generator().manual_seed(42))
    b = select("random", psi, values, 10, generator=torch.Generator().manual_seed(42))
    c = select("random", psi, values, 10, generator=torch.Generator().manual_seed(43))
    assert a.tolist() == b.tolist()
    assert a.tolist() != c.tolist()
    assert select("random", psi, values, 10).tolist() == select("random", psi, values, 10).tolist()


def test_random_is_uniform_over_the_non_excluded():
    psi, values = random_pool(K=20, d=2)
    values[:4] = -math.inf
    g = torch.Generator().manual_seed(0)
    counts = torch.zeros(20)
    draws = 2000
    for _ in range(draws):
        counts[select("random", psi, values, 4, generator=g)] += 1
    assert counts[:4].sum() == 0
    freq = counts[4:] / draws  # each of the 16 should be chosen with probability 4 / 16
    assert bool(((freq - 0.25).abs() < 0.04).all()), freq  # binomial sd ~ 0.0097: a 4-sigma band


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("method", METHODS)
def test_errors_name_the_problem(method):
    psi, values = random_pool(K=500, d=3)
    with pytest.raises(ValueError, match=re.escape("batch size b=600 is larger than the pool (500 queries")):
        select(method, psi, values, 600)
    excl = values.clone()
    excl[:450] = -math.inf
    with pytest.raises(
        ValueError, match=re.escape("b=60 is larger than the pool (50 queries; 450 of the 500")
    ):
        select(method, psi, excl, 60)
    for bad_b in (0, -3, 2.0, True):
        with pytest.raises(ValueError, match="positive integer"):
            select(method, psi, values, bad_b)
    with pytest.raises(ValueError, match=re.escape("prefilter B=5 is smaller than the batch size b=10")):
        select(method, psi, values, 10, prefilter=5)
    bad = psi.clone()
    bad[3, 1] = math.nan
    with pytest.raises(ValueError, match="psi holds 1 NaN or infinite"):
        select(method, bad, values, 5)
    bad[3, 1] = math.inf
    bad[4, 0] = -math.inf
    with pytest.raises(ValueError, match="psi holds 2 NaN or infinite"):
        select(method, bad, values, 5)
    bad_values = values.clone()
    bad_values[[1, 2]] = math.nan
    with pytest.raises(ValueError, match="values hold 2 NaN"):
        select(method, psi, bad_values, 5)
    bad_values[[1, 2]] = math.inf
    with pytest.raises(ValueError, match=r"values hold 2 \+inf"):
        select(method, psi, bad_values, 5)
    with pytest.raises(ValueError, match=re.escape("values must have shape (500,)")):
        select(method, psi, values[:-1], 5)


@pytest.mark.parametrize("method", ["boundary_medoids", "dpp", "medoids", "successive_elimination"])
def test_prefilter_larger_than_the_pool_clamps_with_a_warning(method):
    psi, values = random_pool(K=100, d=3, seed=1)
    values[:30] = -math.inf
    with pytest.warns(
        UserWarning, match=re.escape("prefilter B=200 is larger than the pool (70 non-excluded")
    ):
        clamped = select(method, psi, values, 5, prefilter=200)
    assert clamped.tolist() == select(method, psi, values, 5, prefilter=70).tolist()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the default B = 20 b = 100 clamps silently
        default = select(method, psi, values, 5)
    assert default.tolist() == clamped.tolist()


@pytest.mark.parametrize("method", ["greedy", "random"])
def test_selectors_without_a_shortlist_do_not_warn(method):
    psi, values = random_pool(K=100, d=3, seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        select(method, psi, values, 5, prefilter=1000)


def test_float64_and_float32_inputs_agree():
    psi, values = random_pool(K=300, d=3, seed=3)
    for method in METHODS:
        a = select(method, psi, values, 6)
        b = select(method, psi.double(), values.double(), 6)
        assert a.tolist() == b.tolist(), method
