"""Polytopic inner approximation of the terminal ellipsoid: containment, volume, shape, determinism, errors."""
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, HalfspaceIntersection

from rti_qih import polytope as poly
from rti_qih.polytope import Polytope, inner_polytope, max_level_on_vertices, roundness

# docs/design.md §1: the printed terminal matrices (28a, misprint corrected) and (29a); levels of the robot.
P_A = np.array([[2.1960, 2.1613, 0, 0], [2.1613, 4.7463, 0, 0], [0, 0, 1.0642, 0.3162], [0, 0, 0.3162, 0.3365]])
P_B = np.array([[44.9619, 48.8059, 0, 0], [48.8059, 96.0076, 0, 0], [0, 0, 2.0011, 0.6200], [0, 0, 0.6200, 0.4978]])
ROBOT = [(P_A, 2.95), (P_B, 2.1)]
METHODS = ["tangent", "hull", "product"]


def ellipsoid_volume(P, alpha):
    n = P.shape[0]
    return math.pi ** (n / 2) / math.gamma(n / 2 + 1) * alpha ** (n / 2) / math.sqrt(np.linalg.det(P))


def assert_inside(p: Polytope, P, alpha):
    """Independent containment check: the vertices of H x <= h, enumerated again here, lie in the ellipsoid
    and satisfy H v <= h."""
    V = HalfspaceIntersection(np.hstack([p.H, -p.h[:, None]]), np.zeros(P.shape[0])).intersections
    # levels in extended precision: in doubles v'Pv has round-off ~1e-16 cond(P), too coarse for 1e-12
    Vl, Pl = V.astype(np.longdouble), np.asarray(P, dtype=np.longdouble)
    levels = np.einsum("ki,ij,kj->k", Vl, Pl, Vl)
    assert levels.max() <= alpha * (1 + 1e-12)
    assert max_level_on_vertices(P, p.vertices) <= alpha * (1 + 1e-12)
    assert np.all(p.h > 0)
    assert p.contains(p.vertices).all()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("P,alpha", ROBOT, ids=["A", "B"])
def test_robot_polytopes_inside_and_touching(P, alpha, method):
    p = inner_polytope(P, alpha, facets=32, method=method, mc_samples=20_000)
    assert_inside(p, P, alpha)
    # Not needlessly small: the construction scales until the farthest vertex touches the ellipsoid.
    assert max_level_on_vertices(P, p.vertices) >= alpha * (1 - 1e-9)
    assert p.method == method
    assert np.allclose(np.linalg.norm(p.H, axis=1), 1.0)


def test_default_is_tangent_32_with_volume_and_roundness_thresholds():
    """Default (tangent, 32 facets) on P_A, alpha = 2.95.

    Thresholds: the exact volume ratio (hull of the vertices) is 0.582 and the roundness 0.793.  The
    bounds 0.55 / 0.78 sit between that and the next-best alternatives at the same facet count (the
    product of two 16-gons: 0.475 / 0.694; plain repulsion without the covering step: ~0.49-0.51 / 0.76),
    so a regression in the point spreading fails here.  The 24-cell (24 tangent facets, 0.405) is beaten too.
    """
    p = inner_polytope(P_A, 2.95)
    assert (p.method, p.facets) == ("tangent", 32)
    exact = ConvexHull(p.vertices).volume / ellipsoid_volume(P_A, 2.95)
    assert exact > 0.55
    assert abs(p.volume_ratio - exact) < 4 * p.volume_ratio_se + 1e-12
    assert 0 < p.volume_ratio_se < 0.002
    assert roundness(P_A, 2.95, p) > 0.78
    p24 = inner_polytope(P_A, 2.95, facets=24, mc_samples=20_000)
    assert p24.volume_ratio > 0.405 + 4 * p24.volume_ratio_se


