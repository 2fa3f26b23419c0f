"""A mesh that follows the moving membrane: build, monitor, remesh.

Run-loop API (the steps hold forms on the old State, so rebuild them afterwards)::

    policy = adapt.RemeshPolicy(cfg, every=None)        # or every=k steps
    ...
    if policy.due(state):
        state = adapt.remesh(state, cfg)
        steps = make_stepper(state, cfg)                # rebuild forms on the new mesh

Mesh (:func:`membrane_mesh`, chosen by ``mesh.remesher``):

``"gmsh"`` (default, :func:`gmsh_mesh`): the graded gmsh band mesh of
:func:`femvesicle.meshes.box.build_box_mesh`, with the size driven by the distance to
the current membrane points (a gmsh size callback querying a k-d tree): h_membrane
within ``band_width``, linear to h_bulk over ``TRANSITION_CELLS · h_bulk``.  Built on
rank 0 and distributed; periodic faces matched for ``physics.boundary =
"walls_periodic"``; facets tagged by gmsh's physical groups (WALL_TAGS).

``"refine"`` (:func:`adapted_mesh`): a structured coarse box (``create_rectangle`` /
``create_box``) whose cells have mean edge ≈ ``BASE_FILL · h_membrane · 2^k ≤ h_bulk``
is refined ``k`` times (Plaza refinement of the edges of marked cells, redistributed)
where the distance to the membrane is below ``band_width`` plus one cell of the
current level, until the cells there have mean edge ≤ ``ACCEPT · h_membrane``.
The distance is measured to the zero level set of the *current* φ: the points where
φ changes sign along the edges of the owned cells, all-gathered (O(surface) points),
queried with a k-d tree (:class:`MembraneDistance`).  Wall facets are tagged again
with :data:`femvesicle.meshes.box.WALL_TAGS`.

Monitor (:class:`BandMonitor`): fires when some vertex with |φ| < ``phi_threshold``
(0.9: |d| ≲ 2.1 ε_φ) belongs to a cell whose mean edge exceeds ``size_factor``
(1.5) × h_membrane, i.e. when the membrane layer reaches the coarse cells beyond the
band (allreduced; logged on rank 0 on logger "femvesicle").
"""
from __future__ import annotations

import functools
import logging
import math
import time

import numpy as np
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import geometry
from femvesicle.meshes.box import WALL_TAGS, build_box_mesh
from femvesicle.transfer import relative_change, transfer_state

log = logging.getLogger("femvesicle")

#: mean edge of a structured cell per leg length a: right triangles (a, a, √2 a);
#: Kuhn tetrahedra (3 a, 2 √2 a, 1 √3 a).
MEAN_EDGE = {2: (2 + math.sqrt(2)) / 3, 3: (3 + 2 * math.sqrt(2) + math.sqrt(3)) / 6}
#: the finest level's mean edge is aimed at BASE_FILL · h_membrane (the box length
#: is divided into whole cells, so it comes out at most this).
BASE_FILL = 1.0
#: a cell near the membrane is refined while its mean edge exceeds ACCEPT · h_membrane
#: (> 1: a cell one level up has ~2 h, and Plaza children of tetrahedra can be a little
#: longer than half their parent).
ACCEPT = 1.25
MAX_LEVELS = 12
#: a cell is near the membrane when its nearest vertex is within band_width plus this
#: many of its own longest edges (0 already refines every cell whose midpoint is in the
#: band; 0.5 adds a half-cell buffer per level: 2D +10% vertices, 3D +44%).
MARGIN_CELLS = 0.5
#: re-meshing snaps the membrane crossings to a grid of this many h_membrane
#: (MembraneDistance ``quantum``): the band widens by √d/2 of it (2D 0.18 h, 3D 0.22 h)
#: and the new mesh no longer depends on round-off in φ (the rank count).
SNAP_CELLS = 0.25


