"""Lipid domains counted on the membrane surface itself (docs/regimes.md, "Surface domains").

``diagnostics.count_domains`` labels mesh nodes of the volumetric band |φ| < 0.8; two
nodes sharing a cell are joined, so l_o domains separated by an l_d channel thinner
than a cell (or than the band) merge through the band's thickness. Here the membrane
is the surface Γ_h = {φ_h = 0} of the P1 interpolant φ_h of φ, and domains are the
connected components of {c_h > 0} (l_d) and {c_h ≤ 0} (l_o) on Γ_h:

1. Marching simplices (``extract_membrane``): in each cell (tetrahedron; triangle in 2D)
   the linear φ_h = 0 set is one triangle or a quad split in two (one segment in 2D),
   with vertices on the cut edges at x = x_a + t (x_b − x_a), t = φ_a/(φ_a − φ_b), and
   c = c_a + t (c_b − c_a) (the P1 interpolant of c there). A cut edge is keyed by the
   mesh *input* indices of its end points (``geometry.input_global_indices``), so cells
   on different ranks share surface vertices and the surface does not depend on the
   partition. φ = 0 exactly counts as outside (φ > 0 is inside): that perturbs the sign,
   so every cut point lies strictly inside its edge and Γ_h is a closed manifold.
2. The surface simplices are cut again at c_h = 0 (c_h is linear on each of them), so
   the l_d and l_o sub-surfaces meet along the polyline c_h = 0 and a domain narrower
   than a mesh cell or the diffuse band is still one connected strip as long as c_h > 0
   along it. Vertex-sign assignment would instead join two domains through any triangle
   whose corners fall in both. c = 0 exactly counts as l_o.
3. Components join simplices that share a vertex (for these open sets the same as
   sharing an edge). Per domain D: area |D|, centroid, Euler characteristic
   χ = V − E + F of its sub-triangulation (2D: χ = V − E), its boundary (3D: number of
   closed c = 0 loops; 2D: number of arc end points), and its complement: the components
   of Γ_h \\ D, from the adjacency graph of all l_d and l_o components with D removed,
   counting only pieces of area ≥ ``min_fraction`` |Γ_h|.

Separate membranes (``n_membranes``, a fission): the components of Γ_h itself, before
the cut at c = 0, of area ≥ ``min_fraction`` |Γ_h|.

A **ring** (3D) is an l_d domain whose complement has exactly two such pieces (an
annulus on the sphere-like membrane: χ = 0, two loops; small l_o islands inside the band
do not spoil it). Its **axis** a is the normal of its best-fit plane: the eigenvector of
the smallest eigenvalue of ∫_D (x − x̄_D)(x − x̄_D)ᵀ dA.

Body frame (shear u = (γz, 0, 0) in 3D, (γy, 0) in 2D): m and G are the centroid and
gyration tensor of the inside region (1 + φ)/2, θ = ``diagnostics.inclination_deg(G)``,
long axis ℓ = (cos θ, 0, sin θ) (2D: (cos θ, sin θ)), shear normal n = (−sin θ, 0, cos θ)
(2D: (−sin θ, cos θ)), vorticity e_y (3D). Body coordinates of a point: ((x−m)·ℓ,
(x−m)·n, (x−m)·e_y). With θ NaN (isotropic in the shear plane) everything that needs
ℓ is NaN.

Ring orientation from the axis a in the body frame (``RING_ORIENTATION``): a mostly
along e_y: **vertical** (the ring lies in the shear plane, through both tips and the flat
top and bottom: regimes IV/V, where the tip domains stretch along the tank-treading
direction); a mostly along n: **lateral** (the ring lies in the plane of ℓ and e_y, along
the rim of an oblate tilted vesicle: regimes I/II); a mostly along ℓ: **waist** (a band
around the long axis, no regime of the paper).

The CSV columns (``SURFACE_COLUMNS``, ``SurfaceDomains.columns``) are documented in
docs/regimes.md. Under MPI every rank sends its cut-cell pieces to rank 0, which
computes; the result is broadcast.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from femvesicle.analysis import RING_ORIENTATION  # which body-frame axis a ring is closest to

#: Fixed CSV columns (docs/regimes.md gives their definitions).
SURFACE_COLUMNS = ("n_ld_surface", "n_lo_surface", "n_ld_rings", "ld_largest_fraction",
                   "ld_tip_fraction", "ld_axis_deg", "ld_planarity", "ring_axis_vorticity_cos",
                   "ring_axis_long_cos", "shape_prolateness", "n_membranes")
#: Domains (and complement pieces) below this fraction of the membrane area are not counted.
MIN_FRACTION = 1e-3


# ---------------------------------------------------------------- the surface Γ_h
@dataclass
class Membrane:
    """The discrete membrane Γ_h: ``cells`` are triangles (3D) or segments (2D) into
    ``points`` (n, 3); ``c`` is c_h at the points. Numbering is canonical (sorted by the
    cut-edge keys), hence the same for any number of ranks."""
    dim: int
    points: np.ndarray
    c: np.ndarray
    cells: np.ndarray

    def measure(self) -> float:
        return float(_measures(self.points, self.cells).sum())


def _cut_table(nv: int) -> dict[int, list[list[tuple[int, int]]]]:
    """Marching simplices: sign pattern (bit i = vertex i inside) -> surface simplices,
    each a list of cut edges (i, j), i < j. Tetrahedra: one triangle (1 or 3 inside) or
    the quad ac-ad-bd-bc (a, b inside) split in two; triangles: one segment."""
    table = {}
    for p in range(1, 2**nv - 1):
        pos = [i for i in range(nv) if p >> i & 1]
        neg = [i for i in range(nv) if not p >> i & 1]
        if len(pos) == 2 and nv == 4:
            (a, b), (c, d) = pos, neg
            e = [tuple(sorted(x)) for x in ((a, c), (a, d), (b, d), (b, c))]
            table[p] = [[e[0], e[1], e[2]], [e[0], e[2], e[3]]]
        else:
            o, others = (pos[0], neg) if len(pos) == 1 else (neg[0], pos)
            table[p] = [[tuple(sorted((o, j))) for j in others]]
    return table


def _p1(f: fem.Function) -> fem.Function:
    if f.function_space.ufl_element().degree() == 1:
        return f
    g = fem.Function(fem.FunctionSpace(f.function_space.mesh, ("Lagrange", 1)))
    g.interpolate(f)
    g.x.scatter_forward()
    return g


def extract_membrane(phi: fem.Function, c: fem.Function) -> Membrane | None:
    """Γ_h = {φ_h = 0} with c_h on it (module docstring, step 1), gathered on rank 0
    (other ranks get None). Collective."""
    phi1, c1 = _p1(phi), _p1(c)
    # ghosts from their owners: an interpolated field's ghost copy can differ from the owner's
    # value in the last bits, and at a vertex where φ ≈ 0 that flips the side it is on for one
    # rank only, which tore Γ_h along the partition boundary (an extra boundary loop, measured
    # as χ = −1 with 3 loops against 0 with 2 on one rank, on a partition SCOTCH did not repeat)
    for f in (phi1, c1):
        f.x.scatter_forward()
    mesh = phi1.function_space.mesh
    comm, dim, tdim = mesh.comm, mesh.geometry.dim, mesh.topology.dim
    nv = tdim + 1
    if mesh.geometry.dofmap.offsets[1] != nv:
        raise ValueError("extract_membrane needs a mesh with affine (P1) geometry")
    n_own = mesh.topology.index_map(tdim).size_local  # owned cells: each cut once
    dofs = phi1.function_space.dofmap.list.array.reshape(-1, nv)[:n_own]
    geo = mesh.geometry.dofmap.array.reshape(-1, nv)[:n_own]  # P1 dofs and vertices align per cell
    key = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)[geo]
    n_key = comm.allreduce(int(key.max()) + 1 if key.size else 0, op=MPI.MAX)
    ph, cc = phi1.x.array[dofs], c1.x.array[dofs]
    inside = ph > 0
    k = inside.sum(axis=1)
    cut = (k > 0) & (k < nv)
    order = np.argsort(key[cut], axis=1)  # canonical vertex order: the same cut on any rank
    key, ph, cc = (np.take_along_axis(a[cut], order, axis=1) for a in (key, ph, cc))
    X = np.take_along_axis(mesh.geometry.x[geo[cut]], order[:, :, None], axis=1)
    pattern = (np.take_along_axis(inside[cut], order, axis=1).astype(int) << np.arange(nv)).sum(axis=1)
    simplices, ekeys, pts, cvals = [], [], [], []
    for p, pieces in _cut_table(nv).items():
        rows = np.flatnonzero(pattern == p)
        if rows.size == 0:
            continue
        for piece in pieces:
            ids = []
            for i, j in piece:
                t = ph[rows, i] / (ph[rows, i] - ph[rows, j])
                ekeys.append(key[rows, i] * n_key + key[rows, j])
                pts.append(X[rows, i] + t[:, None] * (X[rows, j] - X[rows, i]))
                cvals.append(cc[rows, i] + t * (cc[rows, j] - cc[rows, i]))
                ids.append(ekeys[-1])
            simplices.append(np.stack(ids, axis=1))
    cat = lambda a, shape: np.concatenate(a) if a else np.zeros(shape)  # noqa: E731
    local = (cat(simplices, (0, tdim)).astype(np.int64).reshape(-1, tdim), cat(ekeys, (0,)).astype(np.int64),
             cat(pts, (0, 3)), cat(cvals, (0,)))
    gathered = comm.gather(local, root=0)
    if comm.rank != 0:
        return None
    simp = np.concatenate([g[0] for g in gathered])
    keys = np.concatenate([g[1] for g in gathered])
    uk, first = np.unique(keys, return_index=True)
    points = np.concatenate([g[2] for g in gathered])[first]
    cv = np.concatenate([g[3] for g in gathered])[first]
    cells = np.sort(np.searchsorted(uk, simp), axis=1)
    cells = cells[np.lexsort(cells.T[::-1])] if len(cells) else cells
    return Membrane(dim, points, cv, cells)


# ---------------------------------------------------------------- simplex geometry
def _measures(P, cells):
    """Area of triangles / length of segments."""
    if cells.shape[1] == 2:
        return np.linalg.norm(P[cells[:, 1]] - P[cells[:, 0]], axis=1)
    return 0.5 * np.linalg.norm(np.cross(P[cells[:, 1]] - P[cells[:, 0]], P[cells[:, 2]] - P[cells[:, 0]]), axis=1)


def _moments(P, cells, w):
    """Area, ∫x dA and ∫x xᵀ dA over simplices with measures w (exact for uniform density:
    ∫_T x xᵀ = |T| (Σ v vᵀ + s sᵀ) / (k (k + 1)), s = Σ v, k vertices)."""
    V = P[cells]  # (n, k, 3)
    k = cells.shape[1]
    s = V.sum(axis=1)
    second = np.einsum("nki,nkj->nij", V, V) + np.einsum("ni,nj->nij", s, s)
    return w.sum(), (w[:, None] * s / k).sum(axis=0), (w[:, None, None] * second).sum(axis=0) / (k * (k + 1))


def _covariance(P, cells, w, about=None):
    """∫(x − x₀)(x − x₀)ᵀ dA / ∫dA about x₀ (the own centroid unless ``about``)."""
    A, m1, m2 = _moments(P, cells, w)
    x0 = m1 / A if about is None else about
    return m2 / A - np.outer(m1 / A, x0) - np.outer(x0, m1 / A) + np.outer(x0, x0)


def _split_at_zero(mem: Membrane):
    """Cut every surface simplex at c_h = 0 (module docstring, step 2). Returns the points
    (Γ_h's, then the c = 0 points), the sub-simplices and their phase (+1 l_d, −1 l_o)."""
    P, c, cells = mem.points, mem.c, mem.cells
    k = cells.shape[1]
    pos = c[cells] > 0
    npos = pos.sum(axis=1)
    pure = (npos == 0) | (npos == k)
    out_cells, out_phase = [cells[pure]], [np.where(npos[pure] == k, 1, -1)]
    mixed = cells[~pure]
    mpos = pos[~pure]
    # the odd vertex: alone on its side (for a segment: the first vertex)
    odd = np.argmax(mpos, axis=1) if k == 2 else np.where(mpos.sum(axis=1) == 1, np.argmax(mpos, axis=1),
                                                          np.argmin(mpos, axis=1))
    rows = np.arange(len(mixed))
    o = mixed[rows, odd]
    others = np.stack([mixed[rows, (odd + j) % k] for j in range(1, k)], axis=1)
    e = np.sort(np.stack([np.repeat(o[:, None], k - 1, axis=1), others], axis=2).reshape(-1, 2), axis=1)
    ue, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.reshape(-1, k - 1)
    t = c[ue[:, 0]] / (c[ue[:, 0]] - c[ue[:, 1]])
    newP = P[ue[:, 0]] + t[:, None] * (P[ue[:, 1]] - P[ue[:, 0]])
    m = len(P) + inv  # the c = 0 points on the edges (o, others[j])
    so = np.where(c[o] > 0, 1, -1)
    if k == 2:
        out_cells += [np.stack([o, m[:, 0]], 1), np.stack([m[:, 0], others[:, 0]], 1)]
        out_phase += [so, -so]
    else:
        p, q = others[:, 0], others[:, 1]
        out_cells += [np.stack([o, m[:, 0], m[:, 1]], 1), np.stack([m[:, 0], p, q], 1),
                      np.stack([m[:, 0], q, m[:, 1]], 1)]
        out_phase += [so, -so, -so]
    return np.vstack([P, newP]), np.vstack(out_cells), np.concatenate(out_phase)


def _labels(cells, n_points):
    """Connected components of simplices sharing a vertex: labels 0.. in order of first
    appearance (canonical, since the simplices are)."""
    n = len(cells)
    if n == 0:
        return np.zeros(0, dtype=int), 0
    r = np.repeat(np.arange(n), cells.shape[1])
    g = coo_matrix((np.ones(r.size), (r, n + cells.ravel())), shape=(n + n_points,) * 2)
    _, lab = connected_components(g, directed=False)
    _, first, inv = np.unique(lab[:n], return_index=True, return_inverse=True)
    rank = np.empty(len(first), dtype=int)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inv], len(first)