@pytest.mark.parametrize("P,alpha", ROBOT, ids=["A", "B"])
def test_volume_ratio_grows_with_facets_and_mc_matches_exact(P, alpha):
    ratios = []
    for nf in (8, 16, 32, 48):
        p = inner_polytope(P, alpha, facets=nf, mc_samples=50_000)
        exact = ConvexHull(p.vertices).volume / ellipsoid_volume(P, alpha)
        assert abs(p.volume_ratio - exact) < 4 * p.volume_ratio_se
        ratios.append(exact)
    assert ratios == sorted(ratios) and ratios[0] > 0.2 and ratios[-1] > 0.65


def test_ratio_is_affine_invariant_between_A_and_B():
    """P_A and P_B give the same polytope in whitened coordinates, hence the same ratio and roundness."""
    a = inner_polytope(P_A, 2.95, facets=32, mc_samples=10_000)
    b = inner_polytope(P_B, 2.1, facets=32, mc_samples=10_000)
    assert a.volume_ratio == pytest.approx(b.volume_ratio, abs=3e-4)  # same samples up to round-off
    assert roundness(P_A, 2.95, a) == pytest.approx(roundness(P_B, 2.1, b), rel=1e-9)


@pytest.mark.parametrize("method,nf", [("tangent", 5), ("tangent", 17), ("tangent", 32), ("product", 6),
                                       ("product", 13), ("product", 32)])
def test_facets_parameter_is_honoured_exactly(method, nf):
    p = inner_polytope(P_A, 2.95, facets=nf, method=method, mc_samples=1000)
    assert p.facets == nf == p.H.shape[0] == p.h.shape[0]
    assert_inside(p, P_A, 2.95)


@pytest.mark.parametrize("nf", [5, 16, 32, 64])
def test_hull_facets_at_most_requested_and_all_vertices_on_boundary(nf):
    p = inner_polytope(P_B, 2.1, facets=nf, method="hull", mc_samples=1000)
    assert 5 <= p.facets <= nf
    levels = np.einsum("ki,ij,kj->k", p.vertices, P_B, p.vertices)
    np.testing.assert_allclose(levels, 2.1, rtol=1e-9)


def test_product_reaches_only_half_the_level_along_a_block():
    """The product keeps each 2x2 block at level alpha/2: roundness <= 1/sqrt(2); tangent goes further."""
    prod = inner_polytope(P_A, 2.95, facets=32, method="product", mc_samples=1000)
    tan = inner_polytope(P_A, 2.95, facets=32, method="tangent", mc_samples=1000)
    assert roundness(P_A, 2.95, prod) <= 1 / math.sqrt(2) + 1e-12
    assert roundness(P_A, 2.95, tan) > 0.75
    # the block-(x1, x2) vertices of the product all have level exactly alpha/2
    V = prod.vertices[:, :2]
    np.testing.assert_allclose(np.einsum("ki,ij,kj->k", V, P_A[:2, :2], V), 2.95 / 2, rtol=1e-9)


def test_roundness_is_the_largest_inscribed_ellipsoid_scale():
    p = inner_polytope(P_A, 2.95, facets=16, mc_samples=1000)
    s = roundness(P_A, 2.95, p)
    rng = np.random.default_rng(3)
    d = rng.standard_normal((20_000, 4))
    w, V = np.linalg.eigh(P_A)
    boundary = math.sqrt(2.95) * (d / np.linalg.norm(d, axis=1, keepdims=True)) @ ((V / np.sqrt(w)) @ V.T)
    assert p.contains(boundary * s * (1 - 1e-9)).all()
    assert not p.contains(boundary * s * 1.01).all()


def test_contains_consistent_with_vertices():
    p = inner_polytope(P_B, 2.1, facets=24, mc_samples=1000)
    assert p.contains(p.vertices).all()
    assert not p.contains(p.vertices * 1.001).any()  # 0 strictly inside, each vertex on the boundary
    rng = np.random.default_rng(0)
    lam = rng.dirichlet(np.ones(len(p.vertices)), size=500)
    assert p.contains(lam @ p.vertices).all()  # convex combinations stay inside
    assert p.contains(np.zeros(4)) and p.contains(np.zeros((2, 3, 4))).shape == (2, 3)


