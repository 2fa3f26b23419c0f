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

import importlib
import logging
import math
import signal
import threading
import time

import numpy as np
from mpi4py import MPI

from femvesicle import geometry


def _main_thread_sigint():
    """The Python SIGINT handler (None outside the main thread, where it cannot be set)."""
    return signal.getsignal(signal.SIGINT) if threading.current_thread() is threading.main_thread() else None


def _restore_sigint(handler) -> None:
    if handler is not None and signal.getsignal(signal.SIGINT) is not handler:
        signal.signal(signal.SIGINT, handler)


def _import_keeping_sigint(name: str):
    """``importlib.import_module(name)``, where the import may not change the SIGINT handler:
    gmsh's Python module sets it to SIG_DFL when imported, and a Ctrl-C (delivered to any
    thread) would then kill a run without its checkpoint."""
    if threading.current_thread() is not threading.main_thread():
        return importlib.import_module(name)
    real = signal.signal

    def keep_sigint(sig, handler):
        return signal.getsignal(sig) if sig == signal.SIGINT else real(sig, handler)

    signal.signal = keep_sigint
    try:
        return importlib.import_module(name)
    finally:
        signal.signal = real


class _Lazy:
    """A module imported at its first use: ``estimate_size`` and ``size_guard`` run without gmsh
    (0.4 s to import), so a refused run stops fast; the import keeps the SIGINT handler."""

    def __init__(self, name: str):
        self._name, self._module = name, None

    def __getattr__(self, attr):
        if self._module is None:
            self._module = _import_keeping_sigint(self._name)
        return getattr(self._module, attr)


gmsh = _Lazy("gmsh")
gmshio = _Lazy("dolfinx.io.gmshio")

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
        # gmsh.finalize() puts back the SIGINT handler of the time gmsh was imported: keep the
        # caller's (a Ctrl-C during a mesh build then reaches the run's handler: exit 4)
        self.sigint = _main_thread_sigint()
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
            _restore_sigint(self.sigint)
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


