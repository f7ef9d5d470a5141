"""A fine polytope P_fine inside the terminal ellipsoid, held implicitly, and the per-step choice of its facets.

In the whitened coordinates w = P^(1/2) y / sqrt(alpha) of the terminal output y = Phi(x) (22b) the
terminal region (7) {y' P y <= alpha} is the unit ball.  P_fine is the intersection of the half-spaces

    d' w <= c        for every direction d of a cube-sphere grid,

d = v / |v| with v on a face of the cube [-1, 1]^n: v_a = +-1 on the face's axis a and, on each of
the other m = n - 1 axes, the centre t_j of one of G cells of an equiangular grid (cell j spans
[tan(phi_j), tan(phi_(j+1))], phi_j = -pi/4 + j pi / (2 G)).  That is 2 n G^m facets (8 million for
n = 4, G = 100), never stored: a facet is its integer id, face * G^m + sum_k j_k G^k.

Why P_fine lies in the ball, and reaches c^2 alpha in every direction (the covering argument).
Every unit vector w^ lies on the cone of one cell: the face of its largest |w_a|, the cell holding
its gnomonic point p = w^ / |w^_a|.  The image of a spherical cap on the gnomonic plane is an
ellipse, a convex set, so the largest angle between a cell's centre and any point of the cell is
attained at one of its 2^m corners; :func:`covering_cosine` takes the smallest cos of that angle
over all cells (exactly, by enumerating the cells up to a permutation of the axes; for large n a
rigorous bound instead).  With c at most that cosine, each w has a grid direction d with
d' w^ >= c, so a w in P_fine has |w| c <= d' w <= c, hence |w| <= 1: P_fine is inside the ball.
And d' w <= |w| for unit d, so the ball of radius c is inside P_fine: P_fine reaches the level
c^2 alpha in every direction.

Which facets a QP carries.  For any w, max_d d' w = |w| max_d d' w^ is attained at the direction
nearest to w^: w satisfies every facet of P_fine iff it satisfies the facet with the largest d' w.
Each real-time iteration therefore carries the K facets with the largest d' w at the linearisation
point's terminal output (:func:`select_facets`): the candidates are the (2 r + 1)^m cells around
the cell of w^ on its face, and around its projection on every other face within r + 1 cells of
the edge (a direction near an edge or a corner has its neighbours on several faces).  These always
include the cell of w^ itself, so the carried facet with the largest d' w has d' w^ >= c.  At a
fixed point of the iteration (the solution's terminal state is the linearisation point) that
facet holds, so the terminal state lies in the ellipsoid: the fixed point is in Omega.  A facet
violated by the linearisation point has d' w > c >= the score of every facet it satisfies, so the
violated facets come first: every violated facet is carried (up to K, the most violated ones).
Between fixed points the K rows keep the terminal state inside the local piece of P_fine, a cap
of about r cells around the linearisation point's direction.  Away from the boundary (E(xbar_N) <
RELAX_LEVEL alpha) only the first facet's row is enforced and the other K - 1 are relaxed
(:func:`relax_far_facets`): an inactive inequality row still slows ADMM down along its normal, and
K nearly parallel ones did so K-fold (A-realtime mid-loop steps of 15-21 ADMM iterations against 9
with the ellipsoid's one row); a relaxed row's normal is not built but zeroed.  Such a step carries
no grid facet (the K ids are -1): its one enforced row is the half-space of the linearisation point's
own direction w^ at the covering offset, w^' w <= c (:func:`radial_row`: from the terminal cost and its
gradient alone, no scan, no polytope geometry read).  At a fixed point w = wbar satisfies it, |wbar|
<= c: the terminal state lies in the ball of radius c, inside P_fine.  Between fixed points the
solution's node is checked against P_fine as on every step: within ADMM's tolerance outside it is
projected onto its most violated facet, beyond it (E / alpha > 1 + PROJECTION_LEVEL_TOL) the QP is
re-solved with the K facets nearest to it enforced (:func:`check_solution`).

Without a grid (``cells=0``, the default above n = 8: :func:`default_terminal_set`).  The grid does
not scale with n: at the default level it needs G ~ 80 sqrt(n - 1) cells per face axis, so its
2 n G^(n - 1) ids leave int64 at n = 9, and the candidate block (2 r + 1)^(n - 1) is 3^11 = 177 147
cells at n = 12.  The grid-free set keeps what the guarantee needs and drops the rest: each QP carries
one row, the half-space of the linearisation point's own whitened direction w^ at the offset
c = sqrt(level), w^' w <= c (the relaxing step's row, :func:`radial_row`, at every step).  At a fixed
point |wbar| = w^' wbar <= c: the terminal state lies in Omega at level c^2.  Between fixed points the
row is tangent to the ball of radius c, an outer approximation, so every solution is checked as with
the grid: a node beyond 1 + PROJECTION_LEVEL_TOL is solved again with the row of its own direction (at
most MAX_RESELECTIONS times), one within it is projected onto the row of its own direction until
E / alpha <= 1 + LEVEL_TOL.  What it gives up is the grid's local cap (K facets around the direction,
inside the ball): far from a fixed point a step can slide along the one row, which the second solves
then undo.  Construction is O(n^3) (S) for any n.

The rows are the facets linearised in x at the linearisation point (exact when Phi is linear, as
for the robot and the pendulum): d' S (Phi(xbar) + J dx) <= c with S = P^(1/2) / sqrt(alpha) and J
the Jacobian of Phi, each normalised to a unit normal in x, so the frozen row scaling of the QP
(rti_qih.qp.QPScaling) stays valid.  See docs/polytope.md for the measured trade-offs.
"""
from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from rti_qih.polytope import check_ellipsoid_matrix
from rti_qih.validation import positive_float, positive_int