# ---------------------------------------------------------------- geometry helpers
def mesh_checksum(msh) -> str:
    """SHA-1 (12 hex digits) of the mesh's geometry nodes, sorted and rounded to 1e-12:
    the same for the same mesh on any number of ranks (collective)."""
    import hashlib

    n = msh.geometry.index_map().size_local
    x = msh.comm.gather(np.round(msh.geometry.x[:n], 12), root=0)
    digest = None
    if msh.comm.rank == 0:
        x = np.vstack(x) + 0.0  # + 0.0: −0.0 → 0.0
        x = x[np.lexsort(x.T[::-1])]
        digest = hashlib.sha1(np.ascontiguousarray(x).tobytes()).hexdigest()[:12]
    return msh.comm.bcast(digest, root=0)


def _cell_vertex_coords(msh, owned_only=True):
    tdim = msh.topology.dim
    imap = msh.topology.index_map(tdim)
    n = imap.size_local if owned_only else imap.size_local + imap.num_ghosts
    dofs = msh.geometry.dofmap.array.reshape(-1, tdim + 1)[:n]
    return msh.geometry.x[dofs], dofs


def _mean_edges(v: np.ndarray) -> np.ndarray:
    k = v.shape[1]
    i, j = np.triu_indices(k, 1)
    return np.linalg.norm(v[:, i] - v[:, j], axis=2).mean(axis=1)


def _max_edges(v: np.ndarray) -> np.ndarray:
    k = v.shape[1]
    i, j = np.triu_indices(k, 1)
    return np.linalg.norm(v[:, i] - v[:, j], axis=2).max(axis=1)


def wall_facet_tags(msh, half_lengths):
    """MeshTags of the box faces x∓ = 1/2, y∓ = 3/4, z∓ = 5/6 (WALL_TAGS)."""
    tdim = msh.topology.dim
    msh.topology.create_connectivity(tdim - 1, tdim)
    L = np.asarray(half_lengths, dtype=float)
    idx, vals = [], []
    for axis in range(tdim):
        tol = 1e-10 * L[axis]
        for side, sgn in (("-", -1.0), ("+", 1.0)):
            f = dmesh.locate_entities_boundary(
                msh, tdim - 1, lambda x, a=axis, s=sgn: np.abs(x[a] - s * L[a]) < tol)
            idx.append(f)
            vals.append(np.full(len(f), WALL_TAGS["xyz"[axis] + side], dtype=np.int32))
    idx, vals = np.concatenate(idx), np.concatenate(vals)
    # an edge/corner facet lies on one face only (facets are flat), but be safe: unique
    idx, first = np.unique(idx, return_index=True)
    return dmesh.meshtags(msh, tdim - 1, idx.astype(np.int32), vals[first])


# ---------------------------------------------------------------- distance
def _vertex_dofs(V, n_cells):
    """Dofs at the tdim + 1 vertices of the first n_cells cells (P1 or P2: vertex dofs
    come first in each cell's Lagrange dof list)."""
    tdim = V.mesh.topology.dim
    per_cell = V.dofmap.dof_layout.num_dofs
    return V.dofmap.list.array.reshape(-1, per_cell)[:n_cells, : tdim + 1]


class PointsDistance:
    """|distance| to a set of points on the membrane (scipy k-d tree).

    ``points`` (N, 3), the same on every rank.  ``__call__(x)`` takes (N, 3) or (3, N)
    points and returns the unsigned distance (inf if there are no points).  Its
    accuracy is the spacing of the points, ample for a band several cells wide.
    ``slack``: how far the points may be from the membrane they stand for (snapped
    points, :class:`MembraneDistance`); the distance returned is d − slack (≥ 0), so a
    band measured with it never misses the membrane, and the gmsh remesher widens its
    band by ``slack``."""

    def __init__(self, points, slack: float = 0.0):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, dtype=float).reshape(-1, 3)
        self.slack = float(slack)
        self.tree = cKDTree(self.points) if len(self.points) else None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim == 2 and x.shape[0] == 3 and x.shape[1] != 3:
            x = x.T
        if self.tree is None:
            return np.full(len(x), np.inf)
        d = self.tree.query(x)[0]
        return np.maximum(d - self.slack, 0.0) if self.slack else d