# ---------------------------------------------------------------- size guard
def estimate_size(cfg) -> dict:
    """Expected size of :func:`mesh_from_config`'s mesh and of a coupled run on it, from the
    configuration alone (no mesh is built; a few milliseconds).

    Model.  gmsh fills the box with cells of the requested size h(x) (:func:`band_size`;
    ``h_membrane`` everywhere for ``refine = "uniform"``), so

        cells    ≈ C_d ∫_box h(x)^-d dV  +  B_d ∮_∂box h(x)^-(d-1) dS
        vertices ≈ Cv_d ∫_box h(x)^-d dV + Bv_d ∮_∂box h(x)^-(d-1) dS

    with h the size gmsh is asked for (3D sizes already divided by GMSH_3D_EDGE_RATIO).
    The volume integral is taken over the distance r to the initial membrane: the volume
    within r of a convex surface of area A and integrated mean curvature M is
    A r ± M r² + (4π/3) r³ outside/inside (Steiner; 2D: P r ± π r²), clipped to the vesicle
    and to the box; A and M of the ellipse/ellipsoid by quadrature.  gmsh is handed an
    estimate of the distance (geometry.gmsh_distance) that reads short off the tips of a
    slender vesicle, so the volume integral is multiplied by the ratio of the two on a grid
    (:func:`_gmsh_distance_factor`): without it the cells of a slender vesicle came out 9-18%
    low (2D axes (1, 0.3): -9.0%; 3D (1, 0.35, 0.35): -10.1%, (1, 0.25, 0.25): -18.0%), with
    it within 2% (-0.6%, -0.4%, -1.9%).  The box-boundary
    integral is sampled on a grid of each face.  The constants were fitted by least squares
    (relative error) to 22 gmsh meshes from mesh_from_config (2D and 3D, band and uniform,
    2k-630k cells): cells within -2.8..+4.8% (2D) and -1.6..+2.3% (3D) of the fitted meshes,
    -5.7..+3.7% on 7 meshes not used in the fit (rotated ellipse/ellipsoid, other boxes,
    walls_periodic).  The sphere case of the 2D defaults in 3D (h_membrane 0.025): 5.96M
    cells (measured: 5.9M).
    Edges (P2 dofs = vertices + edges) from Euler's relation: 2D E ≈ V + F, 3D E ≈ V + T
    (interior-dominated meshes).

    Memory (``memory_bytes``, ``memory_model``): peak resident size of a coupled step in one
    process, fitted to measured 2-step runs (see the code): the split scheme's, or with
    ``solver.coupling = "implicit"`` the factorization of the coupled system of
    ``dofs_coupled`` dofs (IMPLICIT_MEMORY_FIT); ``mesh_build_bytes`` and
    ``mesh_build_seconds``: the gmsh build (rank 0) per cell.  Beyond the fitted range
    (3D: up to 127k cells, 11 GB) these are extrapolations, good to an order of magnitude:
    use them to refuse a run, not to size a queue request to the last GB.  Several ranks
    need somewhat more in total (each rank's own Python/PETSc, ghost layers).

    Returns a dict: cells, vertices, edges, dofs_P1, dofs_P2, dofs_P2_vector, dofs_V (the
    phase-field space of mesh.degree), dofs_coupled, step (what memory_bytes is for),
    memory_bytes, mesh_build_bytes, mesh_build_seconds and the model's terms (volume_term,
    boundary_term, band_area, ...).
    """
    m, v = cfg.mesh, cfg.vesicle
    dim = int(m.dim)
    L = np.asarray(m.half_lengths, dtype=float)
    scale = 1.0 / GMSH_3D_EDGE_RATIO if dim == 3 else 1.0
    h_m, h_b = scale * float(m.h_membrane), scale * float(m.h_bulk)
    band = float(m.band_width)
    ramp = TRANSITION_CELLS * float(m.h_bulk)
    box_volume = float(np.prod(2 * L))
    # fitted constants (see the docstring): cells and vertices per ∫h^-d dV and per ∮h^-(d-1) dS
    C_cells = {2: 2.4063, 3: 4.5072}[dim]
    B_cells = {2: 0.3729, 3: 0.5716}[dim]
    C_verts = {2: 1.2032, 3: 0.7179}[dim]
    B_verts = {2: 0.7100, 3: 0.7350}[dim]

    # ---- the membrane: area (perimeter) A, integrated mean curvature M, enclosed volume
    a = np.sort(np.asarray(geometry.semi_axes(v, dim), dtype=float))[::-1]
    if dim == 2:
        t = np.linspace(0.0, 2 * np.pi, 2049)[:-1]
        area = float(np.mean(np.hypot(a[0] * np.sin(t), a[1] * np.cos(t))) * 2 * np.pi)
        curv, enclosed, euler = 2 * np.pi, float(np.pi * a[0] * a[1]), np.pi  # ∫κ ds; π r² term
    else:
        mu, w = np.polynomial.legendre.leggauss(96)  # mu = cos(theta)
        ph = np.linspace(0.0, 2 * np.pi, 193)[:-1]
        MU, PH = np.meshgrid(mu, ph, indexing="ij")
        S = np.sqrt(1 - MU**2)
        x, y, z = a[0] * S * np.cos(PH), a[1] * S * np.sin(PH), a[2] * MU
        # dA = |r_theta x r_phi| dtheta dphi = abc sqrt(x²/a⁴ + y²/b⁴ + z²/c⁴) dmu dphi
        g = np.sqrt(x**2 / a[0]**4 + y**2 / a[1]**4 + z**2 / a[2]**4)
        dA = a.prod() * g * w[:, None] * (2 * np.pi / len(ph))
        H = (a[0]**2 + a[1]**2 + a[2]**2 - x**2 - y**2 - z**2) / (2 * a.prod()**2 * g**3)
        area, curv = float(dA.sum()), float((H * dA).sum())
        enclosed, euler = float(4 / 3 * np.pi * a.prod()), 4 / 3 * np.pi

    def size(r):
        """Requested size at distance r (arrays)."""
        s = np.clip((r - band) / ramp, 0.0, 1.0)
        return h_m + s * (h_b - h_m)

    # ---- volume term ∫ h^-d dV over the distance shells
    if m.refine == "uniform":
        vol_term = box_volume * h_m**-dim
    else:
        r = np.linspace(0.0, band + ramp, 4001)
        if dim == 2:
            v_out = area * r + euler * r**2
            v_in = area * r - euler * r**2
        else:
            v_out = area * r + curv * r**2 + euler * r**3
            v_in = area * r - curv * r**2 + euler * r**3
        v_in = np.minimum(np.maximum.accumulate(v_in), enclosed)
        v_out = np.minimum(v_out, box_volume - enclosed)
        shell = v_in + v_out
        mid = 0.5 * (r[1:] + r[:-1])
        vol_term = float(np.sum(np.diff(shell) * size(mid) ** -dim))
        vol_term += max(box_volume - shell[-1], 0.0) * h_b**-dim
        vol_term *= _gmsh_distance_factor(cfg, L, size, h_b, band + ramp)

    # ---- boundary term ∮ h^-(d-1) dS on the box faces
    n_face = 64 if dim == 3 else 512
    bnd_term = 0.0
    for ax in range(dim):
        others = [k for k in range(dim) if k != ax]
        grids = [(np.arange(n_face) + 0.5) / n_face * 2 * L[k] - L[k] for k in others]
        pts = np.meshgrid(*grids, indexing="ij")
        cell_area = float(np.prod([2 * L[k] / n_face for k in others]))
        for sgn in (-1.0, 1.0):
            X = np.zeros((3, pts[0].size))
            X[ax] = sgn * L[ax]
            for k, p in zip(others, pts):
                X[k] = p.ravel()
            if m.refine == "uniform":
                hs = np.full(X.shape[1], h_m)
            else:
                d = np.abs(geometry.signed_distance(X, v, dim, cutoff=band + ramp))
                hs = size(d)
            bnd_term += float(np.sum(hs ** -(dim - 1)) * cell_area)

    cells = C_cells * vol_term + B_cells * bnd_term
    verts = C_verts * vol_term + B_verts * bnd_term
    edges = verts + cells  # Euler: 2D E = V + F - 1, 3D E ≈ V + T (faces ≈ 2 T)
    p2 = verts + edges
    out = {"cells": int(round(cells)), "vertices": int(round(verts)), "edges": int(round(edges)),
           "dofs_P1": int(round(verts)), "dofs_P2": int(round(p2)), "dofs_P2_vector": int(round(dim * p2))}
    out["dofs_V"] = out["dofs_P2"] if int(m.degree) == 2 else out["dofs_P1"]

    # ---- memory: peak RSS of a coupled step on one process (physics.flow = "shear", default
    # solvers: MUMPS LU for the 3-field membrane and 2-field composition steps, BoomerAMG for u*),
    # fitted on 2-step runs: 2D 17k-116k cells (P1, P2; ±1.1%), 3D 13k-127k cells (P1, P2; ±3%).
    # The LU fill grows like N (2D, measured) or N^(4/3) (3D nested dissection), N = 3 dofs_V.
    n_lu = 3.0 * out["dofs_V"]
    if dim == 2:
        mem = 1.5e8 + 3402.0 * cells + 7224.0 * n_lu
        out["memory_model"] = "150 MB + 3.4 kB * cells + 7.2 kB * (3 dofs_V)"
    else:
        mem = 1.5e8 + 13826.0 * cells + 909.0 * n_lu ** (4.0 / 3.0)
        out["memory_model"] = "150 MB + 13.8 kB * cells + 909 B * (3 dofs_V)^(4/3)"
    # The implicit coupled step (solver.coupling = "implicit") factors one system of the nine
    # fields (u, p, φ, ω, g, λ, c, ω_c, b̃): N = d·dofs_u + dofs_P1 + 7·dofs_V, u in P2 or P1
    # (mesh.velocity_degree). Its MUMPS factors dominate; fitted on peak RSS of 3-step runs
    # (IMPLICIT_MEMORY_FIT; docs/implicit.md, "Memory of the implicit step"): 2D shear_2d, P1
    # and P2 u, N = 27k-462k (-9..+7%); 3D sec32_d070_tiny/sec32_d025_tiny, P1 and P2 u,
    # N = 20k-94k (-24..+14%).
    n_u = out["dofs_P2"] if int(getattr(m, "velocity_degree", 2)) == 2 else out["dofs_P1"]
    out["dofs_coupled"] = int(dim * n_u + out["dofs_P1"] + 7 * out["dofs_V"])
    out["step"] = "a coupled step on one process"
    if getattr(getattr(cfg, "solver", None), "coupling", "split") == "implicit":
        out["step"] = f"an implicit coupled step of {out['dofs_coupled']} dofs on one process"
        a0, b0, e0 = IMPLICIT_MEMORY_FIT[dim]
        mem = a0 + b0 * out["dofs_coupled"] ** e0
        out["memory_model"] = (f"{a0 / 1e6:.0f} MB + {b0:.4g} B * N^{e0:.3g}, N = {out['dofs_coupled']} "
                               "dofs of the implicit coupled system")
    out["memory_bytes"] = int(mem)
    # gmsh build on rank 0 (peak RSS of mesh_from_config, serial; 2D ±1%, 3D ±4% up to 630k cells)
    out["mesh_build_bytes"] = int({2: 1.45e8 + 1036.0 * cells, 3: 1.59e8 + 736.0 * cells}[dim])
    out["mesh_build_seconds"] = float({2: 6.9e-5, 3: 8.1e-5}[dim] * cells)  # ±50%: a noisy shared machine
    out.update({"volume_term": vol_term, "boundary_term": bnd_term, "membrane_area": area,
                "membrane_mean_curvature_integral": curv, "box_volume": box_volume})
    return out


