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

- ``"mg"``: FGMRES with the monolithic multigrid femvesicle.precond.MembraneMG on
  (c, ω_c) (its hierarchy under ``-composition_hierarchy_...``), to rtol 10⁻¹²: 4–11
  iterations on every mesh measured, 7–17× faster than MUMPS on a 72k-dof 3D mesh
  (docs/composition.md).

Any ``-composition_...`` PETSc option overrides these defaults.

A step never writes NaN into the state: its ``system`` (solvers.LinearSystem)
solves into a work function and copies c, ω_c into ``state.c``, ``state.omega_c``
only after the converged reason and the values were accepted.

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

import time
from typing import Callable

import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle.forms import energy as E
from femvesicle.forms.composition import composition_forms
from femvesicle.precond import MG, MembraneMG
from femvesicle.solvers import DIRECT, LinearSystem, Record, lagged_lu

#: cfg.solver.composition = "iterative": GMRES + lagged MUMPS LU (see module docstring).
ITERATIVE = lagged_lu(rtol=1e-11, atol=1e-15)
#: cfg.solver.composition = "mg": FGMRES + MembraneMG. 1e-12: c off the membrane is a harmonic
#: extension held only by δ, and at 1e-10 it differed from MUMPS's by up to 1e-4 there
MULTIGRID = {**MG, "ksp_rtol": 1e-12, "ksp_atol": 1e-15}

PREFIX = "composition_"


def mixed_space(mesh, degree: int = 1) -> fem.FunctionSpace:
    """Pk × Pk for (c, ω_c), k = degree (the State's ``V``)."""
    Pk = ufl.FiniteElement("Lagrange", mesh.ufl_cell(), degree)
    return fem.FunctionSpace(mesh, ufl.MixedElement([Pk, Pk]))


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
    system: LinearSystem  # forms, matrix, KSP (prefix composition_)

    def __init__(self, state, cfg, refactor_its: int = 20):
        from femvesicle.membrane import phase_space

        self.state, self.cfg = state, cfg
        mesh, i = state.mesh, cfg.interface
        self.W = mixed_space(mesh, state.degree)
        self.phi_n = fem.Function(state.V, name="phi_n")
        self.phi_n.x.array[:] = state.phi.x.array
        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.first_dt))
        self.delta = fem.Constant(mesh, PETSc.ScalarType(i.delta_zeta))
        a, L = composition_forms(self.W, state.c, state.phi, self.phi_n, state.omega, state.u,
                                 cfg.physics, i.eps_phi, i.eps_c, self.dt, self.delta,
                                 degree=state.degree, c_well=i.c_well)
        #: periodic MPC on W with walls_periodic; plain dolfinx with box_shear
        self.space = phase_space(self.W, cfg)
        mode = cfg.solver.composition
        iterative = mode == "iterative"
        self.system = LinearSystem(
            fem.form(a), fem.form(L), self.space, PREFIX,
            {"iterative": ITERATIVE, "mg": MULTIGRID}.get(mode, DIRECT),
            fields=(state.c, state.omega_c), guess="fields" if mode != "direct" else None,
            lag={"max_age": 10**9, "max_its": refactor_its} if iterative else None, splits=("c", "omega_c"))
        self.mg = None
        if mode == "mg":
            self.mg = MembraneMG(self.space, ufl.TrialFunctions(self.W)[0], ufl.TestFunctions(self.W)[0],
                                 PREFIX + "hierarchy_")
            self.mg.configure(self.system.ksp)
            self.system.after_reset = lambda: self.mg.configure(self.system.ksp)  # reset frees PCMG's levels
        # ∫ζ_φ c with the current φ, c: the conserved quantity.
        self._mass = fem.form(E.zeta(state.phi, i.eps_phi) * state.c * ufl.dx)

    @property
    def A(self):
        return self.system.A

    @property
    def b(self):
        return self.system.b

    def mass(self) -> float:
        """∫ ζ_φ(φ) c over Ω for the state's current φ and c (summed over ranks)."""
        return self.state.comm.allreduce(fem.assemble_scalar(self._mass), op=MPI.SUM)

    def assemble(self, dt: float) -> None:
        """Assemble A and b for a step of length dt into the existing Mat and Vec."""
        self.dt.value = dt
        self.system.assemble_matrix()
        self.system.assemble_rhs()

    def advance(self, dt: float) -> Record:
        """One step of length dt: writes state.c = cⁿ⁺¹, state.omega_c = ω_cⁿ⁺¹ and
        takes φⁿ⁺¹ as the next step's φⁿ. Raises SolverError (state unchanged) when
        the solve fails."""
        t0 = time.perf_counter()
        self.assemble(dt)
        rec = self.system.solve("composition step")
        self.system.store()
        self.phi_n.x.array[:] = self.state.phi.x.array
        rec.seconds = time.perf_counter() - t0
        return rec

    def destroy(self) -> None:
        self.system.destroy()
        if self.mg is not None:
            self.mg.destroy()


# ---------------------------------------------------------------- fixed membrane (section 3.1)
class FixedMembraneComposition:
    """Stepper for ``physics.fix_membrane = true``: φ held, u ≡ 0, ω that of the
    initial analytic profile (initial.set_omega); ``advance(dt)`` is one composition step."""

    def __init__(self, state, cfg):
        state.u.x.array[:] = 0.0
        from femvesicle.initial import set_omega

        set_omega(state, cfg)
        self.state = state
        self.composition = CompositionStep(state, cfg)

    def advance(self, dt: float) -> Record:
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
    dt_of = dt if callable(dt) else (lambda k, d=(cfg.time.first_dt if dt is None else dt): d)
    for k in range(1, n_steps + 1):
        h = float(dt_of(k))
        stepper.advance(h)
        state.t += h
        state.step += 1
        if callback is not None and (k % every == 0 or k == n_steps):
            if callback(state, stepper.composition) is False:
                break
    return stepper


__all__ = ["CompositionStep", "FixedMembraneComposition", "run_fixed_membrane",
           "mixed_space", "ITERATIVE", "PREFIX"]
