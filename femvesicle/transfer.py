"""Field transfer between two meshes of the same box, under MPI, and the State move.

dolfinx 0.5.2 cannot interpolate between different meshes, so a destination
function is filled by *evaluating* the source at the destination dof coordinates
(nodal interpolation; exact for P1/P2 when the destination mesh is a refinement of
the source, since the source polynomial is then reproduced on every new cell).

Point location (:class:`PointLocator`, collective, vectorized, no Python loop over
points):

1. a bounding-box tree over the *owned* source cells of each rank, and the global
   tree of the ranks' boxes (``create_global_tree``);
2. each destination point is sent to every rank whose box contains it
   (one ``Alltoallv``); the receiving rank finds a colliding owned cell
   (``compute_collisions`` + ``compute_colliding_cells``, first cell taken via the
   adjacency offsets) and answers found / not found (second ``Alltoallv``);
3. a point found by several ranks (on a partition boundary) is taken from the
   lowest rank; points found by none (round-off outside the source cells) are
   all-gathered, each rank proposes its closest owned cell
   (``compute_closest_entity``) with the distance, the nearest wins (ties: lowest
   rank) and the source polynomial of that cell is evaluated there (the nudge is
   the round-off distance).  They are counted in :attr:`PointLocator.stats`.

The plan is built once per destination space and then used for every field on
that space (one ``Alltoallv`` per evaluation of a stack of functions).

:func:`transfer_state` moves every field of a State and restores the conserved
quantities (:func:`restore_conservation`); the velocity is made discretely
divergence free again by :func:`divergence_free_projection` (or a hook).
See docs/adaptivity.md.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import dolfinx.fem.petsc  # noqa: F401
import numpy as np
import ufl
from dolfinx import fem, geometry
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle.config import choices
from femvesicle.forms.energy import zeta
from femvesicle.state import State

log = logging.getLogger("femvesicle")


# ------------------------------------------------------------------ point location
def _owned_tree(mesh):
    tdim = mesh.topology.dim
    n_own = mesh.topology.index_map(tdim).size_local
    cells = np.arange(n_own, dtype=np.int32)
    return geometry.BoundingBoxTree(mesh, tdim, cells), cells


def _first_cells(mesh, tree, points: np.ndarray) -> np.ndarray:
    """For points (n, 3): index of a colliding cell of ``tree`` or −1 (vectorized)."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int32)
    cand = geometry.compute_collisions(tree, points)
    coll = geometry.compute_colliding_cells(mesh, cand, points)
    off = coll.offsets
    has = off[1:] > off[:-1]
    cells = np.full(len(points), -1, dtype=np.int32)
    cells[has] = coll.array[off[:-1][has]]
    return cells


def _alltoallv(comm, send: np.ndarray, counts: np.ndarray, width: int, dtype=np.float64):
    """Exchange rows (width values each) grouped by destination rank; returns
    (received rows, receive counts)."""
    counts = np.asarray(counts, dtype=np.int64)
    rcounts = np.zeros(comm.size, dtype=np.int64)
    comm.Alltoall(counts, rcounts)
    sc, rc = counts * width, rcounts * width
    sd = np.concatenate([[0], np.cumsum(sc)[:-1]])
    rd = np.concatenate([[0], np.cumsum(rc)[:-1]])
    recv = np.empty(int(rc.sum()), dtype=dtype)
    mpitype = MPI.DOUBLE if dtype == np.float64 else MPI.INT64_T
    sendbuf = np.ascontiguousarray(send, dtype=dtype).ravel()
    comm.Alltoallv([sendbuf, (sc, sd), mpitype], [recv, (rc, rd), mpitype])
    return recv.reshape(-1, width), rcounts