def _gmsh_distance_factor(cfg, L, size, h_b, far, n=32) -> float:
    """∫ size(d_gmsh)^-d dV / ∫ size(d)^-d dV over the box: how much more the mesh is refined
    because gmsh sizes it by geometry.gmsh_distance, not the distance d the Steiner shells
    use. Both integrals are midpoint sums on one n^d grid of the vesicle's bounding box grown
    by ``far`` (clipped to the box), so their discretization error cancels in the ratio:
    at n = 32 it is within 0.1% of n = 160 on the ellipsoids (1, 0.25, 0.25), factor 1.198,
    and (1, 0.7, 0.7), 1.016. 1 for a sphere or circle, where the estimate is exact."""
    v, dim = cfg.vesicle, int(cfg.mesh.dim)
    a = np.asarray(geometry.semi_axes(v, dim), dtype=float)
    if np.allclose(a, a[0]):
        return 1.0
    c = np.asarray(v.center[:dim], dtype=float)
    lo, hi = np.maximum(c - a.max() - far, -L), np.minimum(c + a.max() + far, L)
    if dim == 2:
        n = 8 * n  # 2D grids are cheap: 256² points
    axes = [lo[k] + (np.arange(n) + 0.5) / n * (hi[k] - lo[k]) for k in range(dim)]
    X = np.zeros((3, n**dim))
    for k, p in enumerate(np.meshgrid(*axes, indexing="ij")):
        X[k] = p.ravel()
    rest = (float(np.prod(2 * L)) - float(np.prod(hi - lo))) * h_b**-dim  # bulk cells beyond the grid
    cell = float(np.prod((hi - lo) / n))
    exact = np.sum(size(np.abs(geometry.signed_distance(X, v, dim, cutoff=far))) ** -dim) * cell + rest
    gmsh_d = np.sum(size(geometry.gmsh_distance(X, v, dim)) ** -dim) * cell + rest
    return float(gmsh_d / exact)


