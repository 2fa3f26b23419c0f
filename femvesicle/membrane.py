"""Step 1, the membrane: one linear solve for (φ, ω, g)ⁿ⁺¹ per time step.

The weak form is in :mod:`femvesicle.forms.membrane`; this module owns its
compiled forms, matrix and KSP (options prefix ``membrane_``), and the free
energy that the step must not increase without flow (:class:`MembraneEnergy`).
:func:`relax` runs the step alone with u ≡ 0 (no-flow relaxation).

With ``physics.boundary = "walls_periodic"`` φ, ω and g are periodic across the
non-wall faces (x in 2D, x and y in 3D; MODEL.md "Boundary conditions"): a
dolfinx_mpc MultiPointConstraint on each sub-space of W (``periodic_space``),
MPC assembly and back-substitution; the L² projections (b̃ⁿ, and ω(φ) of
MembraneEnergy) are periodic too. The walls keep the natural no-flux conditions.
``box_shear`` assembles with plain dolfinx, as before.
"""
from __future__ import annotations

import logging
import math
import time

import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
from femvesicle.boundary import Box, ConstrainedSpace, periodic_mpc
from femvesicle.forms import energy as E
from femvesicle.forms.membrane import b_expression, membrane_form, mixed_element, quadrature_degree
from femvesicle.precond import MG, MembraneMG
from femvesicle.solvers import DIRECT, LinearSystem, Projector, Record, field_index_sets, lagged_lu

log = logging.getLogger("femvesicle")

#: cfg.solver.membrane = "iterative": GMRES preconditioned by a MUMPS LU of an
#: earlier step's matrix. The matrix changes only through f''(φⁿ), m(φⁿ), κ(cⁿ)
#: and bⁿ, i.e. slowly, so one factorization serves many steps; it is redone
#: when GMRES needs more than ``refactor_its`` iterations (or fails).
ITERATIVE = lagged_lu(rtol=1e-10, atol=1e-14)
#: cfg.solver.membrane = "block": FGMRES with femvesicle.precond.MembranePC. rtol 1e-12: the
#: residual is dominated by the g rows (|g| ~ 10³), and at 1e-10 φ met the direct solve only to
#: ~10⁻⁷ (benchmarks/membrane_pc.py); at 1e-12, to 10⁻⁹ (tests/test_precond.py).
BLOCK = {"ksp_type": "fgmres", "ksp_gmres_restart": 100, "ksp_max_it": 300, "ksp_rtol": 1e-12, "ksp_atol": 1e-14}
#: cfg.solver.membrane = "mg": FGMRES with femvesicle.precond.MembraneMG (precond.MG), to the
#: same 1e-12 as "block" for the same reason
MULTIGRID = {**MG, "ksp_rtol": 1e-12, "ksp_atol": 1e-14}

#: Largest Δt measured energy-stable for the defaults (Ca 36, Cs 27, M_s 2000,
#: Pe 1000, ε 0.05) from the equilibrium profile, per dimension; above it the
#: first step already raises F (docs/membrane.md). The limit comes from f'
#: linearized about φⁿ (it is the same with M_s = 0), not from the area penalty.
DT_STABLE = {2: 10.0, 3: 10.0}


def is_periodic(cfg) -> bool:
    """True for ``physics.boundary = "walls_periodic"``: the phase fields are periodic."""
    return cfg.physics.boundary == "walls_periodic"


def periodic_space(V) -> ConstrainedSpace:
    """V (scalar or mixed) with every (sub-)space periodic across the non-wall box faces
    (femvesicle.boundary.periodic_mpc: + faces slaves of − faces, W.sub(i) one by one).
    Collective."""
    subs = [V.sub(i) for i in range(V.num_sub_spaces)] or None
    return ConstrainedSpace(V, periodic_mpc(V, Box.of(V.mesh), subspaces=subs))


def phase_space(V, cfg) -> ConstrainedSpace:
    """The ConstrainedSpace of a phase-field space V (scalar or mixed): periodic with
    walls_periodic, plain dolfinx with box_shear. Collective."""
    return periodic_space(V) if is_periodic(cfg) else ConstrainedSpace(V)