@dataclass
class PointLocator:
    """Where (rank, owned cell) the source mesh contains each of this rank's points.

    Collective construction; :meth:`eval` is collective too.  ``stats`` holds the
    global counts: ``n_points``, ``n_nudged`` (found only as closest cell) and
    ``max_nudge`` (largest such distance).
    """

    mesh: object  # source dolfinx mesh
    points: np.ndarray  # (n, 3) this rank's destination points
    stats: dict = field(default_factory=dict)

    def __post_init__(self):
        comm, mesh = self.mesh.comm, self.mesh
        pts = np.ascontiguousarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.points = pts
        n = len(pts)
        tree, _ = _owned_tree(mesh)
        self._tree = tree
        gtree = tree.create_global_tree(comm)
        # candidate ranks of every point
        if n:
            cand = geometry.compute_collisions(gtree, pts)
            off, ranks = cand.offsets, cand.array
        else:
            off, ranks = np.zeros(1, dtype=np.int32), np.zeros(0, dtype=np.int32)
        pidx = np.repeat(np.arange(n), np.diff(off))
        order = np.lexsort((pidx, ranks))  # by rank, then point
        pidx, ranks = pidx[order], ranks[order]
        counts = np.bincount(ranks, minlength=comm.size)
        recv_pts, rcounts = _alltoallv(comm, pts[pidx], counts, 3)
        recv_cells = _first_cells(mesh, tree, recv_pts)
        found_back, _ = _alltoallv(comm, (recv_cells >= 0).astype(np.float64)[:, None], rcounts, 1)
        found_back = found_back[:, 0] > 0.5
        # lowest rank that found each point (pairs are ordered by rank)
        owner = np.full(n, -1, dtype=np.int64)
        fp, fr = pidx[found_back], ranks[found_back]
        first = np.unique(fp, return_index=True)[1]
        owner[fp[first]] = fr[first]
        # Answer only the chosen pair: a request per (point, owner) in rank order.
        chosen = found_back & (owner[pidx] == ranks)
        # tell the evaluating ranks which of their received points to evaluate
        keep_back, _ = _alltoallv(comm, chosen.astype(np.float64)[:, None], counts, 1)
        keep = keep_back[:, 0] > 0.5
        self._eval_pts = recv_pts[keep]
        self._eval_cells = recv_cells[keep]
        group = np.repeat(np.arange(comm.size), rcounts)
        self._eval_counts = np.bincount(group[keep], minlength=comm.size)
        self._recv_pidx = pidx[chosen]  # destination order of returned values (rank order)
        self._ret_counts = np.bincount(ranks[chosen], minlength=comm.size)

        # ---- lost points: closest owned cell over all ranks
        lost = np.flatnonzero(owner < 0)
        lost_all = comm.allgather(pts[lost])
        lost_counts = np.array([len(x) for x in lost_all])
        n_lost = int(lost_counts.sum())
        self._lost_local = lost
        self._lost_mine_pts = np.zeros((0, 3))
        self._lost_mine_cells = np.zeros(0, dtype=np.int32)
        self._lost_src = np.zeros(0, dtype=np.int64)
        max_nudge = 0.0
        if n_lost:
            allp = np.ascontiguousarray(np.vstack(lost_all))
            tdim = mesh.topology.dim
            n_own = mesh.topology.index_map(tdim).size_local
            if n_own:
                mid = geometry.create_midpoint_tree(mesh, tdim, np.arange(n_own, dtype=np.int32))
                cl = geometry.compute_closest_entity(tree, mid, mesh, allp)
                d2 = geometry.squared_distance(mesh, tdim, cl, allp)
            else:
                cl = np.full(len(allp), -1, dtype=np.int32)
                d2 = np.full(len(allp), np.inf)
            d2_all = np.array(comm.allgather(np.asarray(d2)))  # (size, n_lost)
            win = np.argmin(d2_all, axis=0)  # first minimum: lowest rank on ties
            max_nudge = float(math.sqrt(d2_all[win, np.arange(n_lost)].max()))
            mine = np.flatnonzero(win == comm.rank)
            self._lost_mine_pts = allp[mine]
            self._lost_mine_cells = np.asarray(cl)[mine].astype(np.int32)
            # source rank (position in the all-gathered list) of each of mine
            origin = np.repeat(np.arange(comm.size), lost_counts)
            self._lost_origin = origin[mine]
            self._lost_win = win
            self._lost_counts = lost_counts
        self.stats = {"n_points": comm.allreduce(n, op=MPI.SUM), "n_nudged": n_lost,
                      "max_nudge": max_nudge}

    def eval(self, functions) -> np.ndarray:
        """Values (n, sum of value sizes) of the source functions at this rank's points."""
        comm = self.mesh.comm
        funcs = list(functions)
        vals = [f.eval(self._eval_pts, self._eval_cells) if len(self._eval_pts)
                else np.zeros((0, _value_size(f))) for f in funcs]
        width = sum(_value_size(f) for f in funcs)
        send = np.hstack(vals) if vals else np.zeros((0, 0))
        back, _ = _alltoallv(comm, send.reshape(-1, width), self._eval_counts, width)
        out = np.full((len(self.points), width), np.nan)
        out[self._recv_pidx] = back
        if self.stats["n_nudged"]:
            lv = [f.eval(self._lost_mine_pts, self._lost_mine_cells) if len(self._lost_mine_pts)
                  else np.zeros((0, _value_size(f))) for f in funcs]
            lv = np.hstack(lv).reshape(-1, width)
            # send each value back to the rank that asked for the point
            # mine is in all-gathered order, so already grouped by origin rank
            counts = np.bincount(self._lost_origin, minlength=comm.size)
            got, _ = _alltoallv(comm, lv, counts, width)
            # got arrives grouped by winner rank, each group in all-gathered order
            mine_start = int(self._lost_counts[: comm.rank].sum())
            win_mine = self._lost_win[mine_start: mine_start + len(self._lost_local)]
            pos = np.argsort(win_mine, kind="stable")
            out[self._lost_local[pos]] = got
        return out