#: The level reached in every direction, as a fraction of alpha (c^2 >= this).
DEFAULT_LEVEL = 0.9999
#: Facets carried by each QP, and the most accepted (QP rows; the candidate block grows with it).
DEFAULT_CARRIED = 8
MAX_CARRIED = 64
#: The cosine used is the certified one times (1 - this): covers the round-off of the selection's
#: gnomonic projection and of the certificate's own arithmetic (both ~1e-16).
COVERING_MARGIN = 1e-12
#: A plan's terminal node with E / alpha above 1 + LEVEL_TOL is outside P_fine's certified ball.
LEVEL_TOL = 1e-9
#: Up to E / alpha = 1 + this, a terminal node outside P_fine is ADMM's tolerance on the carried rows and
#: is projected (:func:`check_solution`); beyond it the solution has left the carried cap (re-selection).
PROJECTION_LEVEL_TOL = 1e-2
#: Projections of a terminal node onto its most violated facet per solution.
PROJECTION_STEPS = 4
#: Within a step, the facets are re-selected at the solution at most this often (rti_qih.rti).
MAX_RESELECTIONS = 3
#: While the linearisation point's terminal level E(xbar_N) is below this fraction of alpha, the QP
#: enforces only the radial row of its own direction (:func:`radial_row`); the other rows are relaxed
#: (:func:`relax_far_facets`).
RELAX_LEVEL = 0.99
#: The offset of a relaxed row: OSQP treats a row with both bounds at its infinity as free.
RELAXED_OFFSET = 1e30
#: The most candidate cells the selection scores per call: the block (2 r + 1)^(n - 1) of the default
#: grid stays within it up to n = 8 (default_terminal_set; above it the grid-free set).
MAX_CANDIDATES = 3 ** 7
#: Above this many cell-corner evaluations the exact certificate gives way to the rigorous bound.
_EXACT_CERTIFICATE_LIMIT = 4_000_000
_MAX_CELLS = 4096


