"""Step 2, the composition: one linear solve for (c, ω_c)ⁿ⁺¹ per time step.

The weak form and its regularization are in :mod:`femvesicle.forms.composition`.
:class:`CompositionStep` owns the compiled forms, the matrix (reassembled into
the same Mat every step) and a KSP with options prefix ``composition_``:

- ``cfg.solver.composition = "direct"`` (default): MUMPS LU every step
  (``solvers.DIRECT``); the matrix changes every step through f''(cⁿ), m(cⁿ)
  and ζ(φⁿ⁺¹).
- ``"iterative"``: GMRES preconditioned by a MUMPS LU of an *earlier* step's
  matrix (lagged factorization).  The matrix changes slowly from step to step,
  so one factorization serves many steps; it is redone when GMRES needs more
  than ``refactor_its`` iterations or fails.  Scales in time per step, not in
  memory; for large 3D runs ``-composition_pc_type fieldsplit`` is wired up
  (the c and ω_c index sets are set), e.g.
  ``-composition_pc_fieldsplit_type schur -composition_pc_fieldsplit_schur_fact_type full``.

Any ``-composition_...`` PETSc option overrides these defaults.

A step never writes NaN into the state: it solves into a work function and
copies c, ω_c into ``state.c``, ``state.omega_c`` only after ``solvers.solve``
accepted the converged reason and the norm.

Inputs read from the state at ``advance``: φⁿ⁺¹ = ``state.phi`` (after Step 1,
or the fixed φ), ωⁿ⁺¹ = ``state.omega``, uⁿ = ``state.u``, cⁿ = ``state.c``.
φⁿ is the step's own copy of ``state.phi`` taken at the end of the previous
``advance`` (or at construction).

:func:`run_fixed_membrane` runs the step alone on a fixed membrane (section 3.1).

With ``physics.boundary = "walls_periodic"`` c and ω_c are periodic across the
non-wall faces (x in 2D, x and y in 3D): a dolfinx_mpc MultiPointConstraint on
each of W.sub(0), W.sub(1) (``membrane.periodic_space``), MPC assembly, solve
into an MPC-layout vector, back-substitution and a copy of its owned values into
the ordinary work function (never a collapse of the MPC space: PLATFORM.md).
The walls keep the natural no-flux conditions; ``box_shear`` assembles with plain
dolfinx, as before.
"""
from __future__ import annotations

import logging
from typing import Callable

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
from femvesicle.boundary import ConstrainedSpace
from femvesicle.forms import energy as E
from femvesicle.forms.composition import composition_forms
from femvesicle.solvers import DIRECT, SolverError, make_ksp, solve

log = logging.getLogger("femvesicle")

#: cfg.solver.composition = "iterative": GMRES + lagged MUMPS LU (see module docstring).
ITERATIVE = {
    "ksp_type": "gmres",
    "ksp_gmres_restart": 60,
    "ksp_max_it": 60,
    "ksp_rtol": 1e-11,
    "ksp_atol": 1e-15,
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
    "mat_mumps_icntl_24": 1,
}

PREFIX = "composition_"

def mixed_space(mesh, degree: int = 1) -> fem.FunctionSpace:
    """Pk × Pk for (c, ω_c), k = degree (the State's ``V``)."""
    Pk = ufl.FiniteElement("Lagrange", mesh.ufl_cell(), degree)
    return fem.FunctionSpace(mesh, ufl.MixedElement([Pk, Pk]))


def _sub_map(V: fem.FunctionSpace, W: fem.FunctionSpace, i: int) -> np.ndarray:
    """Index array m with W-function.x.array[m] = the values of sub-space i in V's local dof order."""
    nV = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
    cV = V.dofmap.list.array
    cW = W.sub(i).dofmap.list.array
    assert cV.size == cW.size
    m = np.full(nV, -1, dtype=np.int64)
    m[cV] = cW
    assert (m >= 0).all(), "sub-space and V do not cover the same dofs"
    return m


