"""Boundary medoid selection: K-medoids over the shortlist points on its convex hull.

Which points count as "on the boundary" depends on the dimension d of psi:

- ``d == 1``: the hull of points on a line is the segment between the smallest and the
  largest; its vertices are those two points (the lower position among equal ones).
- ``2 <= d <= exact_max_dim`` (default 5): the exact hull vertices from
  ``scipy.spatial.ConvexHull`` (qhull). Its cost grows steeply with d: cheap up to d = 5 for
  B = 200, an order of magnitude more at d = 6 and far more at d = 8 (timings in
  ``docs/results.md``).
- ``d > exact_max_dim``, or when qhull fails (fewer than d + 1 points, all points in a
  lower-dimensional flat, duplicates only, precision errors): *support points* of
  ``num_directions`` random unit directions u (plus the 2 d coordinate directions +-e_i):
  for each u the point maximising ``<psi, u>`` (duplicates count once, represented by the
  lowest position; a direction whose maximum two distinct points share is skipped). A
  unique maximiser of a linear function over a finite set is an exposed point, so every
  support point is a true hull vertex, also of a degenerate (flat) hull. Random directions
  find the vertices with large normal cones (the "pointiest", most outward ones) and can
  miss vertices whose normal cone is tiny. That is the trade-off taken on purpose: from
  d = 6 nearly every one of the B points is a vertex (about 150 of 200 uniform points at
  d = 6), so the exact hull no longer restricts much while costing far more; the support
  points keep the selection on the boundary, are vectorised (one ``psi [B, d] @ U [d, D]``
  product and a top-2 per direction, ``D`` directions), and stay cheap (2048 directions find
  about 100 of those 150 vertices).

Fallback: when fewer than b boundary points are found (e.g. d = 1, tiny shortlists, points on
a segment), all of them are taken and the batch is filled up to b with the highest-value
non-boundary shortlist points (best first, ties by lower pool index); no clustering runs then.
With at least b boundary points, K-medoids with b clusters runs over them and returns their
medoids.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..checks import check_integer
from .base import SELECTORS, as_pool_index, pairwise_distances, shortlist
from .clustering import DEFAULT_MAX_ITER, kmedoids

DEFAULT_EXACT_MAX_DIM = 5
DEFAULT_NUM_DIRECTIONS = 2048
DEFAULT_DIRECTION_SEED = 0
SUPPORT_GAP = 1e-9  # relative gap between the two best scores for a direction to count


def support_points(points: Tensor, num_directions: int, generator: torch.Generator | None = None) -> Tensor:
    """Positions of the points that are the unique maximiser of ``<point, u>`` for some u.

    The directions are the 2 d signed coordinate axes plus ``num_directions`` directions
    drawn uniformly on the unit sphere with ``generator`` (on the generator's device; None
    uses a fresh CPU generator seeded with 0). Duplicate points count as one (the lowest
    position represents them). A direction whose maximum is shared by two distinct points
    (a face or an edge orthogonal to u, e.g. a coordinate axis orthogonal to a flat point set)
    is skipped: its first maximiser need not be a vertex. So every returned point is a vertex
    (an exposed point) of the convex hull of ``points``.

    Args:
        points: ``[n, d]`` floating tensor, ``n >= 1``.
        num_directions: number of random directions, ``>= 0``.
        generator: randomness for the directions.

    Returns:
        ``LongTensor [v]`` of distinct positions, ascending, on ``points.device``.
    """
    check_integer(num_directions, "num_directions", low=0)
    n, d = points.shape
    device = points.device
    x = points.to(torch.float64)
    unique, inverse = torch.unique(x, dim=0, return_inverse=True)
    first = torch.full((unique.shape[0],), n, dtype=torch.long, device=device)
    first = first.scatter_reduce(0, inverse, torch.arange(n, device=device), reduce="amin")
    if unique.shape[0] == 1:
        return first
    if generator is None:
        generator = torch.Generator().manual_seed(DEFAULT_DIRECTION_SEED)
    random_dirs = torch.randn(
        d, num_directions, generator=generator, device=generator.device, dtype=torch.float64
    )
    random_dirs = random_dirs.to(device)
    random_dirs = random_dirs / random_dirs.norm(dim=0, keepdim=True).clamp_min(1e-300)
    eye = torch.eye(d, dtype=torch.float64, device=device)
    directions = torch.cat([eye, -eye, random_dirs], dim=1)  # [d, D]
    scores = unique @ directions  # [u, D]
    top = torch.topk(scores, 2, dim=0)
    spread = top.values[0] - scores.min(dim=0).values
    exposed = top.values[0] - top.values[1] > SUPPORT_GAP * spread
    return torch.unique(first[top.indices[0][exposed]])


def hull_vertices(
    points: Tensor,
    *,
    exact_max_dim: int = DEFAULT_EXACT_MAX_DIM,
    num_directions: int = DEFAULT_NUM_DIRECTIONS,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, str]:
    """Positions of convex-hull vertices of ``points`` (see the module docstring for the rule).

    Args:
        points: ``[n, d]`` floating tensor (finite).
        exact_max_dim: largest d for which the exact qhull hull is computed.
        num_directions: random directions of the support-point method.
        generator: randomness for the support-point directions.

    Returns:
        ``(positions, method)``: ``LongTensor [v]`` ascending distinct positions on
        ``points.device`` and the method used: ``"segment"`` (d = 1), ``"qhull"`` or
        ``"support"``.
    """
    n, d = points.shape
    if d == 1:
        column = points[:, 0]
        ends = torch.stack([torch.argmin(column), torch.argmax(column)])
        return torch.unique(ends), "segment"
    if d <= exact_max_dim:
        from scipy.spatial import ConvexHull, QhullError

        try:
            hull = ConvexHull(points.detach().to("cpu", torch.float64).numpy())
        except (QhullError, ValueError):
            pass
        else:
            vertices = torch.as_tensor(hull.vertices, dtype=torch.long).sort().values
            return vertices.to(points.device), "qhull"
    return support_points(points, num_directions, generator), "support"


@SELECTORS.register("boundary_medoids")
def boundary_medoid_selection(
    psi: Tensor,
    values: Tensor,
    b: int,
    *,
    prefilter: int | None = None,
    generator: torch.Generator | None = None,
    exact_max_dim: int = DEFAULT_EXACT_MAX_DIM,
    num_directions: int = DEFAULT_NUM_DIRECTIONS,
    max_iter: int = DEFAULT_MAX_ITER,
) -> Tensor:
    """Boundary medoid selection: K-medoids over the top-B points on their convex hull.

    The top ``B`` queries (ties: lower pool index first) are restricted to the vertices of
    the convex hull of their ``psi``: exact (qhull) for ``2 <= d <= exact_max_dim``, the two
    end points for d = 1, and support points of random directions for larger d or when
    qhull fails on a degenerate set (details and the reasons in the module docstring of
    :mod:`torchpref.selectors.boundary`). With ``v >= b`` vertices, K-medoids with ``b``
    clusters over them returns ``b`` medoids (all hull vertices). With ``v < b`` the batch
    is all ``v`` vertices, then the best non-vertex shortlist queries up to ``b``.

    Args:
        psi: ``[K, d]`` feature differences (floating, finite).
        values: ``[K]`` objective values, higher is better; ``-inf`` entries are excluded.
        b: batch size, ``1 <= b <=`` number of non-excluded queries.
        prefilter: ``B`` (default ``20 b``), see :mod:`torchpref.selectors.base`.
        generator: randomness for the support-point directions (only used when they are);
            None uses a fresh generator seeded with 0.
        exact_max_dim: largest d for the exact hull.
        num_directions: random directions for the support points.
        max_iter: cap on the alternating K-medoids rounds.

    Returns:
        ``LongTensor [b]`` of distinct pool indices on ``psi.device``: medoids in cluster
        order, or (fallback) the vertices in shortlist order followed by the fill-up.
    """
    short = shortlist(psi, values, b, prefilter)
    vertices, _ = hull_vertices(
        short.psi, exact_max_dim=exact_max_dim, num_directions=num_directions, generator=generator
    )
    if vertices.shape[0] < b:
        is_vertex = torch.zeros(short.size, dtype=torch.bool, device=vertices.device)
        is_vertex[vertices] = True
        rest = torch.nonzero(~is_vertex).squeeze(1)[: b - vertices.shape[0]]
        return as_pool_index(torch.cat([vertices, rest]), short)
    boundary = short.psi[vertices]
    medoids, _ = kmedoids(pairwise_distances(boundary), b, max_iter=max_iter)
    return as_pool_index(vertices[medoids], short)
