"""Boundary conditions of the fluid steps, chosen by a string (MODEL.md "Boundary conditions").

``"walls_periodic"`` (the paper's)
    Walls at y = ±H (2D) / z = ±H (3D) with the shear velocity u = (γy, 0) /
    (γz, 0, 0); periodic in x (2D) / x and y (3D) for every field, imposed with
    dolfinx_mpc 0.5 multi-point constraints (``create_periodic_constraint_geometrical``):
    the dofs on the + face are slaves of the matching dofs on the − face. In 3D the
    edge where two + faces meet is mapped to the −,− edge in one constraint so that
    no slave maps to a slave; wall (Dirichlet) dofs are never slaves.
``"box_shear"``
    u = the same linear shear on the whole box boundary; no constraints.

In both, p, λ and the phase fields have no Dirichlet condition (the pressure
increment and λ are pure Neumann / periodic: their constants are removed by the steps).

:func:`fluid_boundary` returns a :class:`FluidBoundary` with the velocity Dirichlet
BCs (``bcs_u``, values in the Function ``u_wall``) and, for walls_periodic, the
finalized MPCs for the velocity space (``mpc_u``) and for the P1 pressure space
(``mpc_p``; λ shares it when the phase fields are P1, ``constrained(V)`` builds
one for a P2 λ space). ``FluidBoundary.velocity`` / ``.scalar`` are
:class:`ConstrainedSpace` objects that assemble, solve-back-substitute and copy
results in the same way whether or not there is an MPC. :func:`periodic_mpc`
builds the same periodic constraint for any other space (e.g. the membrane and
composition steps' mixed spaces, sub-space by sub-space).
"""
from __future__ import annotations

from dataclasses import dataclass

import dolfinx
import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
import dolfinx_mpc
import numpy as np
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle.config import choices
from femvesicle.meshes.box import WALL_TAGS

KINDS = choices("physics", "boundary")


class BoundaryError(ValueError):
    """Unknown boundary kind or a mesh that is not an axis-aligned box."""


# ---------------------------------------------------------------- the box
@dataclass(frozen=True)
class Box:
    """Axis-aligned bounding box of the mesh (global over ranks)."""

    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def of(cls, mesh) -> "Box":
        dim = mesh.geometry.dim
        x = mesh.geometry.x[:, :dim]
        lo_local = np.full(dim, np.inf) if len(x) == 0 else x.min(axis=0).astype(float)
        hi_local = np.full(dim, -np.inf) if len(x) == 0 else x.max(axis=0).astype(float)
        lo, hi = np.empty(dim), np.empty(dim)
        mesh.comm.Allreduce(np.ascontiguousarray(lo_local), lo, op=MPI.MIN)
        mesh.comm.Allreduce(np.ascontiguousarray(hi_local), hi, op=MPI.MAX)
        return cls(lo, hi)

    @property
    def dim(self) -> int:
        return len(self.lo)

    @property
    def wall_axis(self) -> int:
        """The shear (wall-normal) axis: y in 2D, z in 3D."""
        return self.dim - 1

    @property
    def periodic_axes(self) -> tuple[int, ...]:
        """x in 2D; x and y in 3D."""
        return tuple(range(self.dim - 1))

    @property
    def tol(self) -> float:
        return 1e-8 * float(np.max(self.hi - self.lo))

    def on(self, x, axis, side) -> np.ndarray:
        """Points of x (3, N) on the face ``axis`` = lo (side −1) or hi (side +1)."""
        return np.abs(x[axis] - (self.hi[axis] if side > 0 else self.lo[axis])) < self.tol


def shear_profile(gamma: float, dim: int):
    """u = (γy, 0) (2D) / (γz, 0, 0) (3D) as a callable for Function.interpolate."""
    def f(x):
        out = np.zeros((dim, x.shape[1]))
        out[0] = gamma * x[dim - 1]
        return out
    return f


