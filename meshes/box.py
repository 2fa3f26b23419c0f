"""Box meshes for the vesicle: Ω = Π [−L_i, L_i], triangles (2D) or tetrahedra (3D).

Built with gmsh on one rank and distributed with ``dolfinx.io.gmshio.model_to_mesh``.

Tags
    cells: 1 (the whole box).
    facets: :data:`WALL_TAGS`, one per box face: x−/x+ = 1/2, y−/y+ = 3/4, z−/z+ = 5/6
    (shear walls at y = ±L in 2D and z = ±L in 3D; periodic faces on the others).

Band (``refine="band"``)
    The cell size is ``h_membrane`` where the distance to the initial membrane is at
    most ``band_width``, grows linearly to ``h_bulk`` over a transition of
    ``TRANSITION_CELLS * h_bulk`` and is ``h_bulk`` beyond.  The distance is a gmsh
    MathEval string (``femvesicle.geometry.gmsh_distance_expr``) or, with
    ``membrane_points`` (points on the current membrane, e.g. the φ = 0 crossings of
    ``femvesicle.adapt.MembraneDistance``), the distance to the nearest of them (a
    scipy k-d tree in a gmsh size callback: the same ramp, :func:`band_size`).
    With ``periodic`` the points' periodic images count too.  ``refine="uniform"``
    uses ``h_membrane`` everywhere.

Periodic (``periodic=True``, ``physics.boundary = "walls_periodic"``)
    The non-wall faces (x± in 2D; x± and y± in 3D) get matching meshes: gmsh
    ``setPeriodic`` makes each + face a translated copy of the − face (in 3D gmsh
    derives the periodic curves and corner points of those faces), so every node on a
    + face is an exact translate of one on the − face (the periodic MPCs of
    femvesicle.boundary need that: node-for-node matching faces). The wall faces
    (y± in 2D, z± in 3D) are free.

Every failure (bad input, gmsh error, malformed mesh) raises :class:`MeshError` on every
rank with the same message.
"""
from __future__ import annotations

import logging
import math
import time

import gmsh
import numpy as np
from mpi4py import MPI

from dolfinx.io import gmshio

from femvesicle import geometry

WALL_TAGS = {"x-": 1, "x+": 2, "y-": 3, "y+": 4, "z-": 5, "z+": 6}
DOMAIN_TAG = 1
# The size ramp from h_membrane to h_bulk spans this many bulk cells: its slope
# (h_bulk - h_membrane) / (4 h_bulk) < 1/4 keeps neighbouring cells within ~25% of each
# other (good gmsh quality), while costing few cells compared with the band itself.
TRANSITION_CELLS = 4.0
# gmsh's 3D Delaunay makes edges ~1.3x the requested size (median; measured on a refined
# shell, 2D Frontal-Delaunay is within 1%): 3D sizes are divided by this so that the
# median edge in the band is h_membrane (then 99% of band edges are <= 1.45 h).
GMSH_3D_EDGE_RATIO = 1.3

log = logging.getLogger("femvesicle")


class MeshError(RuntimeError):
    """Mesh generation failed (raised on every rank with the same message)."""