def test_deterministic():
    a = inner_polytope(P_A, 2.95, facets=20, mc_samples=5000, seed=7)
    poly._spread_points_cached.cache_clear()
    b = inner_polytope(P_A, 2.95, facets=20, mc_samples=5000, seed=7)
    for field in ("H", "h", "vertices"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
    assert (a.volume_ratio, a.volume_ratio_se) == (b.volume_ratio, b.volume_ratio_se)
    c = inner_polytope(P_A, 2.95, facets=20, mc_samples=5000, seed=8)
    assert c.volume_ratio != a.volume_ratio  # the seed drives the Monte Carlo samples
    assert not a.H.flags.writeable


def test_max_level_on_vertices():
    V = np.array([[1.0, 0, 0, 0], [0, 0, 0, 2.0]])
    assert max_level_on_vertices(P_A, V) == pytest.approx(max(2.1960, 4 * 0.3365))
    with pytest.raises(ValueError, match="vertices"):
        max_level_on_vertices(P_A, np.zeros((3, 2)))


@pytest.mark.parametrize("kwargs,match", [
    (dict(P=[[1.0, 0.1], [0.0, 1.0]]), "P: expected a symmetric"),
    (dict(P=[[1.0, 0.0], [0.0, -1.0]]), "P: expected a positive definite"),
    (dict(P=np.zeros((2, 2))), "P: expected a positive definite"),
    (dict(P=np.eye(3)[:2]), "P: expected a square"),
    (dict(P=[[2.0]]), "P: expected a square"),
    (dict(P=[[1.0, np.nan], [np.nan, 1.0]]), "P: expected finite"),
    (dict(alpha=0.0), "alpha"),
    (dict(alpha=-1.0), "alpha"),
    (dict(alpha=math.inf), "alpha"),
    (dict(alpha=math.nan), "alpha"),
    (dict(facets=4), r"facets: at least n \+ 1 = 5"),
    (dict(facets=0), "facets"),
    (dict(method="sphere"), "method: expected one of"),
    (dict(method="product", facets=5), "facets: method='product'"),
    (dict(P=np.eye(4) + 0.1, method="product"), "P: method='product' needs a block-diagonal P"),
    (dict(P=np.diag([1.0, 2.0, 3.0]), method="product", facets=7), "box of exactly 6"),
    (dict(seed=-1), "seed"),
    (dict(mc_samples=0), "mc_samples"),
])
def test_bad_input(kwargs, match):
    args = dict(P=P_A, alpha=2.95, facets=8, mc_samples=100)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        inner_polytope(**args)


@st.composite
def ellipsoids(draw):
    n = draw(st.integers(2, 4))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    log_eig = draw(st.lists(st.floats(-3, 3), min_size=n, max_size=n))  # condition numbers up to 1e6
    if draw(st.booleans()):  # block-diagonal P with a 2x2 leading block (for the product construction)
        P = np.zeros((n, n))
        P[:2, :2] = Q[:2, :2] @ np.diag(10.0 ** np.array(log_eig[:2])) @ Q[:2, :2].T + 1e-3 * np.eye(2)
        P[2:, 2:] = np.diag(10.0 ** np.array(log_eig[2:]))
    else:
        P = Q @ np.diag(10.0 ** np.array(log_eig)) @ Q.T
    P = 0.5 * (P + P.T)
    alpha = draw(st.floats(1e-3, 1e3))
    facets = draw(st.sampled_from([n + 1, 2 * n, 4 * n]))
    method = draw(st.sampled_from(["tangent", "hull"] + (["product"] if n >= 3 and P[0, 2:].any() == 0 else [])))
    return P, alpha, facets, method


@settings(max_examples=40, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ellipsoids())
def test_random_ellipsoids_polytope_inside(case):
    P, alpha, facets, method = case
    try:
        p = inner_polytope(P, alpha, facets=facets, method=method, mc_samples=500)
    except ValueError as err:  # product with too few facets for its blocks is rejected, never mis-built
        assert method == "product" and "facets" in str(err)
        return
    assert_inside(p, P, alpha)
    assert max_level_on_vertices(P, p.vertices) >= alpha * (1 - 1e-9)
    if method != "hull":
        assert p.facets == facets
    else:
        assert p.facets <= facets
