"""The solution state: mesh, spaces and every field at the current time.

A State is the only thing the split steps share.  It can be rebuilt on a new
mesh (re-adaptation) or from a checkpoint: the steps take a State and build
their forms from its functions, so after a rebuild the steps are rebuilt too.

Spaces: ``V`` is the scalar phase-field space, P1 or P2 (``mesh.degree``), for
φ, ω, g, c, ω_c and λ; ``Vp`` is P1 for the pressure p (Taylor–Hood with the P2
velocity space ``Vu``).  With degree 1, ``Vp`` is the same object as ``V``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import dolfinx
import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI


#: The scalar fields on ``State.V`` (P1 or P2, ``mesh.degree``); the pressure p is on ``State.Vp`` (P1).
PHASE_FIELDS = ("phi", "omega", "g", "c", "omega_c", "lam")


@dataclass
class State:
    mesh: dolfinx.mesh.Mesh
    facet_tags: dolfinx.mesh.MeshTags | None
    V: fem.FunctionSpace  # scalar P1 or P2 (mesh.degree): phi, omega, g, c, omega_c, lam
    Vu: fem.FunctionSpace  # P2 vector: u (Taylor-Hood with P1 pressure)
    phi: fem.Function  # membrane phase field, +1 inside
    omega: fem.Function  # phase-field mean curvature
    g: fem.Function  # chemical potential of phi
    c: fem.Function  # composition, +1 = l_d
    omega_c: fem.Function  # chemical potential of c
    u: fem.Function  # velocity
    p: fem.Function  # pressure, on Vp (P1)
    lam: fem.Function  # local inextensibility multiplier
    Vp: fem.FunctionSpace | None = None  # P1 scalar: p (the same object as V when degree = 1)
    t: float = 0.0
    step: int = 0
    S0: float = float("nan")  # membrane area at t = 0 (area penalty reference)
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.Vp is None:
            self.Vp = self.p.function_space

    @classmethod
    def on_mesh(cls, mesh, facet_tags=None, degree: int = 1, velocity_degree: int = 2) -> "State":
        """All fields zero on ``mesh``: phi, omega, g, c, omega_c, lam in P``degree``
        (``V``), p in P1 (``Vp``, which *is* ``V`` for degree 1), u in P``velocity_degree``
        vector (``Vu``: P2, Taylor–Hood, or P1, mesh.velocity_degree)."""
        for name, d in (("degree", degree), ("velocity_degree", velocity_degree)):
            if d not in (1, 2):
                raise ValueError(f"State.on_mesh: {name} = {d} must be 1 or 2")
        V = fem.FunctionSpace(mesh, ("Lagrange", degree))
        Vp = V if degree == 1 else fem.FunctionSpace(mesh, ("Lagrange", 1))
        Vu = fem.VectorFunctionSpace(mesh, ("Lagrange", velocity_degree))
        fs = {n: fem.Function(V, name=n) for n in PHASE_FIELDS}
        p = fem.Function(Vp, name="p")
        u = fem.Function(Vu, name="u")
        return cls(mesh=mesh, facet_tags=facet_tags, V=V, Vu=Vu, Vp=Vp, u=u, p=p, **fs)

    @property
    def degree(self) -> int:
        """Lagrange degree of V (the phase-field fields)."""
        return self.V.ufl_element().degree()

    @property
    def velocity_degree(self) -> int:
        """Lagrange degree of Vu (2: Taylor–Hood; 1: stabilized P1–P1)."""
        return self.Vu.ufl_element().degree()

    @property
    def comm(self):
        return self.mesh.comm

    @property
    def dim(self) -> int:
        return self.mesh.geometry.dim

    def scalar_fields(self) -> dict[str, fem.Function]:
        """Every scalar field by name; p is on Vp, the others on V."""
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
    ufl.TestFunction(V) (solvers.Projector: CG + Jacobi, options prefix ``project_``)."""
    from femvesicle.boundary import ConstrainedSpace
    from femvesicle.solvers import Projector

    out = out if out is not None else fem.Function(V)
    proj = Projector(ConstrainedSpace(V), lambda v: rhs, "project_", out=out)
    try:
        proj(what)
    finally:
        proj.destroy()
    return out