@dataclass(frozen=True)
class FinePolytope:
    """The implicit polytope P_fine = {x : d' S Phi(x) <= offset for every grid direction d} (module docstring).

    S (n, n): P^(1/2) / sqrt(alpha) (symmetric), so {Phi' P Phi <= alpha} = {|S Phi| <= 1}.
    cells: G, the grid cells per face axis; edges (G + 1,) the cell boundaries tan(phi_j) on a face,
    centres (G,) the cell centres tan(phi_j + pi / (4 G)).  offset: c, the certified covering cosine
    (times 1 - COVERING_MARGIN); level = c^2, the fraction of alpha reached in every direction.
    carried: K, the facets each QP carries; reach: r, the candidate block half-width in cells;
    edge_ratio: a face other than the main one is searched when |w_b| >= edge_ratio |w_a|.
    facets: 2 n G^(n-1), the number of facets of P_fine.  cells = 0: the grid-free set (module
    docstring, "Without a grid"): no edges or centres, carried = 1, reach = 0, offset sqrt(level).
    """

    S: np.ndarray
    alpha: float
    cells: int
    edges: np.ndarray
    centres: np.ndarray
    offset: float
    carried: int
    reach: int
    edge_ratio: float

    @property
    def geometry(self) -> np.ndarray:
        """[offset, edge_ratio, S (n * n, row-major), edges (G + 1), centres (G)]: the kernels' argument."""
        return self._packed[0]

    @property
    def igeometry(self) -> np.ndarray:
        """[n, G, reach] (int64): the kernels' argument."""
        return self._packed[1]

    @functools.cached_property
    def _packed(self) -> tuple[np.ndarray, np.ndarray]:
        g = np.concatenate([[self.offset, self.edge_ratio], self.S.ravel(), self.edges, self.centres])
        ig = np.array([self.n, self.cells, self.reach], dtype=np.int64)
        g.setflags(write=False)
        ig.setflags(write=False)
        return g, ig

    @property
    def n(self) -> int:
        return int(self.S.shape[0])

    @property
    def level(self) -> float:
        """c^2: P_fine contains {Phi' P Phi <= level alpha} and lies inside {Phi' P Phi <= alpha}."""
        return self.offset * self.offset

    @property
    def facets(self) -> int:
        return 2 * self.n * self.cells ** (self.n - 1)

    def directions(self, ids) -> np.ndarray:
        """Unit directions d (..., n) of the facets with the given ids (...,), whitened coordinates."""
        ids = np.asarray(ids, dtype=np.int64)
        n, G = self.n, self.cells
        out = np.zeros(ids.shape + (n,))
        face, rest = np.divmod(ids, G ** (n - 1))
        axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
        others = np.array([[o for o in range(n) if o != a] for a in range(n)])
        np.put_along_axis(out, axis[..., None], sign[..., None], axis=-1)
        for k in range(n - 1):
            j = (rest // G ** k) % G
            np.put_along_axis(out, others[axis][..., k:k + 1], self.centres[j][..., None], axis=-1)
        return out / np.linalg.norm(out, axis=-1, keepdims=True)

    def own_cell(self, w) -> np.ndarray:
        """Id (...,) of the cell holding the direction of w (..., n) (whitened; the certificate's cell)."""
        w = np.asarray(w, dtype=float)
        n, G = self.n, self.cells
        axis = np.argmax(np.abs(w), axis=-1)
        wa = np.take_along_axis(w, axis[..., None], axis=-1)[..., 0]
        ids = (2 * axis + (wa < 0)) * G ** (n - 1)
        others = np.array([[o for o in range(n) if o != a] for a in range(n)])
        for k in range(n - 1):
            p = np.take_along_axis(w, others[axis][..., k:k + 1], axis=-1)[..., 0] / np.abs(wa)
            j = np.clip(np.searchsorted(self.edges, p, side="right") - 1, 0, G - 1)
            ids = ids + j * G ** k
        return ids

    def violation(self, y, J, x) -> float:
        """Largest violation of P_fine's rows (unit normals in x) at the terminal output y (n,) with
        Jacobian J (n, nx) at the state x (nx,): max(0, d' S y - c) / |d' S J| for the facet with the
        largest d' S y (the most violated one).  Allocates; for the start-up's line search."""
        n, nx = self.n, np.shape(x)[0]
        ids, H, h = np.zeros(1, np.int64), np.zeros((1, nx)), np.zeros(1)
        select_facets(np.ascontiguousarray(y, dtype=float), np.ascontiguousarray(J, dtype=float),
                      np.ascontiguousarray(x, dtype=float), self.geometry, self.igeometry, -np.ones(1, np.int64),
                      ids, H, h, np.zeros(1), 0, np.zeros(n + 2), np.zeros(2 * n, np.int64))
        return max(float(H[0] @ x - h[0]), 0.0)

    def whiten(self, y) -> np.ndarray:
        """w = S y (..., n) for terminal outputs y (..., n)."""
        return np.asarray(y, dtype=float) @ self.S


def fine_polytope(P, alpha, level: float = DEFAULT_LEVEL, carried: int | None = None,
                  cells: int | None = None) -> FinePolytope:
    """P_fine inside {y' P y <= alpha} reaching ``level`` alpha in every direction (module docstring).

    P (n, n) symmetric positive definite, n >= 2; alpha > 0.  level in (0, 1): the certified fraction
    of alpha reached in every direction (default 0.9999); the grid is the coarsest that certifies it
    (``cells`` fixes G instead, and level is then what that grid certifies).  carried: facets per QP
    (K >= n; None: max(DEFAULT_CARRIED, n)).  ``cells=0`` is the grid-free set of any dimension: one row
    per QP, the half-space of the terminal node's own whitened direction at the offset sqrt(level)
    (module docstring, "Without a grid"; carried must then be None or 1).  Deterministic: the same
    inputs give the same polytope.
    """
    P = check_ellipsoid_matrix(P)
    alpha = positive_float(alpha, "alpha")
    n = P.shape[0]
    m = n - 1
    level = positive_float(level, "level")
    if level >= 1.0:
        raise ValueError(f"level: expected a fraction of alpha in (0, 1), got {level!r}")
    if cells is not None and not isinstance(cells, (bool, np.bool_)) and cells == 0:
        if carried not in (None, 1):
            raise ValueError(f"carried: the grid-free set (cells=0) carries 1 row per QP, got {carried}")
        return _polytope(P, alpha, 0, math.sqrt(level) * (1.0 - COVERING_MARGIN), 1, 0)
    carried = max(DEFAULT_CARRIED, n) if carried is None else positive_int(carried, "carried")
    if carried < n:
        raise ValueError(f"carried: expected at least n = {n} facets (a vertex of P_fine has n), got {carried}")
    if carried > MAX_CARRIED:
        raise ValueError(f"carried: at most {MAX_CARRIED} facets per QP (each is a QP row), got {carried}")
    reach = _reach(carried, m)
    if cells is None:
        G = grid_cells(level, m, reach)
    else:
        G = positive_int(cells, "cells")
        if G < 2 * reach + 2:
            raise ValueError(f"cells: expected at least {2 * reach + 2} for carried={carried}, got {G}")
    if not _ids_fit(n, G):
        raise ValueError(f"cells: {G} cells per axis in {n} dimensions give more facets than int64 ids hold "
                         f"(cells=0: the grid-free set)")
    return _polytope(P, alpha, G, covering_cosine(G, m) * (1.0 - COVERING_MARGIN), carried, reach)


def default_terminal_set(P, alpha, level: float | None = None, carried: int | None = None
                         ) -> tuple[FinePolytope, str | None]:
    """The default terminal set of the RTI for the ellipsoid {y' P y <= alpha} (P (n, n), n >= 2), and
    why it is not the fine polytope (None when it is).

    The fine polytope at ``level`` (None: DEFAULT_LEVEL) with ``carried`` facets (None:
    max(DEFAULT_CARRIED, n)) carried, where its grid's
    facet ids fit int64 and the selection's candidate block, (2 r + 1)^(n - 1) cells, stays within
    MAX_CANDIDATES (n <= 8: 3^7 = 2187 cells, each scored in O(n)); else the grid-free set
    (``fine_polytope(P, alpha, cells=0)``), which reaches the same level with one row and no geometry
    beyond S.  Bounded in time and memory for any n: the grid is O(G) numbers and its certificate
    O(G) (the rigorous bound) or at most _EXACT_CERTIFICATE_LIMIT corner evaluations."""
    P = check_ellipsoid_matrix(P)
    n = P.shape[0]
    m = n - 1
    level = DEFAULT_LEVEL if level is None else level
    requested = carried
    carried = max(DEFAULT_CARRIED, n) if carried is None else positive_int(carried, "carried")
    reach = _reach(carried, m) if n <= carried <= MAX_CARRIED else 0
    if reach == 0 or (2 * reach + 1) ** m > MAX_CANDIDATES:
        if reach == 0 and requested is not None:  # the user's count: fine_polytope names what is wrong with it
            fine_polytope(P, alpha, level, carried)
        why = f"its candidate search would score {(2 * reach + 1) ** m:.3g} cells per step" if reach else \
            f"it would carry {carried} > {MAX_CARRIED} rows"
    else:
        fp = fine_polytope(P, alpha, level, carried, cells=None) if _ids_fit(n, grid_cells(level, m, reach)) else None
        if fp is not None:
            return fp, None
        why = f"its grid of {grid_cells(level, m, reach)} cells per face axis needs more facet ids than int64 holds"
    unused = f"; carried={requested} does not apply" if requested is not None else ""
    return fine_polytope(P, alpha, level, cells=0), (
        f"the fine polytope does not scale to n = {n} ({why}); the terminal set is the grid-free one: the "
        f"half-space of the terminal node's own direction at level {level:g}, one row per QP, each solution "
        f"checked and projected as with P_fine{unused}")


def _reach(carried: int, m: int) -> int:
    """The candidate block's half-width r: the main face's quadrant of the block holds at least K cells."""
    reach = 1
    while (reach + 1) ** m < carried:
        reach += 1
    return reach


def _ids_fit(n: int, G: int) -> bool:
    """The 2 n G^(n - 1) facet ids of the grid fit int64 (below 2^62, exact integer arithmetic)."""
    return 2 * n * G ** (n - 1) < 2 ** 62


def grid_cells(level: float, m: int, reach: int) -> int:
    """The coarsest G (cells per face axis, at least 2 reach + 2) whose certified covering cosine
    (times 1 - COVERING_MARGIN) reaches sqrt(level), in m = n - 1 face dimensions."""
    target = math.sqrt(level)
    G = max(2 * reach + 2, int(math.ceil(math.sqrt(m) * math.pi / (4.0 * math.acos(target)))))
    while covering_cosine(G, m) * (1.0 - COVERING_MARGIN) < target:
        G += 1
        if G > _MAX_CELLS:
            raise ValueError(f"level: {level!r} needs more than {_MAX_CELLS} cells per face axis")
    return G


def _polytope(P, alpha, G, offset, carried, reach) -> FinePolytope:
    """The FinePolytope of grid G (0: grid-free) at the given offset: S = P^(1/2) / sqrt(alpha)."""
    w, V = np.linalg.eigh(P)
    S = (V * np.sqrt(w / alpha)) @ V.T
    S = 0.5 * (S + S.T)
    edges, centres = _grid(G) if G else (np.zeros(1), np.zeros(0))
    for arr in (S, edges, centres):
        arr.setflags(write=False)
    return FinePolytope(S=S, alpha=alpha, cells=G, edges=edges, centres=centres, offset=offset, carried=carried,
                        reach=reach, edge_ratio=float(edges[G - 1 - reach]) if G else 0.0)


@functools.lru_cache(maxsize=64)
def _grid_cached(G: int) -> tuple[np.ndarray, np.ndarray]:
    phi = -0.25 * math.pi + 0.5 * math.pi * np.arange(G + 1) / G
    edges = np.tan(phi)
    edges[0], edges[-1] = -1.0, 1.0
    centres = np.tan(-0.25 * math.pi + 0.5 * math.pi * (np.arange(G) + 0.5) / G)
    return edges, centres


def _grid(G: int) -> tuple[np.ndarray, np.ndarray]:
    """(edges (G + 1,), centres (G,)) of the equiangular cell grid on a face axis."""
    edges, centres = _grid_cached(G)
    return edges.copy(), centres.copy()


@functools.lru_cache(maxsize=64)
def covering_cosine(G: int, m: int) -> float:
    """The smallest cos(angle) between a cell centre and a point of its cell, over all cells of a face
    of the cube-sphere grid with G cells per axis in m = n - 1 face dimensions (module docstring).

    Exact (up to round-off): the minimum over every cell (up to a permutation of the axes, which
    leaves the angle unchanged) of the minimum over its 2^m corners of
    cos = (1 + q'c) / sqrt((1 + |q|^2)(1 + |c|^2)) for corner q and centre c.  When that enumeration
    would exceed _EXACT_CERTIFICATE_LIMIT corner evaluations, the smaller of two rigorous bounds on
    the angle is used instead: the sum over the axes of |atan(q_k) - atan(c_k)| (the speed of the
    gnomonic map along one axis is at most 1 / (1 + p_k^2) on a face), and the arc length of the
    straight segment from centre to corner, at most |q - c| / sqrt(1 + min |p|^2) over the cell.
    """
    edges, centres = _grid(G)
    if math.comb(G + m - 1, m) * 2 ** m > _EXACT_CERTIFICATE_LIMIT:
        # per-axis bound: the arc from centre to corner, one axis at a time, is at most the sum of the
        # axes' angle changes (the map's speed along axis k is at most 1 / (1 + p_k^2))
        half = np.maximum(np.arctan(centres) - np.arctan(edges[:-1]), np.arctan(edges[1:]) - np.arctan(centres))
        per_axis = m * float(np.max(half))
        # metric bound: the straight segment centre -> corner has arc length at most
        # |q - c| / sqrt(1 + min |p|^2) (|du|^2 <= |dp|^2 / (1 + |p|^2)); with w_j, a_j the largest
        # centre-to-edge distance and the smallest |t| of 1-D cell j, sum_k w_k^2 / (1 + sum_k a_k^2)
        # <= max_j w_j^2 / (1/m + a_j^2) (the mediant inequality)
        w = np.maximum(centres - edges[:-1], edges[1:] - centres)
        a = np.where((edges[:-1] <= 0.0) & (edges[1:] >= 0.0), 0.0, np.minimum(np.abs(edges[:-1]), np.abs(edges[1:])))
        metric = math.sqrt(float(np.max(w * w / (1.0 / m + a * a))))
        angle = min(per_axis, metric) * (1.0 + 1e-12)
        if angle >= 0.5 * math.pi:
            return 0.0
        return math.cos(angle)
    cells = np.array(list(itertools.combinations_with_replacement(range(G), m)), dtype=np.int64)  # (nc, m)
    c = centres[cells]  # (nc, m)
    c2 = 1.0 + np.einsum("ij,ij->i", c, c)
    worst = np.inf
    for corner in itertools.product((0, 1), repeat=m):
        q = edges[cells + np.array(corner)]
        cos = (1.0 + np.einsum("ij,ij->i", q, c)) / np.sqrt((1.0 + np.einsum("ij,ij->i", q, q)) * c2)
        worst = min(worst, float(np.min(cos)))
    return worst


@nb.njit(cache=True, inline="always")
def _whitened(y, S, w):
    """w = S y (n,) in place; returns (a, |w_a|), the axis of its largest entry (the face of its
    direction), with w = +e_0 at the origin (or NaN), where any direction serves."""
    n = w.shape[0]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += S[i, j] * y[j]
        w[i] = acc
    a = 0
    wa = abs(w[0])
    for i in range(1, n):
        if abs(w[i]) > wa:
            a, wa = i, abs(w[i])
    if not wa > 0.0:
        for i in range(n):
            w[i] = 0.0
        w[0] = 1.0
        a, wa = 0, 1.0
    return a, wa


@nb.njit(cache=True, inline="always")
def _cell_of(p, edges):
    """The cell j of a face axis with edges[j] <= p < edges[j + 1] (edges (G + 1,)), clipped to the face."""
    lo, hi = 0, edges.shape[0] - 1
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if edges[mid] <= p:
            lo = mid
        else:
            hi = mid
    return lo


@nb.njit(cache=True)
def select_facets(y, J, x, geometry, igeometry, y_ids, ids, H, h, y_ws, row_term, work, iwork):
    """The K facets of P_fine carried by the QP at a linearisation point, written in place.

    y (n,): terminal output Phi(xbar_N); J (n, nx): its Jacobian; x (nx,): xbar_N.  geometry,
    igeometry: :attr:`FinePolytope.geometry` / ``igeometry``.  Writes ids (K,) the facet ids (largest
    d' S y first, ties by smaller id), H (R, nx) the unit row normals in x and h (R,) the offsets of
    the linearised facets H x <= h of the first R <= K of them (R = K, or 1 when the caller relaxes
    the others, :func:`relaxed`: their rows are not written), and carries the scaled dual warm start
    of the terminal rows y_ws[row_term:row_term + K] over by facet: a facet carried by the QP whose
    duals these are (ids y_ids) keeps its dual, a new one starts at 0, and the duals of the facets no
    longer carried are added to the nearest facet's (their sum, the multiplier of the boundary,
    stays).  Work arrays:
    work (n + 2 K,), iwork (2 n,) int64.  No allocation.  Returns how many facets with a nonzero
    dual in that QP are no longer carried (0: the active set is carried over).
    """
    n, G, reach = igeometry[0], igeometry[1], igeometry[2]
    offset, edge_ratio = geometry[0], geometry[1]
    S = geometry[2:2 + n * n].reshape((n, n))
    edges = geometry[2 + n * n:3 + n * n + G]
    centres = geometry[3 + n * n + G:3 + n * n + 2 * G]
    K = ids.shape[0]
    w, score = work[:n], work[n:n + K]
    base, cell = iwork[:n], iwork[n:2 * n]
    m = n - 1
    Gm = 1
    for _ in range(m):
        Gm *= G
    a, wa = _whitened(y, S, w)
    if G == 0:
        return _own_direction_row(y, J, x, S, offset, w, ids, H, h)
    count = 0
    for b in range(n):
        wb = abs(w[b])
        if b != a and not wb >= edge_ratio * wa:
            continue
        sgn = 1.0 if w[b] >= 0.0 else -1.0
        face = 2 * b + (0 if w[b] >= 0.0 else 1)
        k = 0
        for o in range(n):
            if o == b:
                continue
            base[k] = _cell_of(w[o] / wb, edges)
            cell[k] = -reach
            k += 1
        done = False
        while not done:
            inside = True
            num = sgn * w[b]
            den = 1.0
            fid = face * Gm
            stride = 1
            k = 0
            for o in range(n):
                if o == b:
                    continue
                j = base[k] + cell[k]
                if j < 0 or j >= G:
                    inside = False
                    break
                t = centres[j]
                num += t * w[o]
                den += t * t
                fid += j * stride
                stride *= G
                k += 1
            if inside:
                s = num / math.sqrt(den)
                if count < K or s > score[K - 1] or (s == score[K - 1] and fid < ids[K - 1]):
                    pos = count if count < K else K - 1
                    while pos > 0 and (s > score[pos - 1] or (s == score[pos - 1] and fid < ids[pos - 1])):
                        score[pos] = score[pos - 1]
                        ids[pos] = ids[pos - 1]
                        pos -= 1
                    score[pos] = s
                    ids[pos] = fid
                    if count < K:
                        count += 1
            k = 0  # next offset of the block (odometer over m axes)
            while True:
                if k == m:
                    done = True
                    break
                cell[k] += 1
                if cell[k] <= reach:
                    break
                cell[k] = -reach
                k += 1
    return carry_facets(ids, y, J, x, geometry, igeometry, y_ids, H, h, y_ws, row_term, work, iwork)


@nb.njit(cache=True, inline="always")
def _own_direction_row(y, J, x, S, offset, w, ids, H, h):
    """The grid-free set's one row at a linearisation point (y, J, x as for :func:`select_facets`, w
    (n,) = S y written by _whitened): the half-space of y's own whitened direction w^ = w / |w| at the
    offset c, w^' S (y + J (x' - x)) <= c, with a unit normal in x' (H[0] of H (1, nx), h[0]); ids (1,)
    = [-1] (no grid facet; the terminal row's dual stays where it is).  The same half-space as
    :func:`radial_row` (which reads the terminal cost instead).  Returns 0 (nothing lost)."""
    n = w.shape[0]
    nx = x.shape[0]
    r = 0.0
    for i in range(n):
        r += w[i] * w[i]
    r = math.sqrt(r)
    for i in range(n):  # S w^ (S symmetric), overwriting w^
        w[i] /= r
    nrm = 0.0
    for c in range(nx):
        acc = 0.0
        for i in range(n):
            acc2 = 0.0
            for o in range(n):
                acc2 += S[i, o] * w[o]
            acc += acc2 * J[i, c]
        H[0, c] = acc
        nrm += acc * acc
    nrm = max(math.sqrt(nrm), 1e-300)
    rhs = offset
    for i in range(n):
        acc2 = 0.0
        for o in range(n):
            acc2 += S[i, o] * w[o]
        lin = y[i]
        for c in range(nx):
            lin -= J[i, c] * x[c]
        rhs -= acc2 * lin
    for c in range(nx):
        H[0, c] /= nrm
    h[0] = rhs / nrm
    ids[0] = -1
    return 0


@nb.njit(cache=True, inline="always")
def _facet_rows(ids, y, J, x, geometry, igeometry, H, h, w, base):
    """The rows of the first R facets of ids at a linearisation point (y, J, x as for
    :func:`select_facets`): the linearised facet d' S (y + J (x' - x)) <= c with a unit normal in x',
    H[f] (H (R, nx)) and h[f] (h (R,)).  Scratch w (n,), base (n,) int64."""
    n, G = igeometry[0], igeometry[1]
    offset = geometry[0]
    S = geometry[2:2 + n * n].reshape((n, n))
    centres = geometry[3 + n * n + G:3 + n * n + 2 * G]
    nx = x.shape[0]
    Gm = 1
    for _ in range(n - 1):
        Gm *= G
    for f in range(H.shape[0]):
        fid = ids[f]
        face = fid // Gm
        rest = fid - face * Gm
        b = face // 2
        sgn = 1.0 if face % 2 == 0 else -1.0
        den = 1.0
        for o in range(n):
            if o == b:
                continue
            j = rest % G
            rest //= G
            base[o] = j
            den += centres[j] * centres[j]
        nv = math.sqrt(den)
        for i in range(n):  # w <- S d (S symmetric)
            acc = 0.0
            for o in range(n):
                d = sgn / nv if o == b else centres[base[o]] / nv
                acc += S[i, o] * d
            w[i] = acc
        nrm = 0.0
        for c in range(nx):
            acc = 0.0
            for i in range(n):
                acc += w[i] * J[i, c]
            H[f, c] = acc
            nrm += acc * acc
        nrm = max(math.sqrt(nrm), 1e-300)
        rhs = offset
        for i in range(n):
            lin = y[i]
            for c in range(nx):
                lin -= J[i, c] * x[c]
            rhs -= w[i] * lin
        for c in range(nx):
            H[f, c] /= nrm
        h[f] = rhs / nrm


@nb.njit(cache=True)
def carry_facets(ids, y, J, x, geometry, igeometry, y_ids, H, h, y_ws, row_term, work, iwork):
    """The rows of the first R facets of ids (K,) at a linearisation point (H (R, nx), h (R,)) and the
    dual carry of :func:`select_facets` (its arguments, same meaning); returns how many facets with a
    nonzero dual in the QP of the facets y_ids are not among ids.  No allocation."""
    n = igeometry[0]
    K = ids.shape[0]
    _facet_rows(ids, y, J, x, geometry, igeometry, H, h, work[:n], iwork[:n])
    ytmp = work[n + K:n + 2 * K]
    for f in range(K):
        ytmp[f] = y_ws[row_term + f]
    for f in range(K):
        v = 0.0
        for g in range(K):
            if y_ids[g] == ids[f]:
                v = ytmp[g]
                break
        y_ws[row_term + f] = v
    lost = 0
    mass = 0.0
    for g in range(K):
        if ytmp[g] != 0.0:
            found = False
            for f in range(K):
                if ids[f] == y_ids[g]:
                    found = True
                    break
            if not found:
                lost += 1
                mass += ytmp[g]
    y_ws[row_term] += mass
    return lost


@nb.njit(cache=True, inline="always")
def radial_row(E, dE, x, alpha, offset, y_ids, ids, H, h, y_ws, row_term):
    """A relaxing step's one enforced row (:func:`relaxed`, module docstring): the half-space of the
    whitened direction of the linearisation point itself, w^ = S ybar / |S ybar| (ybar = Phi(x) at
    x = xbar_N (nx,)), at the covering offset c (``offset``), w^' S Phi <= c, linearised in x' as the
    other facets are.  With E = |S ybar|^2 alpha and its gradient dE = 2 J' P ybar (E, dE (nx,): the
    terminal cost there) that row is dE' (x' - x) <= 2 c sqrt(alpha E) - 2 E, written with a unit normal
    (H[0] of H (1.., nx), h[0]; a normal of length below 1e-12 is divided by 1e-12 instead: an inert row
    at E's minimum).  No grid facet is carried: ids (K,) all -1.  The terminal rows' dual warm start
    y_ws[row_term:row_term + K] is only read: relax_far_facets, which follows every relaxing step's
    selection, moves it onto the first row.  Returns how many rows with a nonzero dual in the QP of
    the facets y_ids held a facet (the active facets not carried over).  No allocation."""
    nx = x.shape[0]
    nrm = 0.0
    rhs = 2.0 * offset * math.sqrt(alpha * E) - 2.0 * E
    for c in range(nx):
        nrm += dE[c] * dE[c]
        rhs += dE[c] * x[c]
    nrm = max(math.sqrt(nrm), 1e-12)
    for c in range(nx):
        H[0, c] = dE[c] / nrm
    h[0] = rhs / nrm
    lost = 0
    for g in range(ids.shape[0]):
        if y_ws[row_term + g] != 0.0 and y_ids[g] >= 0:
            lost += 1
        ids[g] = -1
    return lost


@nb.njit(cache=True, inline="always")
def carries_rehearsal(ids) -> bool:
    """A rehearsed step carries the rehearsal's facets ids (K,) when that step carried facets (K of
    them; a relaxing rehearsal step carried none, ids all -1: :func:`radial_row`), as the rows it
    builds (the first one when it relaxes the others)."""
    return ids[0] >= 0


@nb.njit(cache=True, inline="always")
def relaxed(E, alpha) -> bool:
    """The carried rows after the first are relaxed at a linearisation point of terminal level E:
    E < RELAX_LEVEL alpha (module docstring)."""
    return E < RELAX_LEVEL * alpha


@nb.njit(cache=True, inline="always")
def relax_far_facets(E, alpha, H, h, y_ws, row_term):
    """Relax the carried rows after the first (H (K, nx) their normals, set to 0, h (K,) their
    offsets, set to RELAXED_OFFSET: a free row, exactly inert in the QP) when :func:`relaxed` (E the
    linearisation point's terminal level); their dual warm start y_ws[row_term + f] moves to the
    enforced row's (the boundary's multiplier stays, on the row that can carry it).  The offsets are
    the record of it: :func:`enforced_facets` reads them."""
    if relaxed(E, alpha):
        for f in range(1, h.shape[0]):
            for j in range(H.shape[1]):
                H[f, j] = 0.0
            h[f] = RELAXED_OFFSET
            y_ws[row_term] += y_ws[row_term + f]
            y_ws[row_term + f] = 0.0


@nb.njit(cache=True, inline="always")
def enforced_facets(h):
    """The number of leading carried rows (offsets h (K,)) not relaxed by :func:`relax_far_facets`."""
    for f in range(h.shape[0]):
        if not h[f] < RELAXED_OFFSET:
            return f
    return h.shape[0]


@nb.njit(cache=True, inline="always")
def facet_multiplier(y, E_row, row_term, nf, c):
    """Sum of the positive (unscaled) multipliers of the nf terminal rows from row_term: the scaled
    duals y (m,) times E_row / c (qp.QPScaling)."""
    total = 0.0
    for f in range(nf):
        total += max(y[row_term + f] * E_row[row_term + f] / c, 0.0)
    return total


@nb.njit(cache=True, inline="always")
def inside_by_model(E, dE, HE, alpha, zhat, D, c0) -> bool:
    """The terminal node of a scaled QP solution zhat (its step dx_N = zhat[c0:c0 + nx] D[c0:c0 + nx])
    lies inside the ellipsoid by the linearised level E + dE' dx + dx' HE dx / 2 <= alpha, with E, dE
    (nx,), HE (nx, nx) the terminal cost at the linearisation point (its Gauss-Newton model: the
    linearised output's level |S (ybar + J dx)|^2 alpha that :func:`check_solution` computes, in another
    order; their rounding differs by far less than LEVEL_TOL).  Then check_solution would neither
    project nor reselect: it need not run (a cold check reads the polytope's geometry)."""
    nx = dE.shape[0]
    level = E
    for i in range(nx):
        di = zhat[c0 + i] * D[c0 + i]
        acc = 0.0
        for j in range(nx):
            acc += HE[i, j] * (zhat[c0 + j] * D[c0 + j])
        level += di * (dE[i] + 0.5 * acc)
    return level <= alpha


@nb.njit(cache=True)
def check_solution(zhat, D, c0, xbar, ybar, J, geometry, igeometry, ids, x, ylin, top_H, top_h, top_id, work, iwork):
    """A QP solution's terminal node against P_fine (rti_qih.rti, "Terminal set"); in place.

    zhat: the scaled solution (terminal node dx_N at c0, unscaled by D); xbar, ybar = Phi(xbar), J:
    the linearisation point, its terminal output and Jacobian; ids: the carried facets whose rows are
    enforced (:func:`enforced_facets`).  The
    node x = xbar + dx_N (written to x) has the linearised output ylin = ybar + J dx_N (written) and
    the level E / alpha = |S ylin|^2.  Returns 1 when that level exceeds 1 + PROJECTION_LEVEL_TOL and
    its most violated facet (top_id, top_H, top_h) is not carried: the solution left the carried
    cap, x and ylin stay at the solution for a new selection.  Else returns 0, after projecting a
    node with 1 + LEVEL_TOL < level <= 1 + PROJECTION_LEVEL_TOL (ADMM's tolerance on the carried
    rows) onto its most violated facet, x -= (top_H x - top_h) top_H, up to PROJECTION_STEPS times,
    and writing the projected node back into zhat.  Work arrays: work (n + 3,), iwork (2 n,) int64.
    """
    n = ybar.shape[0]
    nx = xbar.shape[0]
    S = geometry[2:2 + n * n].reshape((n, n))
    for i in range(nx):
        x[i] = xbar[i] + zhat[c0 + i] * D[c0 + i]
    moved = False
    for step in range(PROJECTION_STEPS):
        for i in range(n):
            acc = ybar[i]
            for j in range(nx):
                acc += J[i, j] * (x[j] - xbar[j])
            ylin[i] = acc
        level = 0.0
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += S[i, j] * ylin[j]
            level += acc * acc
        if not level > 1.0 + LEVEL_TOL:
            break
        select_facets(ylin, J, x, geometry, igeometry, top_id, top_id, top_H, top_h, work[n + 2:n + 3], 0, work[:n + 2],
                      iwork)
        if not level <= 1.0 + PROJECTION_LEVEL_TOL:
            if igeometry[1] == 0:
                return 1  # grid-free: the carried row is the linearisation point's direction, not the node's
            for f in range(ids.shape[0]):
                if ids[f] == top_id[0]:
                    return 0  # carried and violated by more than ADMM's tolerance: the slack's doing
            return 1
        r = -top_h[0]
        for j in range(nx):
            r += top_H[0, j] * x[j]
        if not r > 0.0:
            break
        for j in range(nx):
            x[j] -= r * top_H[0, j]
        moved = True
    if moved:
        for i in range(nx):
            zhat[c0 + i] = (x[i] - xbar[i]) / D[c0 + i]
    return 0