class CompositionStep:
    """Step 2 of the split-step scheme (MODEL.md), forms compiled once.

        (ζⁿ⁺¹cⁿ⁺¹ − ζⁿcⁿ)/Δt + ∇·(ζⁿcⁿuⁿ) = (1/Pe_Γ)∇·(ζⁿ⁺¹ m(cⁿ)∇ω_cⁿ⁺¹)
        ζⁿ⁺¹ω_cⁿ⁺¹ = (1/Ca)(1/(2ε_φ))κ'(ωⁿ⁺¹)² + Cs σ'ζⁿ⁺¹
                     + Cn η_c[ζⁿ⁺¹(f'(cⁿ) + f''(cⁿ)(cⁿ⁺¹ − cⁿ))/ε_c − ε_c∇·(ζⁿ⁺¹∇cⁿ⁺¹)]

    with ζ + δ where ζ multiplies the unknowns off the membrane (forms/composition.py);
    ∫ζ_φ c is conserved exactly.
    """

    W: fem.FunctionSpace  # V × V (c, ω_c), P1 or P2
    phi_n: fem.Function  # φⁿ: state.phi at the end of the previous step
    dt: fem.Constant  # Δt of the current step
    delta: fem.Constant  # ζ regularization interface.delta_zeta

    def __init__(self, state, cfg, refactor_its: int = 20):
        self.state, self.cfg = state, cfg
        mesh, comm = state.mesh, state.comm
        i = cfg.interface
        self.W = mixed_space(mesh, state.degree)
        self.phi_n = fem.Function(state.V, name="phi_n")
        self.phi_n.x.array[:] = state.phi.x.array
        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.dt))
        self.delta = fem.Constant(mesh, PETSc.ScalarType(i.delta_zeta))
        a, L = composition_forms(self.W, state.c, state.phi, self.phi_n, state.omega, state.u,
                                 cfg.physics, i.eps_phi, i.eps_c, self.dt, self.delta,
                                 degree=state.degree)
        self.a, self.L = fem.form(a), fem.form(L)
        self.w = fem.Function(self.W)  # work function: the solve writes here, never into the state
        #: walls_periodic: the periodic MPC on W (c, ω_c); None for box_shear
        self.space = None
        if cfg.physics.boundary == "walls_periodic":
            from femvesicle.membrane import periodic_space

            self.space = periodic_space(self.W)
        # plain dolfinx assembly for box_shear, MPC-reduced for walls_periodic
        self._assembler = self.space if self.space is not None else ConstrainedSpace(self.W)
        self.A, self.b, self._x = self._assembler.system(self.a, self.L, self.w)
        self._map_c = _sub_map(state.V, self.W, 0)
        self._map_w = _sub_map(state.V, self.W, 1)

        self.iterative = cfg.solver.composition == "iterative"
        self.ksp = make_ksp(comm, PREFIX, ITERATIVE if self.iterative else DIRECT, self.A)
        self._set_fieldsplit_is()
        self.refactor_its = refactor_its
        self._factored = False
        self.iterations = 0  # KSP iterations of the last solve
        self.factorizations = 0  # LU factorizations so far (iterative mode)
        # ∫ζ_φ c with the current φ, c: the conserved quantity.
        self._mass = fem.form(E.zeta(state.phi, i.eps_phi) * state.c * ufl.dx)

    # ------------------------------------------------------------ set-up helpers
    def _set_fieldsplit_is(self) -> None:
        pc = self.ksp.getPC()
        if pc.getType() != PETSc.PC.Type.FIELDSPLIT:
            return
        imap = self.W.dofmap.index_map
        n_own, start = imap.size_local, imap.local_range[0]
        iss = []
        for k, name in enumerate(("c", "omega_c")):
            dofs = np.asarray(self.W.sub(k).collapse()[1], dtype=np.int64)
            dofs = dofs[dofs < n_own] + start
            iss.append((name, PETSc.IS().createGeneral(dofs.astype(PETSc.IntType), comm=self.state.comm)))
        pc.setFieldSplitIS(*iss)

    def mass(self) -> float:
        """∫ ζ_φ(φ) c over Ω for the state's current φ and c (summed over ranks)."""
        return self.state.comm.allreduce(fem.assemble_scalar(self._mass), op=MPI.SUM)

    # ------------------------------------------------------------ the step
    def assemble(self, dt: float) -> None:
        """Assemble A and b for a step of length dt into the existing Mat and Vec."""
        self.dt.value = dt
        self._assembler.matrix(self.a, A=self.A)
        self._assembler.rhs(self.L, self.b)

    def _load_guess(self) -> None:
        """The state's c, ω_c as the initial guess (iterative mode)."""
        self.w.x.array[self._map_c] = self.state.c.x.array
        self.w.x.array[self._map_w] = self.state.omega_c.x.array
        if self.space is not None:  # the guess lives in the MPC-layout vector
            n = self.W.dofmap.index_map.size_local
            with self._x.localForm() as loc:
                loc.array[:n] = self.w.x.array[:n]
            self._x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)

    def _solve(self) -> int:
        x = self._x
        if not self.iterative:
            return solve(self.ksp, self.b, x, "composition step")
        # Lagged LU: reuse the last factorization; refactor when it no longer serves.
        self.ksp.setInitialGuessNonzero(True)
        self._load_guess()
        if self._factored:
            self.ksp.getPC().setReusePreconditioner(True)
            try:
                its = solve(self.ksp, self.b, x, "composition step")
                if its <= self.refactor_its:
                    return its
            except SolverError:
                self._load_guess()
        self.ksp.getPC().setReusePreconditioner(False)
        self.factorizations += 1
        its = solve(self.ksp, self.b, x, "composition step")
        self._factored = True
        return its

    def advance(self, dt: float) -> int:
        """One step of length dt: writes state.c = cⁿ⁺¹, state.omega_c = ω_cⁿ⁺¹ and
        takes φⁿ⁺¹ as the next step's φⁿ.  Returns the KSP iteration count.
        Raises SolverError (state unchanged) when the solve fails."""
        self.assemble(dt)
        its = self._solve()
        if self.space is not None:  # slaves from their masters, owned values into w
            self.space.finish(self._x)
            self.space.copy(self._x, self.w)
        self.w.x.scatter_forward()
        arr = self.w.x.array
        if not np.isfinite(arr).all():  # solve() checks the global norm; this is the local guard
            raise SolverError("composition step: non-finite values in the solution")
        self.state.c.x.array[:] = arr[self._map_c]
        self.state.omega_c.x.array[:] = arr[self._map_w]
        self.phi_n.x.array[:] = self.state.phi.x.array
        self.iterations = its
        return its

    def destroy(self) -> None:
        self.ksp.destroy()
        self.A.destroy()
        self.b.destroy()
        if self.space is not None:
            self._x.destroy()