def _value_size(f) -> int:
    return int(np.prod(f.ufl_element().value_shape(), dtype=int)) if f.ufl_element().value_shape() else 1


def owned_dof_points(V) -> np.ndarray:
    """Coordinates (n_owned_nodes, 3) of the owned dof nodes (blocks) of V."""
    n = V.dofmap.index_map.size_local
    return V.tabulate_dof_coordinates()[:n]


def transfer_many(sources, dst_space, locator: PointLocator | None = None, out=None):
    """Interpolate several source functions (same source mesh, any spaces with the
    same value sizes as ``dst_space``'s) onto ``dst_space``; returns (functions, locator)."""
    if locator is None:
        locator = PointLocator(sources[0].function_space.mesh, owned_dof_points(dst_space))
    vals = locator.eval(sources)
    bs = dst_space.dofmap.index_map_bs
    n = dst_space.dofmap.index_map.size_local
    outs = list(out) if out is not None else [fem.Function(dst_space, name=s.name) for s in sources]
    col = 0
    for s, o in zip(sources, outs):
        w = _value_size(s)
        if w != bs:
            raise ValueError(f"transfer: {s.name} has value size {w}, destination block size {bs}")
        o.x.array[: n * bs] = vals[:, col: col + w].ravel()
        o.x.scatter_forward()
        col += w
    return outs, locator


def transfer(src: fem.Function, dst_space=None, out: fem.Function | None = None) -> fem.Function:
    """Interpolate ``src`` onto ``dst_space`` (or into ``out``) on another mesh (collective)."""
    if out is not None:
        dst_space = out.function_space
    return transfer_many([src], dst_space, out=None if out is None else [out])[0][0]