class MembraneEnergy:
    """Free energy without flow, term by term from forms.energy.terms (no kinetic part):

        F = (1/Ca)∫κ(c)ω²/(2ε) + Cs∫σ(c)ζ_φ + Cn∫ζ_cζ_φ + (M_s/2)(S − S₀)²/S₀

    ω is recomputed from φ as the L² projection of η(f'(φ)/ε − εΔφ) (not the
    linearized ωⁿ⁺¹ the step returns), so F is a function of (φ, c) alone.
    Also returned: ``bending_sharp`` = ∫κω²/(2εη) (the Helfrich ∫κH²/2 dS),
    S = ∫ζ_φ, ``volume`` = ∫(1 + φ)/2 and ``phi_integral`` = ∫φ.
    ``space``: the ConstrainedSpace of state.V (periodic with walls_periodic, so
    that the by-parts boundary term of ω cancels across the periodic faces; e.g.
    ``MembraneStep.scalar_space``); default: built from cfg.
    """

    def __init__(self, state, cfg, space: ConstrainedSpace | None = None):
        self.state, self.cfg = state, cfg
        p, i = cfg.physics, cfg.interface
        eps, dx = i.eps_phi, ufl.dx(domain=state.mesh)
        phi, c = state.phi, state.c
        space = space if space is not None else phase_space(state.V, cfg)
        self._omega = Projector(space, lambda v: E.omega_rhs(phi, v, eps), "membrane_omega_")
        terms = E.terms(phi, self._omega.out, c, None, p, eps, i.eps_c)
        terms.update(volume=(1 + phi) / 2, phi_integral=phi)
        self._forms = {k: fem.form(f * dx) for k, f in terms.items()}

    def __call__(self) -> dict[str, float]:
        self._omega()
        comm = self.state.comm
        out = {k: comm.allreduce(fem.assemble_scalar(f), op=MPI.SUM) for k, f in self._forms.items()}
        out["area"] = E.area_penalty(out["S"], self.state.S0, self.cfg.physics.M_s)
        out["total"] = out["bending"] + out["surface"] + out["line"] + out["area"]
        return out

    @property
    def omega(self) -> fem.Function:
        """ω(φ) of the last call."""
        return self._omega.out


class AreaFeedback:
    """Warns when the explicit area tension τ = M_s(S − S₀)/S₀ misbehaves.

    The lag makes τ a forward-Euler feedback τⁿ⁺¹ − τ* ≈ (1 − G)(τⁿ − τ*) with gain
    G = M_s (∂S/∂τ)/S₀: it is unstable for G > 2, which shows as a change Δτ that
    flips sign and grows from one step to the next. A single change larger than
    twice the surface tension Cs·min σ flips the sign of the total tension bⁿ and
    is flagged at once. At most one warning per 100 steps."""

    def __init__(self, cfg):
        self.cfg = cfg
        self._d_tau = 0.0  # last step's change of τ
        self._warned_at = -(10**9)

    def check(self, state, S_old: float, S_new: float, dt: float) -> None:
        p = self.cfg.physics
        d_tau = E.area_tension(S_new, state.S0, p.M_s) - E.area_tension(S_old, state.S0, p.M_s)
        d_prev, self._d_tau = self._d_tau, d_tau
        scale = p.Cs * min(1.0, p.sigma_S)
        # without surface tension (Cs = 0) no sign flip of b^n to guard; an oscillation
        # counts from a change of 1e-6 in S/S0
        floor = 1e-3 * scale if scale > 0 else 1e-6 * p.M_s
        growing = d_tau * d_prev < 0 and abs(d_tau) > abs(d_prev) > floor
        flips = scale > 0 and abs(d_tau) > 2 * scale
        if (flips or growing) and state.step - self._warned_at > 100:
            self._warned_at = state.step
            log.warning("membrane: the explicit area tension tau = M_s (S - S0)/S0 changed by %.3g in one "
                        "step (%s; S/S0 - 1 = %.3g, surface tension Cs min(sigma) = %.3g): the explicit "
                        "area penalty is unstable at dt = %g here; reduce time.dt or start from the "
                        "equilibrium profile (docs/membrane.md)", d_tau,
                        "oscillating and growing" if growing else "more than twice the surface tension",
                        S_new / state.S0 - 1, scale, dt)