class MembraneDistance(PointsDistance):
    """|distance| to the zero level set of φ (P1 or P2: its vertex values), from its
    edge crossings.

    The crossing points of the owned cells' edges are all-gathered (every rank holds
    the same set); their spacing is ~h_membrane.

    ``quantum`` q (a length, e.g. h_membrane / 4): the crossings are replaced by the
    centres of the cells of the grid qℤᵈ that hold one (each once), and ``slack`` =
    √d q / 2. φ differs between partitions, and from run to run, by solver round-off,
    which moves every crossing by ~1e-12–1e-9; rounding the crossings to a fixed number
    of digits still changes some of thousands of them, and the gmsh mesh reacts to any
    change of its sizes. A grid cell changes only for a crossing within that distance
    of a grid plane (probability ~ N · 1e-9 / q per re-mesh), so the point set, and the
    mesh built from it, is the same on any number of ranks. Without ``quantum`` the raw
    crossings are kept (rounded to 1e-10)."""

    def __init__(self, phi, quantum: float | None = None):
        V = phi.function_space
        msh = V.mesh
        comm = msh.comm
        tdim = msh.topology.dim
        n_own = msh.topology.index_map(tdim).size_local
        cells = _vertex_dofs(V, n_own)
        # vertex coordinates from the geometry (exact mesh nodes; tabulated dof
        # coordinates carry cell-dependent round-off)
        gx = msh.geometry.x
        gd = msh.geometry.dofmap.array.reshape(-1, tdim + 1)[:n_own]
        f = phi.x.array
        i, j = np.triu_indices(tdim + 1, 1)
        a, b = cells[:, i].ravel(), cells[:, j].ravel()
        Xa, Xb = gx[gd[:, i].ravel()], gx[gd[:, j].ravel()]
        # Orient every edge by its end coordinates: an edge seen from several cells or
        # ranks gives the same crossing, not one rounded differently.
        swap = (Xb[:, 0] < Xa[:, 0]) | ((Xb[:, 0] == Xa[:, 0]) & (
            (Xb[:, 1] < Xa[:, 1]) | ((Xb[:, 1] == Xa[:, 1]) & (Xb[:, 2] < Xa[:, 2]))))
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        Xa, Xb = np.where(swap[:, None], Xb, Xa), np.where(swap[:, None], Xa, Xb)
        fa, fb = f[a], f[b]
        cross = (fa * fb < 0) | ((fa == 0) & (fb != 0)) | ((fb == 0) & (fa != 0))
        fa, fb, Xa, Xb = fa[cross], fb[cross], Xa[cross], Xb[cross]
        s = fa / (fa - fb)
        pts = Xa + s[:, None] * (Xb - Xa)
        zero = f[cells] == 0  # zero vertices themselves
        pts = np.vstack([pts, gx[gd[zero]]])
        # Rounded to 1e-10 (far below the point spacing): φ differs between partitions
        # by round-off (~1e-15), and the gmsh mesh reacts to any change of its sizes;
        # rounded, the gathered set is the same on any number of ranks but for values
        # within 1e-15 of a rounding boundary.
        if quantum is None:
            pts = np.round(pts, 10)
            pts = np.unique(pts, axis=0) if len(pts) else pts.reshape(0, 3)
            slack = 0.0
        else:
            if not quantum > 0:
                raise ValueError(f"MembraneDistance: quantum = {quantum!r} must be > 0")
            cells = np.unique(np.floor(pts / quantum).astype(np.int64), axis=0).reshape(-1, 3)
            pts = (cells + 0.5) * quantum  # exact function of the integers: same on every rank
            pts[:, tdim:] = 0.0  # 2D: z stays 0
            slack = math.sqrt(tdim) * quantum / 2
        self.quantum = quantum
        allp = comm.allgather(pts)
        allp = np.vstack(allp) if allp else np.zeros((0, 3))
        super().__init__(np.unique(allp, axis=0) if len(allp) else allp, slack)