# ---------------------------------------------------------------- fixed membrane (section 3.1)
def project_omega(state, cfg) -> None:
    """state.omega = L² projection of η(f'(φ)/ε_φ − ε_φΔφ) (the one in femvesicle.initial)."""
    from femvesicle.initial import set_omega

    set_omega(state, cfg)


class FixedMembraneComposition:
    """Stepper for ``physics.fix_membrane = true``: φ held, u ≡ 0, ω that of the
    initial analytic profile (initial.set_omega); ``advance(dt)`` is one composition step."""

    def __init__(self, state, cfg):
        state.u.x.array[:] = 0.0
        project_omega(state, cfg)
        self.state = state
        self.composition = CompositionStep(state, cfg)

    def advance(self, dt: float) -> int:
        return self.composition.advance(dt)


def run_fixed_membrane(state, cfg, n_steps: int, dt: float | Callable[[int], float] | None = None,
                       callback: Callable[[object, "CompositionStep"], object] | None = None,
                       every: int = 1) -> FixedMembraneComposition:
    """Run ``n_steps`` composition steps on the fixed membrane of ``state``.

    dt: a number, a function k ↦ Δt of step k = 1, 2, ... (e.g. a growing step),
    or None for cfg.time.dt.  Advances state.t and state.step.  callback(state,
    step) runs after every ``every`` steps (and after the last one); if it returns
    False the run stops early.  Returns the stepper (its ``.composition`` has the
    KSP, ``mass()``).
    """
    stepper = FixedMembraneComposition(state, cfg)
    dt_of = dt if callable(dt) else (lambda k, d=(cfg.time.dt if dt is None else dt): d)
    for k in range(1, n_steps + 1):
        h = float(dt_of(k))
        stepper.advance(h)
        state.t += h
        state.step += 1
        if callback is not None and (k % every == 0 or k == n_steps):
            if callback(state, stepper.composition) is False:
                break
    return stepper


__all__ = ["CompositionStep", "FixedMembraneComposition", "run_fixed_membrane", "project_omega",
           "mixed_space", "ITERATIVE", "PREFIX"]