class MembraneStep:
    """Step 1: (φ, ω, g)ⁿ⁺¹ from one linear solve (forms.membrane, MODEL.md Step 1).

        (φⁿ⁺¹ − φⁿ)/Δt + ∇·(φⁿuⁿ) = (1/Pe) ∇·(m(φⁿ)∇gⁿ⁺¹)
        gⁿ⁺¹ = bⁿωⁿ⁺¹ + (1/Ca)[κ(cⁿ)η f''(φⁿ)ωⁿ⁺¹/ε² − ηΔ(κ(cⁿ)ωⁿ⁺¹)] − ηε∇bⁿ·∇φⁿ
        ωⁿ⁺¹ = η[(f'(φⁿ) + f''(φⁿ)(φⁿ⁺¹ − φⁿ))/ε − εΔφⁿ⁺¹]
        bⁿ = −ω_cⁿcⁿ + Cn ζ_c(cⁿ) + M_s(S(φⁿ) − S₀)/S₀ + Cs σ(cⁿ)

    Reads φⁿ, cⁿ, ω_cⁿ, uⁿ and S₀ from the State, writes φ, ω, g back (c, ω_c, u
    untouched). ``system`` (solvers.LinearSystem) holds the forms, matrix and KSP;
    ``advance(dt)`` re-assembles the matrix into the same Mat (f''(φⁿ), m(φⁿ),
    κ(cⁿ), bⁿ change every step). The State's functions are captured: rebuild the
    step if the State is rebuilt (new mesh, checkpoint).

    Solver (cfg.solver.membrane): "direct" = MUMPS LU every step; "iterative" =
    GMRES preconditioned by a kept MUMPS LU, refactored when GMRES needs more than
    ``refactor_its`` iterations (ITERATIVE); "block" = FGMRES with the block
    preconditioner femvesicle.precond.MembranePC (BLOCK; inner solvers ``-membrane_block_H_...``,
    ``-membrane_block_mass_...``); "mg" = FGMRES with the monolithic multigrid
    femvesicle.precond.MembraneMG (MULTIGRID; levels ``-membrane_mg_levels_...``, the scalar
    hierarchy ``-membrane_hierarchy_...``). Options ``-membrane_...`` override the KSP of each.

    Boundary (cfg.physics.boundary): "walls_periodic" makes φ, ω, g periodic
    across the non-wall faces with dolfinx_mpc (``space``: the MPC on each
    W.sub(i)), and the b̃ⁿ projection periodic (``scalar_space``); "box_shear"
    keeps the plain no-flux assembly (their ``mpc`` is None).

    Time step: ``check_dt`` warns above DT_STABLE, the bound of the f' linearization
    (docs/membrane.md); far from equilibrium the explicit area tension τⁿ is the danger
    (``AreaFeedback``, run by the steppers).
    """

    prefix = "membrane_"

    def __init__(self, state, cfg, refactor_its: int = 10):
        if not math.isfinite(state.S0):
            raise ValueError("MembraneStep: State.S0 (the reference area) is not set; "
                             "femvesicle.initial.set_reference_area(state, cfg) sets it")
        self.state, self.cfg = state, cfg
        p, i = cfg.physics, cfg.interface
        mesh, eps = state.mesh, i.eps_phi
        self.W = fem.FunctionSpace(mesh, mixed_element(mesh, state.degree))  # V × V × V
        self.space = phase_space(self.W, cfg)
        self.scalar_space = phase_space(state.V, cfg)
        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.first_dt))  # Δt
        self.tau = fem.Constant(mesh, PETSc.ScalarType(0.0))  # τⁿ = M_s (S(φⁿ) − S₀)/S₀
        # b̃ⁿ as a function of V, so that ∇b̃ⁿ exists (it contains |∇cⁿ|²)
        self._b = Projector(self.scalar_space, lambda v: b_expression(state.c, state.omega_c, p, i.eps_c) * v,
                            "membrane_b_")
        self._S = fem.form(E.zeta(state.phi, eps) * ufl.dx(domain=mesh))
        a, L = membrane_form(self.W, state.phi, state.c, state.u, self._b.out, self.tau, self.dt, p, eps,
                             qdeg=quadrature_degree(state.degree), inflow=not is_periodic(cfg))
        mode = cfg.solver.membrane
        iterative = mode == "iterative"
        self.system = LinearSystem(
            fem.form(a), fem.form(L), self.space, self.prefix,
            {"iterative": ITERATIVE, "block": BLOCK, "mg": MULTIGRID}.get(mode, DIRECT),
            fields=(state.phi, state.omega, state.g), guess="fields" if mode != "direct" else None,
            lag={"max_age": 10**9, "max_its": refactor_its} if iterative else None)
        self.pc = None
        if mode == "block":
            from femvesicle.precond import MembranePC, attach, symbol_coefficients

            z = E.zeta(state.phi, eps)
            self._zb, self._z = fem.form(z * (self._b.out + self.tau) * ufl.dx), fem.form(z * ufl.dx)
            self.pc = MembranePC(self.space, field_index_sets(self.W), state.phi, ufl.TrialFunctions(self.W)[0],
                                 ufl.TestFunctions(self.W)[0],
                                 lambda: symbol_coefficients(float(self.dt.value), p, eps, self._mean_tension()),
                                 self.prefix + "block_", qdeg=quadrature_degree(state.degree))
            attach(self.system.ksp, self.pc)
        self.mg = None
        if mode == "mg":
            self.mg = MembraneMG(self.space, ufl.TrialFunctions(self.W)[0], ufl.TestFunctions(self.W)[0],
                                 self.prefix + "hierarchy_")
            self.mg.configure(self.system.ksp)
            self.system.after_reset = lambda: self.mg.configure(self.system.ksp)  # reset frees PCMG's levels
        self.check_dt(cfg.time.first_dt)

    def _mean_tension(self) -> float:
        """b̄ = ∫ζ(φⁿ)(b̃ⁿ + τⁿ)/∫ζ(φⁿ), the tension of the block preconditioner's symbol."""
        comm = self.state.comm
        return (comm.allreduce(fem.assemble_scalar(self._zb), op=MPI.SUM)
                / comm.allreduce(fem.assemble_scalar(self._z), op=MPI.SUM))

    def area(self) -> float:
        """S(φ) = ∫ζ_φ of the State's φ."""
        return self.state.comm.allreduce(fem.assemble_scalar(self._S), op=MPI.SUM)

    def check_dt(self, dt: float) -> None:
        """Warn when Δt exceeds the measured stability bound DT_STABLE (docs/membrane.md)."""
        limit = DT_STABLE[self.state.dim]
        if dt > limit:
            log.warning("membrane: dt = %g exceeds %g, the largest time step measured stable for "
                        "the membrane step (%dD, default physics): the f' linearization about phi^n "
                        "raises the energy from dt ~ 15 on (docs/membrane.md)", dt, limit, self.state.dim)

    def advance(self, dt: float) -> Record:
        """One step n → n+1 of length dt: solve, check, write φ, ω, g into the State.

        Raises SolverError (State untouched) if the solve fails or is not finite."""
        t0 = time.perf_counter()
        if dt != float(self.dt.value):
            self.check_dt(dt)
        self.dt.value = dt
        self.tau.value = E.area_tension(self.area(), self.state.S0, self.cfg.physics.M_s)
        self._b()
        self.system.assemble_matrix()
        self.system.assemble_rhs()
        rec = self.system.solve("membrane step")
        self.system.store()
        rec.seconds = time.perf_counter() - t0
        return rec

    def destroy(self) -> None:
        self.system.destroy()  # the block PC's context is freed with its KSP
        self._b.destroy()
        if self.mg is not None:
            self.mg.destroy()


def relax(state, cfg, n_steps: int, dt: float | None = None, callback=None,
          step: MembraneStep | None = None) -> list[dict[str, float]]:
    """No-flow relaxation: ``n_steps`` membrane steps with c, ω_c and u held fixed.

    Advances state.t and state.step. Returns the energies (MembraneEnergy) at
    the start and after every step (n_steps + 1 dicts). ``callback(state,
    energies)`` runs after every step; raise from it to stop.
    """
    dt = cfg.time.first_dt if dt is None else dt
    step = step or MembraneStep(state, cfg)
    energy = MembraneEnergy(state, cfg, space=step.scalar_space)
    feedback = AreaFeedback(cfg)
    out = [energy()]
    for _ in range(n_steps):
        step.advance(dt)
        state.t += dt
        state.step += 1
        out.append(energy())
        feedback.check(state, out[-2]["S"], out[-1]["S"], dt)
        if callback is not None:
            callback(state, out[-1])
    return out