# ------------------------------------------------------------------ conservation
def conserved(state: State, eps_phi: float) -> dict[str, float]:
    """∫φ, ∫ζ_φ c, the area ∫ζ_φ and the volume ∫(1+φ)/2 (global)."""
    z = zeta(state.phi, eps_phi)
    dx = ufl.dx(domain=state.mesh)
    forms = [state.phi * dx, z * state.c * dx, z * dx]
    loc = np.array([fem.assemble_scalar(fem.form(f)) for f in forms])
    glob = np.zeros_like(loc)
    state.comm.Allreduce(loc, glob, op=MPI.SUM)
    vol_box = state.comm.allreduce(fem.assemble_scalar(fem.form(fem.Constant(state.mesh, 1.0) * dx)),
                                   op=MPI.SUM)
    return {"int_phi": glob[0], "int_zeta_c": glob[1], "area": glob[2],
            "volume": 0.5 * (vol_box + glob[0])}


def restore_conservation(state: State, target: dict, eps_phi: float, rtol: float = 1e-13,
                         max_iter: int = 8) -> dict:
    """Make ∫φ and ∫ζ_φ c equal ``target["int_phi"]``, ``target["int_zeta_c"]``.

    φ ← φ + α w_φ with w_φ = 1 − φ̂² (φ̂ the transferred φ, fixed): the correction
    sits in the membrane layer and ∫φ is linear in α, so one step is exact.
    c ← c + β w_c with w_c = 1 − ĉ² + 1/10 (fixed; the 1/10 keeps the weight
    positive where c ≡ ±1): ∫ζ_φ c is linear in β for the *corrected* φ, so it is
    exact too.  Both are iterated (Newton on the two linear residuals, at most
    ``max_iter`` times) only to remove round-off, until the relative residuals are
    below ``rtol``.  Returns α, β and the residuals.
    """
    comm, dx = state.comm, ufl.dx(domain=state.mesh)
    phi, c = state.phi, state.c
    w_phi = fem.Function(state.V)
    w_phi.x.array[:] = 1.0 - np.clip(phi.x.array, -1.0, 1.0) ** 2
    w_c = fem.Function(state.V)
    w_c.x.array[:] = 1.0 - np.clip(c.x.array, -1.0, 1.0) ** 2 + 0.1
    f_phi, f_wphi = fem.form(phi * dx), fem.form(w_phi * dx)
    z = zeta(phi, eps_phi)
    f_zc, f_zw = fem.form(z * c * dx), fem.form(z * w_c * dx)

    def I(f):
        return comm.allreduce(fem.assemble_scalar(f), op=MPI.SUM)

    alpha = beta = 0.0
    tgt_p, tgt_c = target["int_phi"], target["int_zeta_c"]
    scale_p = max(abs(tgt_p), I(fem.form(abs(phi) * dx)))
    scale_c = max(abs(tgt_c), I(fem.form(z * abs(c) * dx)), 1e-300)
    res_p = res_c = math.inf
    for it in range(max_iter):
        res_p = tgt_p - I(f_phi)
        if abs(res_p) > rtol * scale_p:
            a = res_p / I(f_wphi)
            phi.x.array[:] += a * w_phi.x.array
            alpha += a
        res_c = tgt_c - I(f_zc)
        if abs(res_c) > rtol * scale_c:
            b = res_c / I(f_zw)
            c.x.array[:] += b * w_c.x.array
            beta += b
        res_p, res_c = tgt_p - I(f_phi), tgt_c - I(f_zc)
        if abs(res_p) <= rtol * scale_p and abs(res_c) <= rtol * scale_c:
            break
    phi.x.scatter_forward()
    c.x.scatter_forward()
    return {"alpha": alpha, "beta": beta, "iterations": it + 1,
            "rel_res_phi": abs(res_p) / scale_p, "rel_res_zeta_c": abs(res_c) / scale_c}