def _topology(cells, lab, n_lab, n_points):
    """Per component: χ = V − E + F and the number of boundaries (3D: loops of edges used
    by one triangle of the component; 2D: vertices used by one segment). Within one phase
    a vertex or edge belongs to one component (simplices sharing it are joined)."""
    k = cells.shape[1]
    v_lab = np.full(n_points, -1)
    v_lab[cells.ravel()] = np.repeat(lab, k)
    nV = np.bincount(v_lab[v_lab >= 0], minlength=n_lab)
    if k == 2:
        cnt = np.bincount(cells.ravel(), minlength=n_points)
        return nV - np.bincount(lab, minlength=n_lab), np.bincount(v_lab[cnt == 1], minlength=n_lab)
    e = np.sort(cells[:, [0, 1, 1, 2, 0, 2]].reshape(-1, 2), axis=1)
    ue, cnt = np.unique(e[:, 0].astype(np.int64) * n_points + e[:, 1], return_counts=True)
    chi = nV - np.bincount(v_lab[ue // n_points], minlength=n_lab) + np.bincount(lab, minlength=n_lab)
    b = ue[cnt == 1]
    loops = np.zeros(n_lab, dtype=int)
    if len(b):
        b0, b1 = b // n_points, b % n_points
        g = coo_matrix((np.ones(len(b)), (b0, b1)), shape=(n_points, n_points))
        _, vl = connected_components(g, directed=False)
        pairs = np.unique(v_lab[b0].astype(np.int64) * n_points + vl[b0])
        loops = np.bincount(pairs // n_points, minlength=n_lab)
    return chi, loops


# ---------------------------------------------------------------- results
@dataclass
class Domain:
    """One domain on Γ_h. ``centroid_body`` = ((x̄−m)·ℓ, (x̄−m)·n, (x̄−m)·e_y) (2D: two
    entries); ``tip_cos`` = |cos| of the angle between x̄ − m and ℓ (1: at a tip, 0: at the
    waist; NaN for a centred domain); ``n_boundaries``: 3D loops, 2D arc end points;
    ``n_complement``: pieces of Γ_h \\ D of area ≥ min_fraction |Γ_h|; ``ring_axis``
    (lab frame, rings only) and its ``orientation`` (vertical / lateral / waist)."""
    phase: str
    area: float
    area_fraction: float
    centroid: np.ndarray
    centroid_body: np.ndarray
    tip_cos: float
    chi: int
    n_boundaries: int
    n_complement: int | None = None
    is_ring: bool = False
    ring_axis: np.ndarray | None = None
    orientation: str | None = None


@dataclass
class SurfaceDomains:
    """Domains on Γ_h (l_d and l_o, each by decreasing area) and the summary scalars."""
    dim: int
    area: float  # |Γ_h|
    centroid: np.ndarray  # m, of (1 + φ)/2
    theta_deg: float
    long_axis: np.ndarray | None
    ld: list[Domain] = field(default_factory=list)
    lo: list[Domain] = field(default_factory=list)
    n_small: int = 0  # components below min_fraction (not in ld / lo)
    n_membranes: int = 0  # connected components of Γ_h of area ≥ min_fraction |Γ_h| (2: a fission)
    summary: dict = field(default_factory=dict)

    @property
    def n_ld(self) -> int:
        return len(self.ld)

    @property
    def n_lo(self) -> int:
        return len(self.lo)

    @property
    def rings(self) -> list[Domain]:
        return [d for d in self.ld if d.is_ring]

    def columns(self) -> dict[str, float]:
        """One CSV row's worth (``SURFACE_COLUMNS``)."""
        return {k: self.summary[k] for k in SURFACE_COLUMNS}


def _frame(theta, dim):
    """ℓ, n and (3D) e_y as rows of a matrix, or None when θ is NaN."""
    if not math.isfinite(theta):
        return None
    ct, st = math.cos(math.radians(theta)), math.sin(math.radians(theta))
    if dim == 2:
        return np.array([[ct, st, 0], [-st, ct, 0]])
    return np.array([[ct, 0, st], [-st, 0, ct], [0, 1, 0]])


def _axis_deg(M, dim, tol=1e-2):
    """Angle (degrees, (−90, 90]) of the leading eigenvector of the shear-plane block of M,
    from x toward y (2D) / z (3D), as theta_deg; NaN when that block is isotropic to within
    ``tol`` (mesh noise on a symmetric pattern is ~1e-3)."""
    j = 1 if dim == 2 else 2
    w, vec = np.linalg.eigh(M[np.ix_([0, j], [0, j])])
    if w[1] - w[0] <= tol * (w[1] + w[0]):
        return math.nan
    th = math.degrees(math.atan2(vec[1, 1], vec[0, 1]))
    return th - 180 if th > 90 else th + 180 if th <= -90 else th


def _orientation(a, R):
    comp = np.abs(R @ a)  # |a·ℓ|, |a·n|, |a·e_y|
    return RING_ORIENTATION[("long", "normal", "vorticity")[int(np.argmax(comp))]]


_MOMENT_FORMS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _inside_moments(phi):
    """Centroid m and gyration tensor G of (1 + φ)/2 (as in Diagnostics); the forms are
    compiled once per φ Function."""
    mesh = phi.function_space.mesh
    d = mesh.geometry.dim
    pairs = [(a, b) for a in range(d) for b in range(a, d)]
    forms = _MOMENT_FORMS.get(phi)
    if forms is None:
        x, H = ufl.SpatialCoordinate(mesh), (1 + phi) / 2
        forms = [H * ufl.dx] + [H * x[a] * ufl.dx for a in range(d)] + [H * x[a] * x[b] * ufl.dx for a, b in pairs]
        forms = _MOMENT_FORMS[phi] = [fem.form(f) for f in forms]
    vals = mesh.comm.allreduce(np.array([fem.assemble_scalar(f) for f in forms]), op=MPI.SUM)
    if not vals[0] > 0:  # no inside region
        return np.full(d, np.nan), np.full((d, d), np.nan)
    m = vals[1:1 + d] / vals[0]
    G = np.empty((d, d))
    for (a, b), v in zip(pairs, vals[1 + d:]):
        G[a, b] = G[b, a] = v / vals[0] - m[a] * m[b]
    return m, G


def surface_domains(state, min_fraction: float = MIN_FRACTION, moments=None) -> SurfaceDomains:
    """Domains of c on the membrane Γ_h of ``state`` (a State, or anything with ``phi``
    and ``c`` Functions on one mesh). ``moments`` = (m, G), the centroid and gyration
    tensor of (1 + φ)/2 when the caller has them (Diagnostics.row does), else they are
    integrated here. Collective; every rank gets the same result."""
    phi, c = state.phi, state.c
    comm = phi.function_space.mesh.comm
    m, G = _inside_moments(phi) if moments is None else (np.asarray(moments[0]), np.asarray(moments[1]))
    mem = extract_membrane(phi, c)
    out = _analyse(mem, m, G, min_fraction) if comm.rank == 0 else None
    return comm.bcast(out, root=0)


def surface_columns(state, min_fraction: float = MIN_FRACTION, moments=None) -> dict[str, float]:
    """``surface_domains(state, ...).columns()``: the fixed CSV columns of docs/regimes.md."""
    return surface_domains(state, min_fraction, moments).columns()


def _analyse(mem: Membrane, m, G, min_fraction) -> SurfaceDomains:
    dim = mem.dim
    m3 = np.zeros(3)
    m3[:dim] = m
    from femvesicle.diagnostics import inclination_deg  # diagnostics imports this module

    theta = inclination_deg(G, dim) if np.isfinite(G).all() else math.nan
    R = _frame(theta, dim)
    res = SurfaceDomains(dim, 0.0, m, theta, None if R is None else R[0, :dim].copy())
    if len(mem.cells) == 0:  # no membrane in the mesh
        res.summary = {k: 0 if k.startswith("n_") else math.nan for k in SURFACE_COLUMNS}
        return res
    # separate membranes (a fission): components of Γ_h itself, before the cut at c = 0
    mlab, nm = _labels(mem.cells, len(mem.points))
    marea = np.bincount(mlab, weights=_measures(mem.points, mem.cells), minlength=nm)
    res.n_membranes = int((marea >= min_fraction * marea.sum()).sum())
    P, cells, phase = _split_at_zero(mem)
    w = _measures(P, cells)
    S = res.area = float(w.sum())
    comps = {}  # phase -> (its simplices, their labels, n, χ, boundaries, areas per component)
    for ph in (1, -1):
        sel = phase == ph
        lab, n = _labels(cells[sel], len(P))
        chi, nb = _topology(cells[sel], lab, n, len(P)) if n else (np.zeros(0, int),) * 2
        comps[ph] = (sel, lab, n, chi, nb, np.bincount(lab, weights=w[sel], minlength=n))
    # Adjacency of l_d and l_o components through the c = 0 points they share.
    owner = {}
    for ph in (1, -1):
        sel, lab = comps[ph][0], comps[ph][1]
        o = np.full(len(P), -1)
        o[cells[sel].ravel()] = np.repeat(lab, cells.shape[1])
        owner[ph] = o
    both = (owner[1] >= 0) & (owner[-1] >= 0)
    n_ld = comps[1][2]
    adj = np.unique(np.column_stack([owner[1][both], n_ld + owner[-1][both]]), axis=0) if both.any() \
        else np.zeros((0, 2), int)
    node_area = np.concatenate([comps[1][5], comps[-1][5]])
    n_nodes = len(node_area)

    def complement_pieces(i):
        keep = (adj[:, 0] != i) & (adj[:, 1] != i)
        g = coo_matrix((np.ones(keep.sum()), (adj[keep, 0], adj[keep, 1])), shape=(n_nodes, n_nodes))
        _, lab = connected_components(g, directed=False)
        areas = np.bincount(lab[np.arange(n_nodes) != i], weights=node_area[np.arange(n_nodes) != i])
        return int((areas >= min_fraction * S).sum())

    size = math.sqrt(S)
    for ph, name in ((1, "ld"), (-1, "lo")):
        sel, lab, n, chi, nb, areas = comps[ph]
        sc, sw = cells[sel], w[sel]
        doms = []
        for i in range(n):
            if areas[i] < min_fraction * S:
                res.n_small += 1
                continue
            ci = sc[lab == i]
            A, m1, _ = _moments(P, ci, sw[lab == i])
            x = m1 / A
            r = (x - m3)[:dim]
            body = np.full(dim, np.nan) if R is None else (R[:, :dim] @ r)
            tip = abs(body[0]) / np.linalg.norm(r) if R is not None and np.linalg.norm(r) > 1e-3 * size else math.nan
            d = Domain(name, float(A), float(A / S), x[:dim], body, float(tip), int(chi[i]), int(nb[i]))
            if dim == 3 and ph == 1 and nb[i] >= 2:  # fewer than two loops cannot separate Γ_h
                d.n_complement = complement_pieces(i)
                d.is_ring = d.n_complement == 2
                if d.is_ring:
                    _, vec = np.linalg.eigh(_covariance(P, ci, sw[lab == i]))
                    a = vec[:, 0]
                    d.ring_axis = a * np.sign(a[np.argmax(np.abs(a))])
                    d.orientation = None if R is None else _orientation(d.ring_axis, R)
            doms.append(d)
        # by area, then centroid; rounded so that round-off (which differs between
        # partitions: φ is interpolated cell by cell) does not reorder equal domains
        doms.sort(key=lambda d: (-round(d.area_fraction, 9), tuple(np.round(d.centroid, 9))))
        setattr(res, name, doms)
    res.summary = _summary(res, P, cells, phase, w, m3, R, G)
    return res


def _summary(res, P, cells, phase, w, m3, R, G) -> dict[str, float]:
    """The SURFACE_COLUMNS values (definitions in docs/regimes.md)."""
    dim, S, nan = res.dim, res.area, math.nan
    ld = phase == 1
    A_ld = float(w[ld].sum())
    out = {"n_ld_surface": res.n_ld, "n_lo_surface": res.n_lo, "n_ld_rings": len(res.rings),
           "n_membranes": res.n_membranes,
           "ld_largest_fraction": res.ld[0].area_fraction if res.ld else 0.0,
           "ld_tip_fraction": nan, "ld_axis_deg": nan, "ld_planarity": nan,
           "ring_axis_vorticity_cos": nan, "ring_axis_long_cos": nan, "shape_prolateness": nan}
    if dim == 3 and np.isfinite(G).all():
        lam = np.linalg.eigvalsh(G)[::-1]
        if lam[0] - lam[2] > 0.05 * lam[0]:  # else sphere-like (P1 on a coarse grid: ~2.5% anisotropy)
            out["shape_prolateness"] = float((lam[0] - lam[1]) / (lam[0] - lam[2]))
    if A_ld <= 1e-6 * S:  # no l_d
        return out
    M = _covariance(P, cells[ld], w[ld], about=m3)  # l_d second moment about the vesicle centroid
    out["ld_axis_deg"] = _axis_deg(M, dim)
    if R is not None:
        # tip zones: at each end (sign of ξ = (x − m)·ℓ) the cap ξ ≷ ±ξ*_± of Γ_h whose
        # area equals the l_d area on that side; the l_d fraction inside them
        xi = (P[cells].mean(axis=1) - m3) @ R[0]
        inside = 0.0
        for side in (xi > 0, xi <= 0):
            idx = np.flatnonzero(side)
            order = idx[np.argsort(-np.abs(xi[idx]), kind="stable")]
            cum = np.cumsum(w[order])
            target = w[order][ld[order]].sum()
            k = int(np.searchsorted(cum, target))
            zone = order[:k]
            inside += w[zone][ld[zone]].sum()
            if k < len(order):  # the part of the cut cell inside the zone: continuous in φ_h
                part = target - (cum[k - 1] if k else 0.0)
                inside += part * ld[order[k]]
        out["ld_tip_fraction"] = float(inside / A_ld)
    if dim == 3:
        mu, vec = np.linalg.eigh(M)
        out["ld_planarity"] = float(1 - mu[0] / mu[1]) if mu[1] > 0 else nan
        # the plane normal is arbitrary when the two smallest moments are (nearly) equal
        a = res.rings[0].ring_axis if res.rings else vec[:, 0] if out["ld_planarity"] > 0.05 else None
        if a is not None:
            out["ring_axis_vorticity_cos"] = float(abs(a[1]))
            if R is not None:
                out["ring_axis_long_cos"] = float(abs(a @ R[0]))
    return out


__all__ = ["SURFACE_COLUMNS", "MIN_FRACTION", "RING_ORIENTATION", "Membrane", "Domain", "SurfaceDomains",
           "extract_membrane", "surface_domains", "surface_columns"]