def surface_points(vesicle, dim: int, spacing: float) -> np.ndarray:
    """Points (N, 3) on the configured vesicle's surface, neighbours at most ~``spacing``
    apart: 2D equal arc length; 3D a Fibonacci lattice of the unit sphere scaled by
    the semi-axes (its hexagonal spacing 1.075 √(4π/N), times at most the longest axis)."""
    a = geometry.semi_axes(vesicle, dim)
    if dim == 2:
        t = np.linspace(0.0, 2 * math.pi, 20001)
        y = np.vstack([a[0] * np.cos(t), a[1] * np.sin(t)])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(y, axis=1), axis=0))])
        n = max(8, int(math.ceil(s[-1] / spacing)))
        tn = np.interp(np.arange(n) * s[-1] / n, s, t)
        y = np.vstack([a[0] * np.cos(tn), a[1] * np.sin(tn)])
    else:
        n = max(32, int(math.ceil(4 * math.pi * (1.075 * a.max() / spacing) ** 2)))
        k = np.arange(n) + 0.5
        z = 1 - 2 * k / n
        r = np.sqrt(1 - z**2)
        th = math.pi * (3 - math.sqrt(5)) * k
        y = a[:, None] * np.vstack([r * np.cos(th), r * np.sin(th), z])
    x = geometry.rotation(dim, vesicle.angle_deg) @ y + np.asarray(vesicle.center[:dim], dtype=float)[:, None]
    out = np.zeros((x.shape[1], 3))
    out[:, :dim] = x.T
    return out


class AnalyticDistance:
    """|signed distance| to the configured (initial) vesicle, as MembraneDistance
    (exact); ``points``: :func:`surface_points` at spacing h_membrane / 2, for the
    gmsh remesher."""

    def __init__(self, cfg, spacing: float | None = None):
        self.vesicle, self.dim = cfg.vesicle, cfg.mesh.dim
        self.spacing = cfg.mesh.h_membrane / 2 if spacing is None else spacing
        self._points = None

    @property
    def points(self) -> np.ndarray:
        if self._points is None:
            self._points = surface_points(self.vesicle, self.dim, self.spacing)
        return self._points

    def __call__(self, x):
        x = np.asarray(x, dtype=float)
        if x.ndim == 2 and x.shape[1] == 3:
            x = x.T
        return np.abs(geometry.signed_distance(x, self.vesicle, self.dim))


# ---------------------------------------------------------------- the mesh
def base_levels(h_membrane: float, h_bulk: float) -> int:
    """Number k of refinement levels: the largest with 2^k BASE_FILL h_membrane ≤ h_bulk."""
    return max(0, int(math.floor(math.log2(h_bulk / (BASE_FILL * h_membrane)) + 1e-9)))


def base_mesh(comm, dim, half_lengths, h_membrane, h_bulk):
    """Structured box whose k-times refined cells have mean edge ≤ BASE_FILL h_membrane."""
    k = base_levels(h_membrane, h_bulk)
    a0 = BASE_FILL * h_membrane * 2**k / MEAN_EDGE[dim]  # leg length of the base cells
    L = np.asarray(half_lengths, dtype=float)
    n = [int(math.ceil(2 * L[i] / a0 - 1e-9)) for i in range(dim)]
    if dim == 2:
        msh = dmesh.create_rectangle(comm, [-L, L], n, dmesh.CellType.triangle)
    else:
        msh = dmesh.create_box(comm, [-L, L], n, dmesh.CellType.tetrahedron)
    return msh, k, n