# ---------------------------------------------------------------- periodic constraints
def periodic_mpc(V, box: Box, bcs=(), subspaces=None) -> dolfinx_mpc.MultiPointConstraint:
    """A finalized periodic MPC on V: every periodic axis' + face is a slave of its − face.

    2D: x = x_hi ↦ x_lo.  3D: the x+ face without the x+y+ edge ↦ x−, the y+ face
    without that edge ↦ y−, and the x+y+ edge ↦ the x−y− edge (directly, so no slave
    has a slave as master). Dofs of ``bcs`` (Dirichlet) are left out of the constraint.
    ``subspaces`` (default [V]): the (sub)spaces to constrain, e.g. each W.sub(i) of a
    mixed space. Collective.
    """
    mpc = dolfinx_mpc.MultiPointConstraint(V)
    axes = box.periodic_axes
    period = box.hi - box.lo
    pieces = []  # (indicator, relation)
    for k, ax in enumerate(axes):
        others = [b for b in axes if b != ax]

        def indicator(x, ax=ax, others=others):
            sel = box.on(x, ax, +1)
            for b in others:
                sel &= ~box.on(x, b, +1)
            return sel

        def relation(x, ax=ax):
            y = x.copy()
            y[ax] -= period[ax]
            return y

        pieces.append((indicator, relation))
    if len(axes) == 2:
        a0, a1 = axes

        def corner(x):
            return box.on(x, a0, +1) & box.on(x, a1, +1)

        def corner_rel(x):
            y = x.copy()
            y[a0] -= period[a0]
            y[a1] -= period[a1]
            return y

        pieces.append((corner, corner_rel))
    for W in (subspaces if subspaces is not None else [V]):
        for indicator, relation in pieces:
            mpc.create_periodic_constraint_geometrical(W, indicator, relation, list(bcs))
    mpc.finalize()
    _, offsets = mpc.coefficients()
    interpolated = V.mesh.comm.allreduce(int(np.count_nonzero(np.diff(offsets) > 1)), op=MPI.SUM)
    mpc.interpolated_slaves = interpolated  # slaves tied to > 1 master: the faces' nodes do not match
    if interpolated and len(axes) == 2:
        raise BoundaryError(
            f"periodic faces do not match: {interpolated} slave dofs interpolate between masters. "
            "In 3D this can tie slaves near the edges to other slaves (on a gmsh box the "
            "velocity matrix became indefinite, CG: DIVERGED_INDEFINITE_MAT); "
            "the mesh needs matching nodes on opposite faces (gmsh setPeriodic, or a structured box)")
    return mpc


# ---------------------------------------------------------------- assembly with or without MPC
class ConstrainedSpace:
    """Assembly, solution vector and copy-back on V, with an optional MPC.

    Without an MPC it is plain dolfinx.fem.petsc. With one, matrices and vectors
    are the MPC-reduced ones (slave rows are identity rows, slave entries of the
    right-hand side zero) and a solution needs ``backsubstitute``; the solution
    lives on ``mpc.function_space`` (more ghosts than V), so results are copied
    into ordinary Functions on V (owned dofs, then a forward scatter) before they
    are used as coefficients (PLATFORM.md: collapsing MPC functions corrupted the heap).
    """

    def __init__(self, V, mpc=None):
        self.V = V
        self.mpc = mpc
        self.space = mpc.function_space if mpc is not None else V
        local = int(mpc.num_local_slaves) if mpc is not None else 0
        self.num_slaves = V.mesh.comm.allreduce(local, op=MPI.SUM)  # global number of slave dofs

    # --- matrices and vectors
    def matrix(self, a, bcs=(), A: PETSc.Mat | None = None) -> PETSc.Mat:
        """Assemble the compiled bilinear form a (with Dirichlet rows of bcs) into A (created if None)."""
        bcs = list(bcs)
        if self.mpc is not None:
            return dolfinx_mpc.assemble_matrix(a, self.mpc, bcs=bcs, A=A)
        if A is None:
            A = fem.petsc.create_matrix(a)
        A.zeroEntries()
        fem.petsc.assemble_matrix(A, a, bcs=bcs)
        A.assemble()
        return A

    def system(self, a, L, w):
        """(A, b, x) for the compiled forms a, L whose solution goes to the Function w.

        Without an MPC, x is w.vector (the solve writes into w directly); with one, A is
        assembled once to get the MPC's sparsity and x is a separate vector of the MPC
        layout (more ghosts than w's space), copied into w after a solve."""
        if self.mpc is None:
            return fem.petsc.create_matrix(a), fem.petsc.create_vector(L), w.vector
        return self.matrix(a), self.new_vector(), self.new_vector()

    def new_vector(self) -> PETSc.Vec:
        """A ghosted vector with the layout of this space's systems."""
        imap = self.space.dofmap.index_map
        return dolfinx.cpp.la.petsc.create_vector(imap, self.space.dofmap.index_map_bs)

    def rhs(self, L, b: PETSc.Vec, a=None, bcs=()) -> PETSc.Vec:
        """b = assembled L, lifted by the Dirichlet values of bcs through a, ghosts summed, bcs set."""
        bcs = list(bcs)
        if self.mpc is not None:
            dolfinx_mpc.assemble_vector(L, self.mpc, b=b)  # zeroes b first
            if bcs:
                dolfinx_mpc.apply_lifting(b, [a], [bcs], self.mpc)
        else:
            with b.localForm() as loc:
                loc.set(0.0)
            fem.petsc.assemble_vector(b, L)
            if bcs:
                fem.petsc.apply_lifting(b, [a], [bcs])
        b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        if bcs:
            fem.petsc.set_bc(b, bcs)
        return b

    def finish(self, x: PETSc.Vec) -> None:
        """After a solve into x: update ghosts and, with an MPC, set the slaves."""
        x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)
        if self.mpc is not None:
            self.mpc.backsubstitution(x)

    def constants(self) -> PETSc.NullSpace:
        """Null space of a pure-Neumann/periodic scalar operator: the constants.

        With an MPC the reduced matrix has identity rows at the slaves, so its null
        vector is 1 at the non-slave dofs and 0 at the slaves."""
        comm = self.V.mesh.comm
        if self.mpc is None:
            return PETSc.NullSpace().create(constant=True, comm=comm)
        ones = self.new_vector()
        with ones.localForm() as loc:
            arr = loc.array
            arr[:] = 1.0
            arr[np.asarray(self.mpc.slaves, dtype=np.int64)] = 0.0
        ones.normalize()
        return PETSc.NullSpace().create(vectors=[ones], comm=comm)

    def is_slave_owned(self) -> np.ndarray:
        """Boolean mask over the owned (blocked-expanded) dofs: True at slaves."""
        bs = self.V.dofmap.index_map_bs
        n = self.V.dofmap.index_map.size_local * bs
        mask = np.zeros(n, dtype=bool)
        if self.mpc is not None:
            s = np.asarray(self.mpc.slaves, dtype=np.int64)
            mask[s[s < n]] = True
        return mask

    def copy(self, x: PETSc.Vec, out: fem.Function) -> None:
        """Owned values of the solution vector x into the ordinary Function out (on V), ghosts updated."""
        bs = self.V.dofmap.index_map_bs
        n = self.V.dofmap.index_map.size_local * bs
        with x.localForm() as loc:
            out.x.array[:n] = loc.array_r[:n]
        out.x.scatter_forward()