# ------------------------------------------------------------------ velocity
def divergence_norms(u) -> dict[str, float]:
    """‖∇·u‖_L2, ‖u‖_L2, the boundary flux ∫∂Ω u·n and the weak divergence
    ``div_weak`` = ‖(∫ φ_i ∇·u)_i‖ over the P1 basis (Euclidean norm of the vector
    the projection makes vanish).  Its constant mode Σ_i = ∫∂Ω u·n is fixed by the
    boundary values, so ``div_weak`` has it removed (``div_weak_all`` keeps it)."""
    mesh = u.function_space.mesh
    comm, dx = mesh.comm, ufl.dx(domain=mesh)
    d2 = comm.allreduce(fem.assemble_scalar(fem.form(ufl.div(u) ** 2 * dx)), op=MPI.SUM)
    u2 = comm.allreduce(fem.assemble_scalar(fem.form(ufl.inner(u, u) * dx)), op=MPI.SUM)
    n = ufl.FacetNormal(mesh)
    flux = comm.allreduce(fem.assemble_scalar(fem.form(ufl.inner(u, n) * ufl.ds(domain=mesh))), op=MPI.SUM)
    Q = fem.FunctionSpace(mesh, ("Lagrange", 1))
    b = fem.petsc.assemble_vector(fem.form(ufl.div(u) * ufl.TestFunction(Q) * dx))
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    weak_all = b.norm()
    b.shift(-b.sum() / b.getSize())
    weak = b.norm()
    b.destroy()
    return {"div_L2": math.sqrt(d2), "u_L2": math.sqrt(u2), "flux": flux, "div_weak": weak,
            "div_weak_all": weak_all}


DIVFREE_DIRECT = {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps",
                  "mat_mumps_icntl_14": 200, "mat_mumps_icntl_24": 1, "mat_mumps_icntl_25": 0}
#: Block lower-triangular preconditioner for FGMRES: velocity mass block by one Jacobi
#: sweep, the Schur complement B M⁻¹ Bᵀ (a pressure Laplacian) by one hypre V-cycle on
#: B diag(M)⁻¹ Bᵀ.  3D 108k dofs: 62 iterations, 6 s; inner Krylov solves (CG to 1e-13,
#: GMRES to 1e-6) took 3 outer iterations but 47 s.
DIVFREE_ITERATIVE = {
    "ksp_type": "fgmres", "ksp_rtol": 1e-12, "ksp_atol": 1e-14, "ksp_max_it": 1000,
    "ksp_gmres_restart": 100,
    "pc_type": "fieldsplit", "pc_fieldsplit_type": "schur",
    "pc_fieldsplit_schur_fact_type": "lower", "pc_fieldsplit_schur_precondition": "selfp",
    "fieldsplit_u_ksp_type": "preonly", "fieldsplit_u_pc_type": "jacobi",
    "fieldsplit_p_ksp_type": "preonly", "fieldsplit_p_pc_type": "hypre",
}


