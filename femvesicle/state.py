"""The solution state: mesh, spaces and every field at the current time.

A State is the only thing the split steps share.  It can be rebuilt on a new
mesh (re-adaptation) or from a checkpoint: the steps take a State and build
their forms from its functions, so after a rebuild the steps are rebuilt too.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import dolfinx
import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc


@dataclass
class State:
    mesh: dolfinx.mesh.Mesh
    facet_tags: dolfinx.mesh.MeshTags | None
    V: fem.FunctionSpace  # P1 scalar: phi, omega, g, c, omega_c, lam, p
    Vu: fem.FunctionSpace  # P2 vector: u (Taylor-Hood with P1 pressure)
    phi: fem.Function  # membrane phase field, +1 inside
    omega: fem.Function  # phase-field mean curvature
    g: fem.Function  # chemical potential of phi
    c: fem.Function  # composition, +1 = l_d
    omega_c: fem.Function  # chemical potential of c
    u: fem.Function  # velocity
    p: fem.Function  # pressure
    lam: fem.Function  # local inextensibility multiplier
    t: float = 0.0
    step: int = 0
    S0: float = float("nan")  # membrane area at t = 0 (area penalty reference)
    extras: dict = field(default_factory=dict)

    @classmethod
    def on_mesh(cls, mesh, facet_tags=None) -> "State":
        """All fields zero on ``mesh``."""
        V = fem.FunctionSpace(mesh, ("Lagrange", 1))
        Vu = fem.VectorFunctionSpace(mesh, ("Lagrange", 2))
        names = ("phi", "omega", "g", "c", "omega_c", "p", "lam")
        fs = {}
        for n in names:
            fs[n] = fem.Function(V, name=n)
        u = fem.Function(Vu, name="u")
        return cls(mesh=mesh, facet_tags=facet_tags, V=V, Vu=Vu, u=u, **fs)

    @property
    def comm(self):
        return self.mesh.comm

    @property
    def dim(self) -> int:
        return self.mesh.geometry.dim

    def scalar_fields(self) -> dict[str, fem.Function]:
        return {n: getattr(self, n) for n in ("phi", "omega", "g", "c", "omega_c", "p", "lam")}

    def all_finite(self) -> bool:
        """True when every field is finite on every rank."""
        ok = all(np.isfinite(f.x.array).all() for f in (*self.scalar_fields().values(), self.u))
        return bool(self.comm.allreduce(ok, op=MPI.LAND))


def integrate(comm, integrand) -> float:
    """∫ integrand over the whole mesh, summed over ranks."""
    local = fem.assemble_scalar(fem.form(integrand))
    return comm.allreduce(local, op=MPI.SUM)


def project(expr, V, out: fem.Function | None = None) -> fem.Function:
    """L² projection of a UFL expression onto V: ∫ out·v = ∫ expr·v."""
    return solve_mass(ufl.inner(expr, ufl.TestFunction(V)), V, out)


def solve_mass(rhs, V, out: fem.Function | None = None, what: str = "L2 projection") -> fem.Function:
    """Solve ∫ out·v dx = ∫ rhs dx for out in V, rhs a UFL integrand linear in
    ufl.TestFunction(V) (CG + Jacobi on the mass matrix, options prefix ``project_``)."""
    from femvesicle.solvers import make_ksp, solve

    u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
    dx = ufl.dx(domain=V.mesh)
    A = fem.petsc.assemble_matrix(fem.form(ufl.inner(u, v) * dx))
    A.assemble()
    b = fem.petsc.assemble_vector(fem.form(rhs * dx))
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    out = out if out is not None else fem.Function(V)
    ksp = make_ksp(V.mesh.comm, "project_", {"ksp_type": "cg", "pc_type": "jacobi",
                                             "ksp_rtol": 1e-12, "ksp_atol": 1e-14})
    ksp.setOperators(A)
    try:
        solve(ksp, b, out.vector, what)
    finally:
        ksp.destroy(); A.destroy(); b.destroy()
    out.x.scatter_forward()
    return out