# ---------------------------------------------------------------- the fluid boundary
class FluidBoundary:
    """The fluid's boundary condition: Dirichlet BCs of u and, for walls_periodic, the MPCs."""

    kind: str  # "walls_periodic" or "box_shear"
    gamma: float  # shear rate of the wall velocity
    box: Box  # the mesh's bounding box
    u_wall: fem.Function  # Dirichlet values of u (shear profile); re-interpolate to change them
    bcs_u: list  # Dirichlet BCs of u (and ũ)
    mpc_u: dolfinx_mpc.MultiPointConstraint | None  # periodic constraint on Vu (walls_periodic)
    mpc_p: dolfinx_mpc.MultiPointConstraint | None  # periodic constraint on the pressure space (walls_periodic)
    wall_tags: tuple[int, ...]  # facet tags carrying the Dirichlet condition
    velocity: ConstrainedSpace  # assembly on Vu (with mpc_u)
    scalar: ConstrainedSpace  # assembly on the pressure space (with mpc_p); others: constrained(V)

    def __init__(self, kind, gamma, box, V, u_wall, bcs_u, mpc_u, mpc_p, wall_tags):
        self.kind, self.gamma, self.box = kind, float(gamma), box
        self.u_wall, self.bcs_u, self.mpc_u, self.mpc_p = u_wall, bcs_u, mpc_u, mpc_p
        self.wall_tags = tuple(wall_tags)
        self.velocity = ConstrainedSpace(u_wall.function_space, mpc_u)
        self.scalar = ConstrainedSpace(V, mpc_p)
        self._spaces = {id(V): self.scalar}

    def constrained(self, V) -> ConstrainedSpace:
        """The ConstrainedSpace for a scalar space V without Dirichlet conditions (the
        pressure space gives ``scalar``; another one, e.g. a P2 λ space, gets its own
        periodic MPC with walls_periodic, built once). Collective on first use."""
        if id(V) not in self._spaces:
            mpc = periodic_mpc(V, self.box) if self.periodic else None
            self._spaces[id(V)] = ConstrainedSpace(V, mpc)
        return self._spaces[id(V)]

    @property
    def periodic(self) -> bool:
        return self.kind == "walls_periodic"

    def describe(self) -> str:
        """One line naming the condition in use (for run logs). Not collective."""
        box, dim = self.box, self.box.dim
        ax = "xyz"[box.wall_axis]
        prof = f"u = ({self.gamma:g}·{ax}, 0)" if dim == 2 else f"u = ({self.gamma:g}·{ax}, 0, 0)"
        if self.kind == "walls_periodic":
            per = " and ".join("xyz"[a] for a in box.periodic_axes)
            return (f"walls_periodic: {prof} on the walls {ax} = {box.lo[box.wall_axis]:g}, "
                    f"{box.hi[box.wall_axis]:g} (facet tags {', '.join(map(str, self.wall_tags))}); "
                    f"periodic in {per} for u, p, λ (dolfinx_mpc: {self.velocity.num_slaves} velocity "
                    f"and {self.scalar.num_slaves} scalar slave dofs"
                    + (", faces not matching: interpolated" if self.mpc_p.interpolated_slaves else "") + ")")
        return (f"box_shear: {prof} on the whole box boundary "
                f"(facet tags {', '.join(map(str, self.wall_tags))}); p, λ pure Neumann")