def divergence_free_projection(u: fem.Function, boundary_dofs=None, solver: str | None = None) -> dict:
    """Replace u by its L² projection onto the discretely divergence-free Taylor–Hood
    fields with u's own boundary values (in place; collective).

    Solves the saddle-point system  ∫ w·v − ∫ q ∇·v = ∫ u·v,  ∫ r ∇·w = 0  for
    (w, q) ∈ P2ᵈ × P1 with w = u on ∂Ω (the constant q is the null space), i.e.
    w = u − M⁻¹Bᵀq with B M⁻¹ Bᵀ q = B u: the pressure-Poisson-like correction of a
    projection method, solved exactly.  The shear wall data u = γ(y, 0) / γ(z, 0, 0)
    is linear, so the transferred boundary values are exact.  ``solver``: "direct"
    (MUMPS) or "iterative" (:data:`DIVFREE_ITERATIVE`); default direct in 2D, iterative
    in 3D (MUMPS on 3D Taylor–Hood needs GBs).  Options prefix ``divfree_``.  Returns
    the divergence norms before and after, the solver and its iteration count.
    """
    from femvesicle.boundary import ConstrainedSpace
    from femvesicle.solvers import LinearSystem

    Vu = u.function_space
    mesh = Vu.mesh
    before = divergence_norms(u)
    cell = mesh.ufl_cell()
    P2 = ufl.VectorElement("Lagrange", cell, 2)
    P1 = ufl.FiniteElement("Lagrange", cell, 1)
    W = fem.FunctionSpace(mesh, ufl.MixedElement([P2, P1]))
    W0, map0 = W.sub(0).collapse()
    (w, q), (v, r) = ufl.TrialFunctions(W), ufl.TestFunctions(W)
    dx = ufl.dx(domain=mesh)
    # + r div w (not −): the Schur complement B M⁻¹ Bᵀ is then positive semidefinite
    a = fem.form((ufl.inner(w, v) - q * ufl.div(v) + r * ufl.div(w)) * dx)
    L = fem.form(ufl.inner(u, v) * dx)
    tdim = mesh.topology.dim
    mesh.topology.create_connectivity(tdim - 1, tdim)
    ubc = fem.Function(W0)
    ubc.interpolate(u)  # same mesh and element, but the collapsed dof layout differs
    if boundary_dofs is None:
        facets = dolfinx.mesh.exterior_facet_indices(mesh.topology)
        boundary_dofs = fem.locate_dofs_topological((W.sub(0), W0), tdim - 1, facets)
    bc = fem.dirichletbc(ubc, boundary_dofs, W.sub(0))
    # pressure constant: null space (also removed from the right-hand side)
    ns_vec = fem.Function(W)
    ns_vec.x.array[W.sub(1).collapse()[1]] = 1.0
    ns_vec.x.scatter_forward()
    ns_vec.vector.normalize()
    ns = PETSc.NullSpace().create(vectors=[ns_vec.vector], comm=mesh.comm)
    solver = solver or ("direct" if mesh.topology.dim == 2 else "iterative")
    system = LinearSystem(a, L, ConstrainedSpace(W), "divfree_",
                          DIVFREE_DIRECT if solver == "direct" else DIVFREE_ITERATIVE, bcs=[bc],
                          constant=True, nullspace=ns, splits=("u", "p"))
    try:
        system.assemble_rhs()
        ns.remove(system.b)
        its = system.solve("divergence-free projection").iterations
        w0 = fem.Function(W0)
        w0.x.array[:] = system.w.x.array[map0]
    finally:
        system.destroy()
        ns.destroy()
    u.interpolate(w0)
    u.x.scatter_forward()
    after = divergence_norms(u)
    return {"before": before, "after": after, "solver": solver, "iterations": its}


# ------------------------------------------------------------------ the State
SCALARS = ("phi", "omega", "g", "c", "omega_c", "p", "lam")


#: |φ| beyond which phi_transfer = "profile" interpolates φ itself (atanh is flat-topped)
PROFILE_CLIP = 1.0 - 1e-6
PHI_TRANSFERS = choices("mesh", "phi_transfer")