# ---------------------------------------------------------------- validation
def _number(name, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise MeshError(f"{name} = {value!r} must be a number") from None
    if not math.isfinite(x):
        raise MeshError(f"{name} = {value!r} must be finite")
    return x


def _validate(comm, dim, half_lengths, h_membrane, h_bulk, band_width, distance_expr, refine, rank,
              membrane_points=None):
    """Checked arguments (L, h_membrane, h_bulk, band_width, points) or MeshError naming the parameter.

    Runs on every rank with the same inputs, so every rank raises the same error."""
    def check(ok, msg):
        if not ok:
            raise MeshError(msg)

    check(dim in (2, 3), f"dim = {dim!r} must be 2 or 3")
    check(isinstance(half_lengths, (list, tuple, np.ndarray)) and len(half_lengths) == dim,
          f"half_lengths = {half_lengths!r} must be a sequence of dim = {dim} numbers")
    L = tuple(_number(f"half_lengths[{k}]", v) for k, v in enumerate(half_lengths))
    for k, v in enumerate(L):
        check(v > 0, f"half_lengths[{k}] = {v} must be > 0")
    h_m, h_b, band = (_number(n, v) for n, v in
                      (("h_membrane", h_membrane), ("h_bulk", h_bulk), ("band_width", band_width)))
    check(h_m > 0, f"h_membrane = {h_m} must be > 0")
    check(h_b >= h_m, f"h_bulk = {h_b} must be >= h_membrane = {h_m}")
    check(band > 0, f"band_width = {band} must be > 0")
    check(refine in ("band", "uniform"), f"refine = {refine!r} must be 'band' or 'uniform'")
    points = None
    if membrane_points is not None:
        check(refine == "band", "membrane_points is only used with refine = 'band'")
        check(distance_expr is None, "distance_expr and membrane_points: give one, not both")
        try:
            points = np.asarray(membrane_points, dtype=float)
        except (TypeError, ValueError):
            points = None
        check(points is not None and points.ndim == 2 and points.shape[1] == 3
              and bool(np.isfinite(points).all()),
              "membrane_points must be an (N, 3) array of finite coordinates")
    elif refine == "band":
        check(isinstance(distance_expr, str) and distance_expr.strip() != "",
              "distance_expr (a gmsh MathEval string) or membrane_points is required for refine = 'band'")
    check(isinstance(rank, int) and 0 <= rank < comm.size, f"rank = {rank!r} must be in [0, {comm.size})")
    return L, h_m, h_b, band, points


# ---------------------------------------------------------------- gmsh (one rank)
# Options set for our build; restored if gmsh was already running for the caller.
_OPTIONS = {
    "General.Terminal": 0,
    "General.NumThreads": 1,
    # 4.8 throws from inside the mesher on some errors (e.g. a bad MathEval string) and
    # the process aborts; with 0 errors are only logged and we read them from the logger.
    "General.AbortOnError": 0,
    "Mesh.MeshSizeFromPoints": 0,
    "Mesh.MeshSizeFromCurvature": 0,
    "Mesh.MeshSizeExtendFromBoundary": 0,
    "Mesh.Algorithm": 6,  # Frontal-Delaunay: good triangles, fast
    "Mesh.Algorithm3D": 1,  # Delaunay: the fastest 3D mesher
}


def _gmsh_running() -> bool:
    if hasattr(gmsh, "isInitialized"):  # newer gmsh
        return bool(gmsh.isInitialized())
    try:  # 4.8: no model before the first initialize, raises after finalize
        return bool(gmsh.model.list())
    except Exception:
        return False


class _GmshSession:
    """gmsh on this rank: started unless already running, with our options, logger and
    a fresh model.  close() ends it: gmsh.finalize() if we started gmsh, otherwise remove
    our model and restore the caller's options and current model."""

    def __init__(self):
        self.owner = self.started = False

    def start(self):
        self.owner = not _gmsh_running()
        if self.owner:
            gmsh.initialize(readConfigFiles=False)  # no user gmshrc: reproducible meshes
        self.started = True
        self.old = {k: gmsh.option.getNumber(k) for k in _OPTIONS}
        for k, v in _OPTIONS.items():
            gmsh.option.setNumber(k, v)
        gmsh.logger.start()
        self.log0 = len(gmsh.logger.get())
        self.prev_model = None if self.owner else gmsh.model.getCurrent()
        gmsh.model.add("femvesicle_box")

    def errors(self) -> list[str]:
        """gmsh errors logged since start() (4.8 logs many errors without raising)."""
        return [m for m in gmsh.logger.get()[self.log0:] if m.startswith("Error")]

    def close(self):
        if not self.started:
            return
        self.started = False
        if self.owner:
            gmsh.finalize()
            return
        gmsh.model.remove()
        if self.prev_model is not None:
            gmsh.model.setCurrent(self.prev_model)
        for k, v in self.old.items():
            gmsh.option.setNumber(k, v)


def periodic_axes(dim: int) -> tuple[int, ...]:
    """The non-wall axes: x in 2D, x and y in 3D (the walls are y = ±L in 2D, z = ±L in 3D)."""
    return tuple(range(dim - 1))


def _set_periodic(dim, L, faces) -> None:
    """Mesh each + face of a periodic axis as the translate by 2 L_axis of the − face."""
    for ax in periodic_axes(dim):
        shift = [0.0, 0.0, 0.0]
        shift[ax] = 2 * L[ax]
        affine = [1.0, 0.0, 0.0, shift[0],
                  0.0, 1.0, 0.0, shift[1],
                  0.0, 0.0, 1.0, shift[2],
                  0.0, 0.0, 0.0, 1.0]
        name = "xyz"[ax]
        gmsh.model.mesh.setPeriodic(dim - 1, faces[name + "+"], faces[name + "-"], affine)


def band_size(d, h_membrane, h_bulk, band_width, dim):
    """The gmsh size requested at distance ``d`` from the membrane (the Threshold field):
    ``h_membrane`` up to ``band_width``, linear to ``h_bulk`` over ``TRANSITION_CELLS *
    h_bulk``, ``h_bulk`` beyond; 3D sizes divided by GMSH_3D_EDGE_RATIO."""
    scale = 1.0 / GMSH_3D_EDGE_RATIO if dim == 3 else 1.0
    t = np.clip((np.asarray(d, dtype=float) - band_width) / (TRANSITION_CELLS * h_bulk), 0.0, 1.0)
    return scale * (h_membrane + t * (h_bulk - h_membrane))


def _periodic_images(points, L, dim, reach):
    """points plus their translates by ±2 L across the periodic axes, kept where within
    ``reach`` of the box: the distance (and so the size) is then periodic, so the sizes
    gmsh uses on a − face (copied to the + face) see a membrane near either face."""
    out = points
    for ax in periodic_axes(dim):
        imgs = []
        for sgn in (-1.0, 1.0):
            q = out.copy()
            q[:, ax] += sgn * 2 * L[ax]
            imgs.append(q[np.abs(q[:, ax]) <= L[ax] + reach])
        out = np.vstack([out] + imgs)
    return out


def _points_size_callback(points, h_membrane, h_bulk, band_width, dim):
    """gmsh size callback: :func:`band_size` of the distance to the nearest membrane point.

    gmsh evaluates it about once per mesh node (measured: 1.0x the node count in 3D), so
    a k-d tree query per call (~20 µs) costs less than meshing."""
    from scipy.spatial import cKDTree

    scale = 1.0 / GMSH_3D_EDGE_RATIO if dim == 3 else 1.0
    ramp = TRANSITION_CELLS * h_bulk
    far = band_width + ramp
    h_m, h_b = scale * h_membrane, scale * h_bulk
    if len(points) == 0:  # no membrane: bulk size everywhere
        return lambda dim, tag, x, y, z, *lc: h_b
    tree = cKDTree(points)
    query = tree.query

    def size(dim, tag, x, y, z, *lc):  # gmsh 4.8 passes 5 arguments, 4.11 also lc
        d = query((x, y, z), distance_upper_bound=far)[0]  # inf beyond the ramp
        t = (d - band_width) / ramp
        t = 0.0 if t < 0.0 else (1.0 if t > 1.0 else t)
        return h_m + t * (h_b - h_m)

    return size


def _gmsh_model(dim, L, h_membrane, h_bulk, band_width, distance_expr, refine, periodic=False,
                membrane_points=None) -> int:
    """Box, physical groups, size field and mesh in the current gmsh model; returns #cells."""
    occ, mesh = gmsh.model.occ, gmsh.model.mesh
    if dim == 2:
        occ.addRectangle(-L[0], -L[1], 0.0, 2 * L[0], 2 * L[1])
    else:
        occ.addBox(-L[0], -L[1], -L[2], 2 * L[0], 2 * L[1], 2 * L[2])
    occ.synchronize()

    vols = gmsh.model.getEntities(dim)
    gmsh.model.addPhysicalGroup(dim, [t for _, t in vols], DOMAIN_TAG)
    gmsh.model.setPhysicalName(dim, DOMAIN_TAG, "domain")
    faces = {}
    for _, tag in gmsh.model.getEntities(dim - 1):
        bb = np.reshape(gmsh.model.getBoundingBox(dim - 1, tag), (2, 3))
        axis = int(np.argmin(bb[1, :dim] - bb[0, :dim]))  # the face is flat along this axis
        side = "+" if bb[0, axis] > 0 else "-"
        faces.setdefault("xyz"[axis] + side, []).append(tag)
    if sorted(faces) != sorted(list(WALL_TAGS)[: 2 * dim]):
        raise RuntimeError(f"could not identify the box faces, got {sorted(faces)}")
    for name, tags in faces.items():
        gmsh.model.addPhysicalGroup(dim - 1, tags, WALL_TAGS[name])
        gmsh.model.setPhysicalName(dim - 1, WALL_TAGS[name], name)
    if periodic:
        _set_periodic(dim, L, faces)

    scale = 1.0 / GMSH_3D_EDGE_RATIO if dim == 3 else 1.0
    callback = refine == "band" and membrane_points is not None
    if callback:
        if periodic:
            membrane_points = _periodic_images(membrane_points, L, dim,
                                               band_width + TRANSITION_CELLS * h_bulk)
        mesh.setSizeCallback(_points_size_callback(membrane_points, h_membrane, h_bulk, band_width, dim))
    elif refine == "band":
        dist = mesh.field.add("MathEval")
        mesh.field.setString(dist, "F", distance_expr)
        size = mesh.field.add("Threshold")
        mesh.field.setNumber(size, "InField", dist)
        mesh.field.setNumber(size, "SizeMin", scale * h_membrane)
        mesh.field.setNumber(size, "SizeMax", scale * h_bulk)
        mesh.field.setNumber(size, "DistMin", band_width)
        mesh.field.setNumber(size, "DistMax", band_width + TRANSITION_CELLS * h_bulk)
        mesh.field.setAsBackgroundMesh(size)
    else:
        size = mesh.field.add("MathEval")
        mesh.field.setString(size, "F", repr(scale * h_membrane))
        mesh.field.setAsBackgroundMesh(size)
    try:
        mesh.generate(dim)
    finally:
        if callback:  # global to gmsh, not per model: keep it out of later meshes
            mesh.removeSizeCallback()

    cell_type = {2: 2, 3: 4}[dim]  # gmsh: 3-node triangle, 4-node tetrahedron
    tags, _ = mesh.getElementsByType(cell_type)
    return len(tags)


# ---------------------------------------------------------------- public API
def build_box_mesh(comm, dim, half_lengths, h_membrane, h_bulk, band_width,
                   distance_expr=None, refine="band", rank=0, periodic=False, membrane_points=None):
    """Mesh of Π [−L_i, L_i] refined in a band around the membrane (see module docstring).

    The membrane is ``distance_expr`` (gmsh MathEval |distance|) or ``membrane_points``
    ((N, 3) points on it, the same on every rank; only ``rank`` uses them).
    ``periodic``: matching nodes on the opposite non-wall faces (x± in 2D; x±, y± in 3D).
    Collective on ``comm``; gmsh runs on ``rank`` only.  Returns
    ``(mesh, cell_tags, facet_tags)``; raises :class:`MeshError` on every rank.
    """
    L, h_membrane, h_bulk, band_width, points = _validate(
        comm, dim, half_lengths, h_membrane, h_bulk, band_width, distance_expr, refine, rank,
        membrane_points)
    if not isinstance(periodic, (bool, np.bool_)):
        raise MeshError(f"periodic = {periodic!r} must be True or False")

    error, n_gmsh, session = None, 0, _GmshSession()
    if comm.rank == rank:
        try:
            session.start()
            n_gmsh = _gmsh_model(dim, L, h_membrane, h_bulk, band_width, distance_expr, refine,
                                 bool(periodic), points)
            errors = session.errors()
            if errors:
                raise RuntimeError("; ".join(errors))
            if n_gmsh == 0:
                raise RuntimeError("gmsh produced no cells")
        except Exception as e:  # noqa: BLE001 - any failure must reach the other ranks
            error = f"gmsh failed on rank {rank}: {e}"
    # Broadcast before model_to_mesh (collective): an exception on one rank alone hangs the others.
    error, n_gmsh = comm.bcast((error, n_gmsh), root=rank)
    try:
        if error is not None:
            raise MeshError(error)
        msh, cell_tags, facet_tags = gmshio.model_to_mesh(gmsh.model, comm, rank, gdim=dim)
    finally:
        session.close()  # also on error: never leave gmsh running

    tdim = msh.topology.dim
    n_cells = msh.topology.index_map(tdim).size_global
    if n_cells != n_gmsh:
        raise MeshError(f"malformed mesh: {n_cells} cells after distribution, gmsh made {n_gmsh}")
    volume = comm.allreduce(_cell_volumes(msh).sum(), op=MPI.SUM)
    box = math.prod(2 * v for v in L)
    if abs(volume - box) > 1e-10 * box:
        raise MeshError(f"malformed mesh: cell volumes sum to {volume!r}, box volume is {box!r}")
    return msh, cell_tags, facet_tags


def mesh_from_config(comm, cfg):
    """Box mesh for a validated :class:`femvesicle.config.Config` (sections [mesh], [vesicle]);
    periodic (matching non-wall faces) when ``physics.boundary = "walls_periodic"``."""
    m = cfg.mesh
    periodic = cfg.physics.boundary == "walls_periodic"
    t0 = time.perf_counter()
    out = build_box_mesh(comm, m.dim, m.half_lengths, m.h_membrane, m.h_bulk, m.band_width,
                         distance_expr=geometry.gmsh_distance_expr(cfg.vesicle, m.dim),
                         refine=m.refine, rank=0, periodic=periodic)
    msh = out[0]
    n_cells = msh.topology.index_map(msh.topology.dim).size_global
    n_verts = msh.topology.index_map(0).size_global
    if comm.rank == 0:
        log.info("mesh: %dD %s%s, %d cells, %d vertices, h_membrane %g, h_bulk %g, band %g, built in %.2f s",
                 m.dim, m.refine, " periodic" if periodic else "", n_cells, n_verts, m.h_membrane,
                 m.h_bulk, m.band_width, time.perf_counter() - t0)
    return out


# ---------------------------------------------------------------- measurements
def _owned_cell_vertices(msh) -> np.ndarray:
    """Vertex coordinates (n_owned_cells, tdim + 1, gdim) of the owned P1 simplices."""
    tdim = msh.topology.dim
    n = msh.topology.index_map(tdim).size_local
    dofs = msh.geometry.dofmap.array.reshape(-1, tdim + 1)[:n]
    return msh.geometry.x[dofs][:, :, : msh.geometry.dim]


def _cell_volumes(msh) -> np.ndarray:
    v = _owned_cell_vertices(msh)
    tdim = msh.topology.dim
    return np.abs(np.linalg.det(v[:, 1:] - v[:, :1])) / math.factorial(tdim)


def band_cell_size(msh, distance_fn, band_width) -> dict:
    """Edge lengths of the cells whose midpoint is within band_width of the membrane.

    ``distance_fn(x)`` takes points (3, N) and returns the (signed) distance to the
    membrane.  Returns global (allreduced) counts and max/mean edge lengths for the band
    (``band_*``), the cells outside it (``out_*``) and all cells (``all_*``); a mean
    over no cells is nan, a max is -inf.
    """
    v = _owned_cell_vertices(msh)
    tdim = msh.topology.dim
    i, j = np.triu_indices(tdim + 1, 1)
    edges = np.linalg.norm(v[:, i] - v[:, j], axis=2)  # (n_cells, n_edges)
    mid = np.zeros((3, len(v)))
    mid[: v.shape[2]] = v.mean(axis=1).T
    in_band = np.abs(distance_fn(mid)) <= band_width
    comm = msh.comm
    out = {}
    for name, sel in (("band", in_band), ("out", ~in_band), ("all", np.ones_like(in_band))):
        e = edges[sel]
        n = comm.allreduce(int(sel.sum()), op=MPI.SUM)
        total = comm.allreduce(float(e.sum()), op=MPI.SUM)
        out[f"n_{name}"] = n
        out[f"{name}_max"] = comm.allreduce(float(e.max()) if e.size else -math.inf, op=MPI.MAX)
        out[f"{name}_mean"] = total / (n * edges.shape[1]) if n else math.nan
    return out