def wall_tags(kind: str, dim: int) -> tuple[int, ...]:
    """Facet tags (meshes.box.WALL_TAGS) that carry the wall velocity: the two walls
    normal to y (2D) / z (3D) with walls_periodic, every face with box_shear."""
    if kind not in KINDS:
        raise BoundaryError(f"boundary = {kind!r} must be one of {', '.join(KINDS)}")
    if kind == "walls_periodic":
        ax = "xyz"[dim - 1]
        return (WALL_TAGS[ax + "-"], WALL_TAGS[ax + "+"])
    return tuple(sorted(WALL_TAGS.values()))[: 2 * dim]


def _wall_dofs(Vu, box: Box, facet_tags, tags, mesh=None):
    """Velocity dofs on the facets with the given tags (geometry if facet_tags is None);
    Vu may be a (sub-space, collapsed space) pair, then pass ``mesh``."""
    mesh = mesh if mesh is not None else Vu.mesh
    fdim = mesh.topology.dim - 1
    if facet_tags is not None:
        facets = np.concatenate([facet_tags.find(t) for t in tags]).astype(np.int32)
    else:
        names = {v: k for k, v in WALL_TAGS.items()}

        def marker(x):
            sel = np.zeros(x.shape[1], dtype=bool)
            for t in tags:
                name = names[t]
                sel |= box.on(x, "xyz".index(name[0]), +1 if name[1] == "+" else -1)
            return sel

        facets = dolfinx.mesh.locate_entities_boundary(mesh, fdim, marker)
    return fem.locate_dofs_topological(Vu, fdim, np.unique(facets))


def fluid_boundary(kind: str, V, Vu, facet_tags=None, gamma: float = 0.0) -> FluidBoundary:
    """Dirichlet BCs and (walls_periodic) MPCs for the fluid steps.

    Args:
        kind: "walls_periodic" or "box_shear".
        V, Vu: the State's pressure space (P1: ``State.Vp``, which is ``State.V`` for
            P1 phase fields) and P2 vector space.
        facet_tags: box facet tags (meshes.box.WALL_TAGS); None locates the faces by geometry.
        gamma: shear rate of the wall velocity (0 for physics.flow = "none").
    Collective.
    """
    mesh = Vu.mesh
    box = Box.of(mesh)
    dim = box.dim
    tags = wall_tags(kind, dim)
    if facet_tags is not None:
        have = set(np.unique(facet_tags.values).tolist())
        have = set().union(*mesh.comm.allgather(have))
        missing = [t for t in tags if t not in have]
        if missing:
            raise BoundaryError(f"boundary {kind}: facet tags {missing} missing from the mesh "
                                f"(expected meshes.box.WALL_TAGS)")
    u_wall = fem.Function(Vu, name="u_wall")
    u_wall.interpolate(shear_profile(gamma, dim))
    bcs_u = [fem.dirichletbc(u_wall, _wall_dofs(Vu, box, facet_tags, tags))]
    mpc_u = mpc_p = None
    if kind == "walls_periodic":
        mpc_u = periodic_mpc(Vu, box, bcs_u)
        mpc_p = periodic_mpc(V, box)
    return FluidBoundary(kind, gamma, box, V, u_wall, bcs_u, mpc_u, mpc_p, tags)