def adapted_mesh(comm, cfg, distance, band_width=None, margin_cells: float = MARGIN_CELLS):
    """Box mesh refined around the membrane given by ``distance`` (callable, points
    (N, 3) → unsigned distance).  Returns (mesh, facet_tags, info) (collective)."""
    m = cfg.mesh
    dim, h = m.dim, m.h_membrane
    band = m.band_width if band_width is None else band_width
    t0 = time.perf_counter()
    msh, k, n = base_mesh(comm, dim, m.half_lengths, h, m.h_bulk)
    levels = 0
    for it in range(MAX_LEVELS):
        v, gd = _cell_vertex_coords(msh, owned_only=True)
        # distance at the local geometry nodes once, then per cell
        d_nodes = distance(msh.geometry.x)
        dmin = d_nodes[gd].min(axis=1) if len(gd) else np.zeros(0)
        mean_e = _mean_edges(v) if len(v) else np.zeros(0)
        reach = band + margin_cells * _max_edges(v) if len(v) else np.zeros(0)
        mark = (dmin < reach) & (mean_e > ACCEPT * h)
        n_mark = comm.allreduce(int(mark.sum()), op=MPI.SUM)
        if n_mark == 0:
            break
        tdim = msh.topology.dim
        msh.topology.create_entities(1)
        msh.topology.create_connectivity(tdim, 1)
        c2e = msh.topology.connectivity(tdim, 1).array.reshape(-1, (tdim + 1) * tdim // 2)
        edges = np.unique(c2e[: len(mark)][mark]).astype(np.int32)
        msh = dmesh.refine(msh, edges, redistribute=True)
        levels += 1
    else:
        raise RuntimeError(f"adapted_mesh: still refining after {MAX_LEVELS} levels")
    ft = wall_facet_tags(msh, m.half_lengths)
    tdim = msh.topology.dim
    info = {"remesher": "refine", "levels": levels, "base_levels": k, "base_cells_per_axis": n,
            "cells": msh.topology.index_map(tdim).size_global,
            "vertices": msh.topology.index_map(0).size_global,
            "seconds": time.perf_counter() - t0, "checksum": mesh_checksum(msh)}
    return msh, ft, info


def adapted_mesh_from_config(comm, cfg):
    """The adaptive alternative to meshes.box.mesh_from_config: refined around the
    configured initial vesicle (analytic distance).  Returns (mesh, facet_tags, info)."""
    return adapted_mesh(comm, cfg, AnalyticDistance(cfg))


REMESHERS = ("gmsh", "refine")


def gmsh_mesh(comm, cfg, distance, band_width=None):
    """gmsh band mesh (meshes.box.build_box_mesh) around the membrane points
    ``distance.points`` ((N, 3), the same on every rank: MembraneDistance,
    AnalyticDistance, PointsDistance); periodic faces for ``physics.boundary =
    "walls_periodic"``.  Returns (mesh, facet_tags, info) (collective; gmsh on rank 0)."""
    m = cfg.mesh
    band = m.band_width if band_width is None else band_width
    periodic = cfg.physics.boundary == "walls_periodic"
    if not hasattr(distance, "points"):
        raise TypeError(f"gmsh_mesh: distance {distance!r} has no .points (the membrane points "
                        "the size is measured from): use MembraneDistance, AnalyticDistance or PointsDistance")
    points = np.asarray(distance.points, dtype=float)
    slack = float(getattr(distance, "slack", 0.0))
    band = band + slack  # snapped points: the band still covers the true membrane's
    t0 = time.perf_counter()
    msh, _, ft = build_box_mesh(comm, m.dim, m.half_lengths, m.h_membrane, m.h_bulk, band,
                                refine="band", rank=0, periodic=periodic, membrane_points=points)
    tdim = msh.topology.dim
    info = {"remesher": "gmsh", "membrane_points": len(points), "periodic": periodic,
            "band_width": band, "cells": msh.topology.index_map(tdim).size_global,
            "vertices": msh.topology.index_map(0).size_global,
            "seconds": time.perf_counter() - t0, "checksum": mesh_checksum(msh)}
    return msh, ft, info


def membrane_mesh(comm, cfg, distance, remesher=None, **mesh_kwargs):
    """The new mesh around the membrane given by ``distance``, made by ``remesher``
    ("gmsh": :func:`gmsh_mesh`, "refine": :func:`adapted_mesh`; default
    ``cfg.mesh.remesher``).  Returns (mesh, facet_tags, info) (collective)."""
    remesher = cfg.mesh.remesher if remesher is None else remesher
    if remesher == "gmsh":
        return gmsh_mesh(comm, cfg, distance, **mesh_kwargs)
    if remesher == "refine":
        return adapted_mesh(comm, cfg, distance, **mesh_kwargs)
    raise ValueError(f"remesher = {remesher!r} must be one of {', '.join(REMESHERS)}")


# ---------------------------------------------------------------- uniform reference
#: cube sides (in h_membrane) of the small uniform gmsh meshes fitted by _gmsh_uniform_fit
UNIFORM_FIT_CUBES = {2: (10, 20, 30, 40), 3: (8, 12, 16, 20)}


def _box_measures(half_lengths):
    """(volume, boundary measure, edge/corner term) of Π [−L_i, L_i]: 3D (V, area, total
    edge length); 2D (area, perimeter, 1 for the 4 corners)."""
    s = [2.0 * v for v in half_lengths]
    if len(s) == 2:
        return s[0] * s[1], 2 * (s[0] + s[1]), 1.0
    a, b, c = s
    return a * b * c, 2 * (a * b + b * c + c * a), 4 * (a + b + c)


@functools.lru_cache(maxsize=None)
def _gmsh_uniform_fit(dim: int, h: float) -> dict:
    """Vertices and edges of gmsh's uniform mesh at h as ρ·volume + σ·boundary + τ·edges
    (least squares over cubes of UNIFORM_FIT_CUBES · h; built on this rank alone)."""
    rows, n_v, n_e = [], [], []
    for k in UNIFORM_FIT_CUBES[dim]:
        half = (0.5 * k * h,) * dim
        msh, _, _ = build_box_mesh(MPI.COMM_SELF, dim, half, h, h, h, refine="uniform")
        msh.topology.create_entities(1)
        rows.append(_box_measures(half))
        n_v.append(msh.topology.index_map(0).size_local)
        n_e.append(msh.topology.index_map(1).size_local)
    A = np.asarray(rows)
    coef_v, *_ = np.linalg.lstsq(A, np.asarray(n_v, dtype=float), rcond=None)
    coef_e, *_ = np.linalg.lstsq(A, np.asarray(n_e, dtype=float), rcond=None)
    res = np.abs(A @ coef_v - n_v) / np.asarray(n_v)
    return {"vertices": coef_v, "edges": coef_e, "max_rel_residual": float(res.max()),
            "cubes": UNIFORM_FIT_CUBES[dim], "vertices_per_h_dim": float(coef_v[0] * h**dim)}


def uniform_dofs(cfg, remesher=None) -> dict:
    """P1 and P2-vector DOFs of the uniform mesh with the membrane's cells everywhere.

    "refine": the structured base refined everywhere (exact count).  "gmsh"
    (default ``cfg.mesh.remesher``): gmsh's uniform mesh at h_membrane, too big to
    build for the paper box, estimated from small uniform cubes (:func:`_gmsh_uniform_fit`:
    vertices and edges fitted as volume + boundary + edge terms, scaled to the box;
    P2 = vertices + edges).  Not collective: the gmsh fit runs on the calling rank."""
    remesher = cfg.mesh.remesher if remesher is None else remesher
    m = cfg.mesh
    if remesher == "gmsh":
        fit = _gmsh_uniform_fit(m.dim, float(m.h_membrane))
        meas = np.asarray(_box_measures(m.half_lengths))
        n_v, n_e = float(meas @ fit["vertices"]), float(meas @ fit["edges"])
        return {"P1": int(round(n_v)), "P2_vector": int(round(m.dim * (n_v + n_e))),
                "method": "gmsh uniform, fitted on small cubes", "fit": fit}
    if remesher != "refine":
        raise ValueError(f"remesher = {remesher!r} must be one of {', '.join(REMESHERS)}")
    k = base_levels(m.h_membrane, m.h_bulk)
    a0 = BASE_FILL * m.h_membrane * 2**k / MEAN_EDGE[m.dim]
    n = [int(math.ceil(2 * L / a0 - 1e-9)) * 2**k for L in m.half_lengths]
    p1 = math.prod(ni + 1 for ni in n)
    p2 = math.prod(2 * ni + 1 for ni in n) * m.dim
    return {"P1": p1, "P2_vector": p2, "method": "structured, exact"}


# ---------------------------------------------------------------- monitor / policy
class BandMonitor:
    """Is the membrane layer (|φ| < phi_threshold) leaving the refined band?"""

    def __init__(self, cfg, phi_threshold: float = 0.9, size_factor: float = 1.5):
        self.h = cfg.mesh.h_membrane
        self.phi_threshold, self.size_factor = phi_threshold, size_factor
        self.last = {}

    def check(self, state) -> dict:
        V, msh, comm = state.V, state.mesh, state.comm
        tdim = msh.topology.dim
        n_own = msh.topology.index_map(tdim).size_local
        v, _ = _cell_vertex_coords(msh, owned_only=True)
        cells = _vertex_dofs(V, n_own)
        near = (np.abs(state.phi.x.array[cells]) < self.phi_threshold).any(axis=1)
        size = _mean_edges(v[near]) if near.any() else np.zeros(0)
        coarse = size > self.size_factor * self.h
        out = {
            "n_coarse_cells": comm.allreduce(int(coarse.sum()), op=MPI.SUM),
            "max_cell_size": comm.allreduce(float(size.max()) if size.size else 0.0, op=MPI.MAX),
            "n_membrane_cells": comm.allreduce(int(near.sum()), op=MPI.SUM),
        }
        out["fires"] = out["n_coarse_cells"] > 0
        out["max_cell_size_over_h"] = out["max_cell_size"] / self.h
        self.last = out
        return out


def needs_remesh(state, cfg, phi_threshold: float = 0.9, size_factor: float = 1.5) -> bool:
    """True (on every rank) when the membrane reaches cells coarser than size_factor·h_membrane."""
    r = BandMonitor(cfg, phi_threshold, size_factor).check(state)
    if r["fires"] and state.comm.rank == 0:
        log.info("remesh check: step %d, %d membrane cells (|phi| < %g) coarser than %g h_membrane "
                 "(largest %.2f h)", state.step, r["n_coarse_cells"], phi_threshold, size_factor,
                 r["max_cell_size_over_h"])
    return r["fires"]


class RemeshPolicy:
    """Remesh every ``every`` steps (None: never on a schedule) or when the monitor fires
    (``check=False``: schedule only).  ``due(state)`` is collective."""

    def __init__(self, cfg, every: int | None = None, check: bool = True,
                 phi_threshold: float = 0.9, size_factor: float = 1.5):
        self.cfg, self.every, self.check = cfg, every, check
        self.monitor = BandMonitor(cfg, phi_threshold, size_factor)
        self.last_step = None
        self.reason = None

    def due(self, state) -> bool:
        self.reason = None
        if self.every and state.step > 0 and state.step % self.every == 0 and state.step != self.last_step:
            self.reason = f"every {self.every} steps"
        elif self.check and self.monitor.check(state)["fires"]:
            r = self.monitor.last
            self.reason = (f"membrane reached {r['n_coarse_cells']} cells coarser than "
                           f"{self.monitor.size_factor} h_membrane (largest {r['max_cell_size_over_h']:.2f} h)")
        if self.reason is not None:
            self.last_step = state.step
            if state.comm.rank == 0:
                log.info("remesh due at step %d: %s", state.step, self.reason)
        return self.reason is not None


# ---------------------------------------------------------------- remesh
def _dofs(state) -> dict:
    """P1 (phase-field space), u (the velocity space's dofs, P2 or P1 vector) and cell counts."""
    return {"P1": state.V.dofmap.index_map.size_global,
            "u": state.Vu.dofmap.index_map.size_global * state.Vu.dofmap.index_map_bs,
            "cells": state.mesh.topology.index_map(state.mesh.topology.dim).size_global}


def remesh(state, cfg, project_velocity=None, remesher=None, **mesh_kwargs):
    """New mesh around the current membrane (``remesher``, default ``cfg.mesh.remesher``:
    :func:`membrane_mesh`), every field moved onto it, ∫φ and ∫ζ_φ c restored
    (transfer.transfer_state).  Returns the new State; the report is
    ``new.extras["remesh"]`` (and ``new.extras["transfer"]``)."""
    comm = state.comm
    t0 = time.perf_counter()
    dist = MembraneDistance(state.phi, quantum=SNAP_CELLS * cfg.mesh.h_membrane)
    msh, ft, info = membrane_mesh(comm, cfg, dist, remesher, **mesh_kwargs)
    t_mesh = time.perf_counter() - t0
    new = transfer_state(state, msh, ft, cfg, project_velocity=project_velocity,
                         phi_transfer=cfg.mesh.phi_transfer)
    tr = new.extras["transfer"]
    rep = {"dofs_before": _dofs(state), "dofs_after": _dofs(new), "mesh": info,
           "seconds_mesh": t_mesh, "seconds_total": time.perf_counter() - t0,
           "rel_change_interpolated": relative_change(tr["before"], tr["interpolated"]),
           "rel_change_after": relative_change(tr["before"], tr["after"])}
    new.extras["remesh"] = rep
    if comm.rank == 0:
        b, a = tr["before"], tr["after"]
        how = (f"{info['levels']} levels" if info["remesher"] == "refine"
               else f"{info['membrane_points']} membrane points")
        log.info("remesh (%s) at step %d (t = %g): %d -> %d P1 dofs, %d -> %d cells, %s, "
                 "mesh %.2f s, total %.2f s, mesh checksum %s", info["remesher"], state.step, state.t,
                 rep["dofs_before"]["P1"], rep["dofs_after"]["P1"], rep["dofs_before"]["cells"],
                 rep["dofs_after"]["cells"], how, t_mesh, rep["seconds_total"], info["checksum"])
        ri = rep["rel_change_interpolated"]
        log.info("remesh: int phi %.12g -> %.12g (interp. rel. change %.2e), int zeta c %.12g -> %.12g "
                 "(%.2e), area %.10g -> %.10g (%.2e); nudged points %d",
                 b["int_phi"], a["int_phi"], ri["int_phi"], b["int_zeta_c"], a["int_zeta_c"],
                 ri["int_zeta_c"], b["area"], a["area"], rep["rel_change_after"]["area"],
                 tr["nudged_P1"]["n_nudged"] + tr["nudged_P2"]["n_nudged"])
        d = tr.get("divergence", {})
        if all(k in d for k in ("old", "before", "after")):
            log.info("remesh: |div u|_L2 old %.3e, transferred %.3e, projected %.3e (weak %.3e -> %.3e)",
                     d["old"]["div_L2"], d["before"]["div_L2"], d["after"]["div_L2"],
                     d["before"]["div_weak"], d["after"]["div_weak"])
    return new


__all__ = ["adapted_mesh", "adapted_mesh_from_config", "base_mesh", "wall_facet_tags", "gmsh_mesh",
           "membrane_mesh", "REMESHERS", "surface_points", "PointsDistance",
           "MembraneDistance", "AnalyticDistance", "BandMonitor", "needs_remesh", "RemeshPolicy",
           "remesh", "uniform_dofs", "mesh_checksum", "SNAP_CELLS"]