#: peak RSS (bytes) of an implicit coupled step, a + b·N^e in the system's dof count N, per dim
#: (estimate_size; least squares in the relative error on the runs named there)
IMPLICIT_MEMORY_FIT = {2: (6.6e7, 11693.0, 1.0), 3: (4.37e8, 1515.0, 4.0 / 3.0)}


# ---------------------------------------------------------------- the guard before building
#: environment variable that replaces /proc/meminfo's MemAvailable (bytes; suffixes k, M, G, T allowed)
MEMORY_ENV = "FEMVESICLE_MEMORY_AVAILABLE"
#: the keys that set the mesh size, named in the refusal
SIZE_KEYS = ("mesh.dim", "mesh.h_membrane", "mesh.h_bulk", "mesh.band_width", "mesh.refine")


class MeshTooLarge(MeshError):
    """The estimated mesh and run do not fit the memory available (:func:`size_guard`)."""


def _parse_bytes(text: str) -> int:
    t = text.strip().upper().removesuffix("B")
    mult = {"K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40}.get(t[-1:], 1)
    return int(float(t[:-1] if mult > 1 else t) * mult)


def available_memory() -> tuple[int | None, str]:
    """(bytes, source): $FEMVESICLE_MEMORY_AVAILABLE if set, else MemAvailable of /proc/meminfo;
    (None, why) when neither can be read."""
    import os

    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            return _parse_bytes(env), f"${MEMORY_ENV}"
        except ValueError:
            raise MeshError(f"${MEMORY_ENV} = {env!r} is not a number of bytes (e.g. 8G)") from None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable in /proc/meminfo"
    except OSError as e:
        return None, f"/proc/meminfo unreadable ({e.strerror or e})"
    return None, "no MemAvailable in /proc/meminfo"


def _gb(n: float) -> str:
    return f"{n / 1e9:.3g} GB"


def estimate_line(est: dict) -> str:
    """'estimate: N cells, M P1 dofs, about X GB' (the line `femvesicle config` prints)."""
    return (f"estimate: {est['cells']} cells, {est['dofs_P1']} P1 dofs, about {_gb(est['memory_bytes'])} "
            f"({est['step']}; gmsh build {_gb(est['mesh_build_bytes'])}, "
            f"~{est['mesh_build_seconds']:.2g} s)")


def size_guard(cfg, comm=MPI.COMM_WORLD, force: bool = False) -> dict:
    """Refuse a mesh that would not fit: :func:`estimate_size` (milliseconds, nothing built or
    written) against the memory available (rank 0 reads it, every rank gets the same verdict).
    Raises :class:`MeshTooLarge` naming the size keys and the estimate when the larger of the
    run's and the gmsh build's memory exceeds it, unless ``force``. Returns the estimate, with
    ``available_bytes`` and ``available_source``."""
    est = estimate_size(cfg)
    avail, source = comm.bcast(available_memory() if comm.rank == 0 else None, root=0)
    est["available_bytes"], est["available_source"] = avail, source
    need = max(est["memory_bytes"], est["mesh_build_bytes"])
    if avail is not None and need > avail and not force:
        m = cfg.mesh
        val = {k: getattr(m, k.split(".")[1]) for k in SIZE_KEYS}
        keys = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v!r}" for k, v in val.items())
        raise MeshTooLarge(
            f"mesh too large for this machine: {keys} give about {est['cells']} cells "
            f"({est['dofs_P1']} P1 dofs) and need about {_gb(need)} ({est['step']}; the gmsh "
            f"build alone {_gb(est['mesh_build_bytes'])} and ~{est['mesh_build_seconds']:.2g} s), more than the "
            f"{_gb(avail)} available ({source}); raise mesh.h_membrane or mesh.h_bulk, narrow mesh.band_width, "
            f"or pass --force (run(..., force=True)) to build it anyway")
    return est
