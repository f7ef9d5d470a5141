"""Polytopic inner approximation H x <= h of the terminal ellipsoid {x : x' P x <= alpha}.

The QP cannot hold the quadratic terminal constraint x(T_p)' P x(T_p) <= alpha of the region (7), so
it holds a polytope inside it; every row of H is a QP row, so the facet count is a parameter.
Constructions (all work in the whitened coordinates y = P^(1/2) x / sqrt(alpha), where the ellipsoid
is the unit ball, and map back):

- ``"tangent"`` (default): facets tangent to the ball at ``facets`` well-spread unit vectors, then
  scaled by 1/R so that the farthest vertex (at radius R) touches the sphere.  The unit vectors are
  optimised for covering (they minimise R), so the facets and vertices sit evenly around the
  ellipsoid in the P-metric.  Exactly ``facets`` rows.
- ``"hull"``: the convex hull of m well-spread boundary points (all vertices on the ellipsoid).  A hull
  of m points in n dimensions has many more facets than points (about 4-5 m in 4-D), so the facet
  count is not directly controllable: m is the largest count whose hull has at most ``facets`` facets.
- ``"product"``: for a block-diagonal P, the product of one inner tangent polytope per diagonal block
  (a regular polygon for a 2x2 block), block j inscribed in its block ellipsoid of level alpha d_j / n
  (d_j the block size; this split maximises the volume; the block levels sum to alpha so every vertex
  touches).  Exactly ``facets`` rows.  Its volume ratio is bounded by that of the product of the block
  balls (1/2 for two 2-D blocks) and it reaches only sqrt(d_j / n) of the ellipsoid along each block.

Containment is verified for every construction: the vertices of H x <= h are enumerated
(scipy.spatial.HalfspaceIntersection) and max v' P v <= alpha (1 + 1e-12) is checked, else RuntimeError.
See docs/polytope.md for the trade-off table (facets vs volume ratio) on the robot's P_A and P_B.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, HalfspaceIntersection

from rti_qih.validation import as_finite_array, positive_float, positive_int, symmetric_matrix

METHODS = ("tangent", "hull", "product")
DEFAULT_METHOD = "tangent"
DEFAULT_FACETS = 32  # docs/design.md §6: QP latency is flat up to about 32 facets and grows steeply beyond
DEFAULT_MC_SAMPLES = 200_000  # standard error of the volume ratio <= 0.0012
CONTAINMENT_RTOL = 1e-12

_SAFETY = 1.0 - 1e-14  # the scaled polytope sits this fraction inside the touching one (round-off)
_REPULSION_ITERS = 300
_COVERING_ITERS = 100  # R stops improving after ~80 steps for m <= 64 in 4-D
_COVERING_PATIENCE = 20  # stop after this many steps without improvement
_STARTS_SMALL = 4  # multistarts of the covering optimisation when m <= 64 (local minima differ by ~10 %)


@dataclass(frozen=True)
class Polytope:
    """Polytope {x : H x <= h} inside the ellipsoid {x : x' P x <= alpha}, x in the units of P.

    H (nf, n): facet normals, each row of unit Euclidean norm.  h (nf,): offsets, h > 0 (0 strictly
    inside).  vertices (nv, n): the vertex enumeration of H x <= h.  method: the construction.
    volume_ratio: vol(polytope) / vol(ellipsoid) by Monte Carlo on uniform samples of the ellipsoid
    (fixed seed); volume_ratio_se: its standard error sqrt(p (1 - p) / samples).
    """

    H: np.ndarray
    h: np.ndarray
    vertices: np.ndarray
    method: str
    volume_ratio: float
    volume_ratio_se: float

    @property
    def facets(self) -> int:
        """Number of rows of H (the QP pays one constraint row per facet)."""
        return int(self.H.shape[0])

    def contains(self, x, tol: float = 1e-9) -> np.ndarray:
        """Boolean array (...) : H x <= h (1 + tol) for x of shape (..., n)."""
        x = as_finite_array(x, "x", (..., self.H.shape[1]))
        return np.all(x @ self.H.T <= self.h * (1.0 + tol), axis=-1)


def max_level_on_vertices(P, vertices) -> float:
    """max_v v' P v over the rows of vertices (nv, n): the polytope lies in {x' P x <= alpha} iff this <= alpha."""
    P = np.asarray(P, dtype=float)
    V = as_finite_array(vertices, "vertices", (..., P.shape[0]))
    V = V.reshape(-1, P.shape[0])
    if V.shape[0] == 0:
        raise ValueError("vertices: expected at least one vertex")
    # Extended precision: in doubles the round-off of v'Pv is ~1e-16 |v|^2 |P|, i.e. 1e-16 cond(P)
    # relative, which would swamp the 1e-12 containment tolerance for ill-conditioned P.
    Vl, Pl = V.astype(np.longdouble), P.astype(np.longdouble)
    return float(np.max(np.einsum("ki,ij,kj->k", Vl, Pl, Vl)))


def roundness(P, alpha, polytope: Polytope) -> float:
    """Largest s with {x' P x <= s^2 alpha} inside the polytope: the fraction of the ellipsoid the polytope
    reaches in its worst direction (1 for the ellipsoid itself; the inradius/circumradius in the P-metric
    when the vertices touch).  s = min_i h_i / sqrt(alpha H_i P^-1 H_i')."""
    P = check_ellipsoid_matrix(P)
    alpha = _check_alpha(alpha)
    support = np.sqrt(alpha * np.einsum("ij,ij->i", polytope.H, np.linalg.solve(P, polytope.H.T).T))
    return float(np.min(polytope.h / support))


#: Memory of the pairwise differences that spread the facet normals (facets^2 n doubles).
MAX_SPREAD_BYTES = 1 << 30


def max_facets(n: int) -> int:
    """The most facets :func:`inner_polytope` builds in n dimensions (see MAX_SPREAD_BYTES)."""
    return math.isqrt(MAX_SPREAD_BYTES // (8 * n))


def inner_polytope(P, alpha, facets=None, method=None, seed=0, mc_samples=DEFAULT_MC_SAMPLES) -> Polytope:
    """Polytope H x <= h contained in {x : x' P x <= alpha} (verified on its vertices).

    P (n, n) symmetric positive definite, n >= 2; alpha > 0 the level.  facets: number of rows of H
    (default 32; at least n + 1; for "hull" an upper bound).  method: "tangent" (default), "hull" or
    "product" (block-diagonal P only).  seed: fixes the spread points and the Monte Carlo samples, so
    the same inputs give the identical polytope.  mc_samples: samples for the volume ratio.
    """
    P = check_ellipsoid_matrix(P)
    alpha = _check_alpha(alpha)
    n = P.shape[0]
    method = DEFAULT_METHOD if method is None else method
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(repr(m) for m in METHODS)}, got {method!r}")
    facets = DEFAULT_FACETS if facets is None else positive_int(facets, "facets")
    if facets < n + 1:
        raise ValueError(f"facets: at least n + 1 = {n + 1} half-spaces are needed to bound a polytope "
                         f"in {n} dimensions, got {facets}")
    if facets > max_facets(n):
        raise ValueError(f"facets: at most {max_facets(n)} in {n} dimensions (spreading the normals takes "
                         f"facets^2 n doubles, limit {MAX_SPREAD_BYTES >> 30} GiB), got {facets}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    mc_samples = positive_int(mc_samples, "mc_samples")

    S, _ = _sqrt_and_inverse_sqrt(P)
    if method == "tangent":
        D, _ = _spread_points(facets, n, int(seed))
        H0, h0 = D @ S, np.ones(facets)
    elif method == "hull":
        H0, h0 = _hull_halfspaces(facets, n, int(seed), S)
    else:
        H0, h0 = _product_halfspaces(P, facets, int(seed))
    H0, h0 = _normalise_rows(H0, h0 * math.sqrt(alpha))

    # Scale to touch: h <- h sqrt(alpha / max v'Pv) over the enumerated vertices, then verify on the
    # vertices of the scaled polytope (enumerated again); one more pass absorbs round-off of the first.
    H, h = H0, h0
    level = max_level_on_vertices(P, _vertices(H, h))
    for _ in range(3):
        h = h * (math.sqrt(alpha / level) * _SAFETY)
        vertices = _vertices(H, h)
        level = max_level_on_vertices(P, vertices)
        if level <= alpha * (1.0 + CONTAINMENT_RTOL):
            break
    else:
        raise RuntimeError(f"containment check failed: a vertex has x'Px = {level!r} > alpha = {alpha!r}")

    ratio, se = _volume_ratio(H, h, P, alpha, mc_samples, int(seed))
    for arr in (H, h, vertices):
        arr.setflags(write=False)
    return Polytope(H=H, h=h, vertices=vertices, method=method, volume_ratio=ratio, volume_ratio_se=se)


# --- input checks ---------------------------------------------------------------------------------

def check_ellipsoid_matrix(P) -> np.ndarray:
    """P as a float (n, n) symmetric positive-definite matrix, n >= 2; TypeError/ValueError naming P."""
    try:
        arr = np.asarray(P, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"P: expected a numeric (n, n) matrix, got {P!r}") from None
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1] or arr.shape[0] < 2:
        raise ValueError(f"P: expected a square (n, n) matrix with n >= 2, got shape {np.shape(P)}")
    return symmetric_matrix(arr, "P", arr.shape[0], "definite")


def _check_alpha(alpha) -> float:
    return positive_float(alpha, "alpha")


# --- geometry -------------------------------------------------------------------------------------

def _sqrt_and_inverse_sqrt(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Symmetric P^(1/2) and P^(-1/2) (block-diagonal when P is)."""
    w, V = np.linalg.eigh(P)
    return (V * np.sqrt(w)) @ V.T, (V / np.sqrt(w)) @ V.T


def _normalise_rows(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norms = np.linalg.norm(H, axis=1)
    return H / norms[:, None], h / norms


def _vertices(H: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Vertices (nv, n) of {H x <= h} (bounded, 0 strictly inside), duplicates of degenerate vertices merged."""
    n = H.shape[1]
    V = HalfspaceIntersection(np.hstack([H, -h[:, None]]), np.zeros(n)).intersections
    scale = float(np.max(np.abs(V)))
    _, keep = np.unique(np.round(V / scale, 9), axis=0, return_index=True)
    V = V[np.sort(keep)]
    # Polish: Qhull's intersections carry round-off amplified by the conditioning of P; re-solve each
    # vertex from its active facets (relative slack < 1e-9, at least the n tightest) by least squares.
    slack = (h[None, :] - V @ H.T) / h[None, :]
    order = np.argsort(slack, axis=1)
    out = np.empty_like(V)
    for k in range(V.shape[0]):
        active = np.union1d(order[k, :n], np.flatnonzero(slack[k] < 1e-9))
        out[k] = np.linalg.lstsq(H[active], h[active], rcond=None)[0]
    return out


def _volume_ratio(H, h, P, alpha, samples, seed) -> tuple[float, float]:
    """Fraction of uniform samples of the ellipsoid inside H x <= h, and its standard error."""
    n = P.shape[0]
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    y = rng.standard_normal((samples, n))
    y *= (rng.random(samples) ** (1.0 / n) / np.linalg.norm(y, axis=1))[:, None]  # uniform in the unit ball
    _, S_inv = _sqrt_and_inverse_sqrt(P)
    x = math.sqrt(alpha) * y @ S_inv  # uniform in the ellipsoid (S_inv symmetric)
    p = float(np.mean(np.all(x @ H.T <= h, axis=1)))
    return p, math.sqrt(p * (1.0 - p) / samples)


# --- well-spread points on the unit sphere ---------------------------------------------------------

@functools.lru_cache(maxsize=256)
def _spread_points_cached(m: int, n: int, seed: int) -> tuple[np.ndarray, float]:
    if n == 1:
        return np.array([[1.0], [-1.0]]), 1.0
    if n == 2:
        t = 2.0 * np.pi * np.arange(m) / m
        return np.column_stack([np.cos(t), np.sin(t)]), 1.0 / math.cos(math.pi / m)
    starts = [_repel(np.random.default_rng(np.random.SeedSequence([seed, 0, m, n, k])).standard_normal((m, n)))
              for k in range(_STARTS_SMALL if m <= 64 else 1)]
    planar = _planar_polygons(m, n)
    if planar is not None:
        starts.append(planar)
    best = None
    for X0 in starts:
        X = _minimise_covering(X0)
        R = float(np.max(_facet_radii(ConvexHull(X))))
        if best is None or R < best[1]:
            best = (X, R)
    return best


def _planar_polygons(m: int, n: int) -> np.ndarray | None:
    """Unit vectors forming regular polygons in the coordinate planes (x1, x2), (x3, x4), ... (with +-e_n
    when n is odd), m shared as evenly as possible: the normals of a duoprism-like polytope, a structured
    start that random starts miss for few facets (for m = 12, n = 4 it beats them by 8 % in R).
    None when m is too small to give every plane a polygon (at least 3 sides)."""
    planes, single = n // 2, n % 2
    rest = m - 2 * single
    if rest < 3 * planes:
        return None
    sides = [rest // planes + (1 if k < rest % planes else 0) for k in range(planes)]
    rows = []
    for k, s in enumerate(sides):
        t = 2.0 * np.pi * np.arange(s) / s
        block = np.zeros((s, n))
        block[:, 2 * k], block[:, 2 * k + 1] = np.cos(t), np.sin(t)
        rows.append(block)
    if single:
        rows.append(np.vstack([np.eye(n)[-1], -np.eye(n)[-1]]))
    return np.vstack(rows)


def _spread_points(m: int, n: int, seed: int) -> tuple[np.ndarray, float]:
    """m unit vectors (m, n) spread on the sphere, and R: the polytope {y : X y <= 1} has its farthest
    vertex at radius R (its covering ratio).  Deterministic in (m, n, seed).  n = 2: the regular m-gon;
    n >= 3: Riesz-energy repulsion from a seeded start, then a minimisation of R, best of a few starts."""
    X, R = _spread_points_cached(m, n, seed)
    return X.copy(), R


def _repel(X: np.ndarray, iters: int = _REPULSION_ITERS) -> np.ndarray:
    """Projected steps on the Riesz (s = 1) energy sum 1/|x_i - x_j| of unit vectors X (m, n)."""
    m, n = X.shape
    X = X / np.linalg.norm(X, axis=1, keepdims=True)
    base = 0.1 * m ** (-1.0 / (n - 1))
    for k in range(iters):
        diff = X[:, None, :] - X[None, :, :]
        d2 = np.einsum("ijk,ijk->ij", diff, diff)
        np.fill_diagonal(d2, np.inf)
        F = np.einsum("ij,ijk->ik", d2 ** -1.5, diff)
        F -= np.einsum("ij,ij->i", F, X)[:, None] * X
        X = X + (base * (1.0 - k / iters) / np.max(np.linalg.norm(F, axis=1))) * F
        X /= np.linalg.norm(X, axis=1, keepdims=True)
    return X


def _facet_radii(hull: ConvexHull) -> np.ndarray:
    """For each facet of conv(X): the radius of the matching vertex of the polar polytope {y : X y <= 1}."""
    return 1.0 / -hull.equations[:, -1]


def _minimise_covering(X: np.ndarray, iters: int = _COVERING_ITERS, q: int = 16) -> np.ndarray:
    """Move unit vectors X (m, n) to reduce R = max vertex radius of {y : X y <= 1}.

    The vertex of facet f of conv(X) (points M_f, (n, n)) is a_f = M_f^-1 1, |a_f|^2 its squared radius;
    normalised projected gradient steps on sum_f |a_f|^(2q) (a smooth max) at fixed combinatorics,
    re-hulling after each step; the step shrinks when R does not improve; the best iterate is returned.
    """
    m, n = X.shape
    hull = ConvexHull(X)
    best_R, best_X = float(np.max(_facet_radii(hull))), X.copy()
    step, stale = 0.05, 0
    for _ in range(iters):
        M = X[hull.simplices]
        Mt = np.transpose(M, (0, 2, 1))
        try:
            a = np.linalg.solve(M, np.ones((M.shape[0], n, 1)))[..., 0]
            lam = np.linalg.solve(Mt, a[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a degenerate (coplanar) simplex of the triangulated hull
            a = np.einsum("fij,fj->fi", np.linalg.pinv(M), np.ones((M.shape[0], n)))
            lam = np.einsum("fij,fj->fi", np.linalg.pinv(Mt), a)
        r2 = np.einsum("fi,fi->f", a, a)
        w = (r2 / np.max(r2)) ** q
        grad = np.zeros_like(X)
        np.add.at(grad, hull.simplices, -2.0 * (w[:, None, None] * lam[:, :, None]) * a[:, None, :])
        grad -= np.einsum("ij,ij->i", grad, X)[:, None] * X
        gmax = float(np.max(np.linalg.norm(grad, axis=1)))
        if gmax == 0.0:
            break
        X = X - (step / gmax) * grad
        X /= np.linalg.norm(X, axis=1, keepdims=True)
        hull = ConvexHull(X)
        R = float(np.max(_facet_radii(hull)))
        if R < best_R * (1.0 - 1e-9):
            best_R, best_X, stale = R, X.copy(), 0
        else:
            step, stale = step * 0.97, stale + 1
            if stale >= _COVERING_PATIENCE:
                break
    return best_X


# --- constructions (in x coordinates, before the final scaling) --------------------------------------

def _hull_facets_of_points(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merged facets (U, c) of conv(X), U y <= c (coplanar simplices of Qhull's triangulation merged)."""
    eq = ConvexHull(X).equations
    U, c = eq[:, :-1], -eq[:, -1]
    _, keep = np.unique(np.round(np.column_stack([U, c]), 9), axis=0, return_index=True)
    keep = np.sort(keep)
    return U[keep], c[keep]


def _hull_halfspaces(facets: int, n: int, seed: int, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hull of the largest number m >= n + 1 of spread points whose hull has at most `facets` facets."""
    U, c = _hull_facets_of_points(_spread_points(n + 1, n, seed)[0])
    for m in range(n + 2, facets + 1):
        U_m, c_m = _hull_facets_of_points(_spread_points(m, n, seed)[0])
        if U_m.shape[0] > facets:
            break
        U, c = U_m, c_m
    return U @ S, c  # u'y <= c with y = S x / sqrt(alpha); the caller multiplies c by sqrt(alpha)


def _blocks(P: np.ndarray) -> list[np.ndarray]:
    """Index sets of the diagonal blocks of P (connected components of its pattern |P_ij| > 1e-12 max|P|)."""
    n = P.shape[0]
    linked = np.abs(P) > 1e-12 * np.max(np.abs(P))
    label = -np.ones(n, dtype=int)
    for root in range(n):
        if label[root] >= 0:
            continue
        label[root] = root
        stack = [root]
        while stack:
            i = stack.pop()
            for j in np.flatnonzero(linked[i] & (label < 0)):
                label[j] = root
                stack.append(j)
    return [np.flatnonzero(label == r) for r in np.unique(label)]


def _product_halfspaces(P: np.ndarray, facets: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Product of inner tangent polytopes of the diagonal blocks at levels d_j / n (unit alpha)."""
    n = P.shape[0]
    blocks = _blocks(P)
    if len(blocks) < 2:
        raise ValueError("P: method='product' needs a block-diagonal P (at least two diagonal blocks); "
                         "this P does not decompose")
    dims = [len(b) for b in blocks]
    counts = [2 if d == 1 else d + 1 for d in dims]
    if facets < sum(counts):
        raise ValueError(f"facets: method='product' with diagonal blocks of sizes {dims} needs at least "
                         f"{sum(counts)} facets, got {facets}")
    growable = [j for j, d in enumerate(dims) if d >= 2]
    extra = facets - sum(counts)
    if extra and not growable:
        raise ValueError(f"facets: method='product' with a diagonal P gives a box of exactly {2 * n} facets, "
                         f"got {facets}")
    for k in range(extra):
        counts[growable[k % len(growable)]] += 1
    rows, offsets = [], []
    for idx, d, m in zip(blocks, dims, counts):
        D, R = _spread_points(m, d, seed)
        S_j, _ = _sqrt_and_inverse_sqrt(P[np.ix_(idx, idx)])
        block_rows = np.zeros((m, n))
        block_rows[:, idx] = D @ S_j
        rows.append(block_rows)
        offsets.append(np.full(m, math.sqrt(d / n) / R))  # inscribed in the block ball of radius sqrt(d/n)
    return np.vstack(rows), np.concatenate(offsets)