def profile_split(phi_values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """φ = tanh(ψ) + r with ψ = atanh(clip(φ, ±PROFILE_CLIP)): (ψ, r).

    Across the membrane φ ≈ tanh(d / (√2 ε)) (d the signed distance), so ψ is nearly
    linear there and its nodal interpolant nearly exact, where φ's own interpolant
    misses the profile's curvature φ'' ~ 1/ε². r ≠ 0 only where |φ| > PROFILE_CLIP."""
    clipped = np.clip(phi_values, -PROFILE_CLIP, PROFILE_CLIP)
    return np.arctanh(clipped), phi_values - clipped


def transfer_state(state: State, new_mesh, new_facet_tags, cfg, restore: bool = True,
                   project_velocity=None, phi_transfer: str = "profile") -> State:
    """A State on ``new_mesh`` with every field of ``state`` interpolated onto it.

    Moves phi, omega, g, c, omega_c, p, lam (P1) and u (P2, or P1 with
    mesh.velocity_degree = 1), and t, step, S0, extras.
    ``restore``: make ∫φ and ∫ζ_φ c equal to their values on the old mesh
    (:func:`restore_conservation`).  ``project_velocity``: None → our
    :func:`divergence_free_projection` (skipped when u ≡ 0 or u is P1); a callable
    ``f(new_state) -> dict`` (e.g. the fluid step's own projection); False → none.
    ``phi_transfer``: "profile" interpolates ψ = atanh φ and r (:func:`profile_split`)
    and sets φ = tanh ψ + r; "nodal" interpolates φ itself.
    The report is ``new.extras["transfer"]`` (conserved quantities before, after the
    interpolation, after restoration; nudged points; divergence norms; timings).
    """
    eps = cfg.interface.eps_phi
    t0 = time.perf_counter()
    before = conserved(state, eps)
    new = State.on_mesh(new_mesh, new_facet_tags, velocity_degree=state.velocity_degree)
    if phi_transfer not in PHI_TRANSFERS:
        raise ValueError(f"phi_transfer = {phi_transfer!r} must be one of {', '.join(PHI_TRANSFERS)}")
    names = [n for n in SCALARS if not (n == "phi" and phi_transfer == "profile")]
    srcs = [getattr(state, n) for n in names]
    outs = [getattr(new, n) for n in names]
    if phi_transfer == "profile":  # φ itself is not interpolated: its (ψ, r) are
        psi, r = fem.Function(state.V), fem.Function(state.V)
        psi.x.array[:], r.x.array[:] = profile_split(state.phi.x.array)
        psi_new, r_new = fem.Function(new.V), fem.Function(new.V)
        srcs, outs = srcs + [psi, r], outs + [psi_new, r_new]
    loc = transfer_many(srcs, new.V, out=outs)[1]
    if phi_transfer == "profile":
        new.phi.x.array[:] = np.tanh(psi_new.x.array) + r_new.x.array
    uloc = transfer_many([state.u], new.Vu, out=[new.u])[1]
    t_interp = time.perf_counter() - t0
    new.t, new.step, new.S0 = state.t, state.step, state.S0
    new.extras = dict(state.extras)
    interp = conserved(new, eps)
    report = {"before": before, "interpolated": interp, "nudged_P1": loc.stats,
              "nudged_P2": uloc.stats, "seconds_interpolate": t_interp}
    if restore:
        report["restore"] = restore_conservation(new, before, eps)
        report["after"] = conserved(new, eps)
    else:
        report["after"] = interp
    t1 = time.perf_counter()
    u_max = state.comm.allreduce(float(np.abs(state.u.x.array).max()) if state.u.x.array.size else 0.0,
                                 op=MPI.MAX)
    if project_velocity is None and new.velocity_degree != 2:
        # the projection is onto Taylor–Hood fields; P1 u runs only with the implicit coupling,
        # whose step solves for u and takes uⁿ only in the O(Re) inertia and the predictor
        project_velocity = False
    if project_velocity is None:
        if u_max > 0:
            report["divergence"] = {"old": divergence_norms(state.u), **divergence_free_projection(new.u)}
    elif project_velocity is not False:
        report["divergence"] = {"old": divergence_norms(state.u), **(project_velocity(new) or {})}
    report["seconds_velocity"] = time.perf_counter() - t1
    new.extras["transfer"] = report
    return new


def relative_change(a: dict, b: dict) -> dict[str, float]:
    """|b − a| / |a| per conserved quantity."""
    return {k: abs(b[k] - a[k]) / max(abs(a[k]), 1e-300) for k in a}


__all__ = ["PointLocator", "transfer", "transfer_many", "transfer_state", "conserved",
           "restore_conservation", "divergence_free_projection", "divergence_norms",
           "owned_dof_points", "relative_change"]
