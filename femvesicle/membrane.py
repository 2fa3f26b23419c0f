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

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
from femvesicle.boundary import Box, ConstrainedSpace, periodic_mpc
from femvesicle.forms import energy as E
from femvesicle.forms.membrane import (area_tension, b_expression, membrane_form, mixed_element,
                                       quadrature_degree)
from femvesicle.solvers import DIRECT, SolverError, make_ksp, solve

log = logging.getLogger("femvesicle")

#: cfg.solver.membrane = "iterative": GMRES preconditioned by a MUMPS LU of an
#: earlier step's matrix. The matrix changes only through f''(φⁿ), m(φⁿ), κ(cⁿ)
#: and bⁿ, i.e. slowly, so one factorization serves many steps; it is redone
#: when GMRES needs more than ``refactor_its`` iterations (or fails).
ITERATIVE = {
    "ksp_type": "gmres",
    "ksp_gmres_restart": 60,
    "ksp_max_it": 60,
    "ksp_rtol": 1e-10,
    "ksp_atol": 1e-14,
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
    "mat_mumps_icntl_24": 1,
}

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


class _Projector:
    """L² projection onto V (the State's P1 or P2 space) of ``rhs(v)`` (∫ out·v = ∫ rhs(v)), matrix and KSP built once.

    ``space``: a periodic ConstrainedSpace on V (walls_periodic), or None (plain dolfinx)."""

    def __init__(self, V, rhs, prefix: str, space: ConstrainedSpace | None = None):
        u, v = ufl.TrialFunction(V), ufl.TestFunction(V)
        dx = ufl.dx(domain=V.mesh)
        self.space = space
        a = fem.form(u * v * dx)
        self.L = fem.form(rhs(v) * dx)
        if space is None:
            self.M = fem.petsc.assemble_matrix(a)
            self.M.assemble()
            self.rhs = fem.petsc.create_vector(self.L)
            self.x = None
        else:
            self.M = space.matrix(a)
            self.rhs, self.x = space.new_vector(), space.new_vector()
        self.ksp = make_ksp(V.mesh.comm, prefix, {"ksp_type": "cg", "pc_type": "jacobi",
                                                  "ksp_rtol": 1e-12, "ksp_atol": 1e-14}, self.M)
        self.out = fem.Function(V)

    def __call__(self) -> fem.Function:
        if self.space is not None:
            self.space.rhs(self.L, self.rhs)
            solve(self.ksp, self.rhs, self.x, "L2 projection")
            self.space.finish(self.x)
            self.space.copy(self.x, self.out)
            return self.out
        with self.rhs.localForm() as loc:
            loc.set(0.0)
        fem.petsc.assemble_vector(self.rhs, self.L)
        self.rhs.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
        solve(self.ksp, self.rhs, self.out.vector, "L2 projection")
        self.out.x.scatter_forward()
        return self.out

    def destroy(self):
        for obj in (self.ksp, self.M, self.rhs, self.x):
            if obj is not None:
                obj.destroy()


def _sub_to_V(W, V) -> list[np.ndarray]:
    """For each sub-space of W, the W-dof index of every (owned and ghost) V dof."""
    n = V.dofmap.index_map.size_local + V.dofmap.index_map.num_ghosts
    maps = []
    for i in range(W.num_sub_spaces):
        m = np.empty(n, dtype=np.int64)
        m[V.dofmap.list.array] = W.sub(i).dofmap.list.array
        maps.append(m)
    return maps


class MembraneEnergy:
    """Free energy without flow, term by term from forms.energy (no kinetic part):

        F = (1/Ca)∫κ(c)ω²/(2ε) + Cs∫σ(c)ζ_φ + Cn∫ζ_cζ_φ + (M_s/2)(S − S₀)²/S₀

    ω is recomputed from φ as the L² projection of η(f'(φ)/ε − εΔφ) (not the
    linearized ωⁿ⁺¹ the step returns), so F is a function of (φ, c) alone.
    Also returned: ``bending_sharp`` = ∫κω²/(2εη) (the Helfrich ∫κH²/2 dS),
    S = ∫ζ_φ, ``volume`` = ∫(1 + φ)/2 and ``phi_integral`` = ∫φ.
    With walls_periodic the projection of ω is periodic (its by-parts boundary
    term cancels across the periodic faces); ``space`` shares a periodic
    ConstrainedSpace on state.V (e.g. ``MembraneStep.scalar_space``).
    """

    def __init__(self, state, cfg, space: ConstrainedSpace | None = None):
        self.state, self.cfg = state, cfg
        p, i = cfg.physics, cfg.interface
        eps, dx = i.eps_phi, ufl.dx(domain=state.mesh)
        phi, c = state.phi, state.c
        if space is None and is_periodic(cfg):
            space = periodic_space(state.V)
        self._omega = _Projector(state.V, lambda v: E.omega_rhs(phi, v, eps), "membrane_omega_", space)
        om = self._omega.out
        self._forms = {
            "bending": fem.form(E.bending_energy(om, c, p, eps) * dx),
            "bending_sharp": fem.form(E.bending_energy_sharp(om, c, p, eps) * dx),
            "surface": fem.form(E.surface_energy(phi, c, p, eps) * dx),
            "line": fem.form(E.line_energy(phi, c, p, eps, i.eps_c) * dx),
            "S": fem.form(E.zeta(phi, eps) * dx),
            "volume": fem.form((1 + phi) / 2 * dx),
            "phi_integral": fem.form(phi * dx),
        }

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


class MembraneStep:
    """Step 1: (φ, ω, g)ⁿ⁺¹ from one linear solve (forms.membrane, MODEL.md Step 1).

        (φⁿ⁺¹ − φⁿ)/Δt + ∇·(φⁿuⁿ) = (1/Pe) ∇·(m(φⁿ)∇gⁿ⁺¹)
        gⁿ⁺¹ = bⁿωⁿ⁺¹ + (1/Ca)[κ(cⁿ)η f''(φⁿ)ωⁿ⁺¹/ε² − ηΔ(κ(cⁿ)ωⁿ⁺¹)] − ηε∇bⁿ·∇φⁿ
        ωⁿ⁺¹ = η[(f'(φⁿ) + f''(φⁿ)(φⁿ⁺¹ − φⁿ))/ε − εΔφⁿ⁺¹]
        bⁿ = −ω_cⁿcⁿ + Cn ζ_c(cⁿ) + M_s(S(φⁿ) − S₀)/S₀ + Cs σ(cⁿ)

    Reads φⁿ, cⁿ, ω_cⁿ, uⁿ from the State, writes φ, ω, g back (c, ω_c, u
    untouched). Forms compile once here; ``advance(dt)`` re-assembles the
    matrix into the same Mat (f''(φⁿ), m(φⁿ), κ(cⁿ), bⁿ change every step).
    The State's functions are captured: rebuild the step if the State is
    rebuilt (new mesh, checkpoint).

    Solver (cfg.solver.membrane): "direct" = MUMPS LU every step
    (solvers.DIRECT); "iterative" = GMRES preconditioned by a MUMPS LU that
    is kept over steps and refactored when GMRES needs more than
    ``refactor_its`` iterations (ITERATIVE). Options ``-membrane_...``
    override either.

    Boundary (cfg.physics.boundary): "walls_periodic" makes φ, ω, g periodic
    across the non-wall faces with dolfinx_mpc (``space``: the MPC on each
    W.sub(i); the matrix has identity rows at the slaves, the solution is
    back-substituted and its owned values copied into the ordinary work
    function ``w``), and the b̃ⁿ projection periodic (``scalar_space``);
    "box_shear" keeps the plain no-flux assembly (``space`` is None).

    Time step (docs/membrane.md). For the defaults (Ca = 36, Cs = 27,
    M_s = 2000, Pe = 1000, ε = 0.05), from the equilibrium profile, F
    decreased at every step for Δt ≤ 10 in 2D (h/ε = 0.25 … 0.8); the first
    step raised F from Δt ≈ 15–20 on, with or without the area penalty: the
    bound comes from linearizing f' about φⁿ. ``check_dt`` warns above
    DT_STABLE. The explicit area tension τⁿ = M_s(S(φⁿ) − S₀)/S₀ is the
    danger far from equilibrium: as a lagged feedback it is stable for a
    gain G = M_s (∂S/∂τ)/S₀ < 2 (measured G ≤ 0.14 at Δt ≤ 10 near
    equilibrium), but from the paper's twice-wide profile S falls 10 % in
    one step at Δt = 10⁻², τ jumps to −8 Cs and the run explodes (it runs at
    10⁻³). ``advance`` warns when one step changes τ by more than 2 Cs·min σ
    or when the change of τ oscillates and grows (``_check_area_feedback``).
    """

    prefix = "membrane_"

    def __init__(self, state, cfg, refactor_its: int = 10):
        self.state, self.cfg = state, cfg
        p, i = cfg.physics, cfg.interface
        mesh, comm = state.mesh, state.comm
        eps = i.eps_phi
        self.W = fem.FunctionSpace(mesh, mixed_element(mesh, state.degree))  # V × V × V
        self.w = fem.Function(self.W)  # work solution: copied to the State only when finite
        self._maps = _sub_to_V(self.W, state.V)
        self.periodic = is_periodic(cfg)
        #: walls_periodic: the MPCs on W (φ, ω, g) and on V (projections); None for box_shear
        self.space = periodic_space(self.W) if self.periodic else None
        self.scalar_space = periodic_space(state.V) if self.periodic else None
        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.dt))  # Δt
        self.tau = fem.Constant(mesh, PETSc.ScalarType(0.0))  # τⁿ = M_s (S(φⁿ) − S₀)/S₀
        # b̃ⁿ as a function of V, so that ∇b̃ⁿ exists (it contains |∇cⁿ|²)
        self._b = _Projector(state.V, lambda v: b_expression(state.c, state.omega_c, p, i.eps_c) * v,
                             "membrane_b_", self.scalar_space)
        self._S = fem.form(E.zeta(state.phi, eps) * ufl.dx(domain=mesh))
        a, L = membrane_form(self.W, state.phi, state.c, state.u, self._b.out, self.tau, self.dt, p, eps,
                             qdeg=quadrature_degree(state.degree),
                             inflow=not self.periodic)
        self._a, self._L = fem.form(a), fem.form(L)
        # plain dolfinx assembly for box_shear, MPC-reduced for walls_periodic
        self._assembler = self.space if self.space is not None else ConstrainedSpace(self.W)
        self.A, self.rhs, self._x = self._assembler.system(self._a, self._L, self.w)
        if math.isnan(state.S0):
            state.S0 = self.area()

        self.iterative = cfg.solver.membrane == "iterative"
        self.refactor_its = refactor_its
        self._refactor = True  # iterative: factor on the first solve
        self.ksp = make_ksp(comm, self.prefix, ITERATIVE if self.iterative else DIRECT, self.A)
        if self.iterative:
            self.ksp.setInitialGuessNonzero(True)  # the last step's solution is close
        self.last_its = 0
        self.n_factorizations = 0
        self._d_tau = 0.0  # last step's change of τ (area-feedback check)
        self._warned_at = -(10**9)
        self.check_dt(cfg.time.dt)

    # ------------------------------------------------------------ helpers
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

    def _check_area_feedback(self, S_old: float, S_new: float) -> None:
        """Warn when the explicit area tension τ = M_s(S − S₀)/S₀ misbehaves (class docstring).

        The lag makes τ a forward-Euler feedback τⁿ⁺¹ − τ* ≈ (1 − G)(τⁿ − τ*)
        with gain G = M_s (∂S/∂τ)/S₀: it is unstable for G > 2, which shows as
        a change Δτ that flips sign and grows from one step to the next. A
        single change larger than twice the surface tension Cs·min σ flips
        the sign of the total tension bⁿ and is flagged at once."""
        p, s = self.cfg.physics, self.state
        d_tau = area_tension(S_new, s.S0, p.M_s) - float(self.tau.value)
        d_prev, self._d_tau = self._d_tau, d_tau
        scale = p.Cs * min(1.0, p.sigma_S)
        # without surface tension (Cs = 0) no sign flip of b^n to guard; an oscillation
        # counts from a change of 1e-6 in S/S0
        floor = 1e-3 * scale if scale > 0 else 1e-6 * p.M_s
        growing = d_tau * d_prev < 0 and abs(d_tau) > abs(d_prev) > floor
        flips = scale > 0 and abs(d_tau) > 2 * scale
        if (flips or growing) and s.step - self._warned_at > 100:
            self._warned_at = s.step  # at most one warning per 100 steps
            log.warning("membrane: the explicit area tension tau = M_s (S - S0)/S0 changed by %.3g in one "
                        "step (%s; S/S0 - 1 = %.3g, surface tension Cs min(sigma) = %.3g): the explicit "
                        "area penalty is unstable at dt = %g here; reduce time.dt or start from the "
                        "equilibrium profile (docs/membrane.md)", d_tau,
                        "oscillating and growing" if growing else "more than twice the surface tension",
                        S_new / s.S0 - 1, scale, float(self.dt.value))

    def _assemble(self) -> None:
        self._assembler.matrix(self._a, A=self.A)
        self._assembler.rhs(self._L, self.rhs)

    def _solve(self) -> None:
        if not self.iterative:
            solve(self.ksp, self.rhs, self._x, "membrane step")
            self.n_factorizations += 1
            return
        # Reuse the last factorization; refactor when it has gone stale.
        for attempt in (0, 1):
            refactor = self._refactor or attempt == 1
            self.ksp.getPC().setReusePreconditioner(not refactor)
            if attempt == 1:
                self._load_state_into_w()  # a failed GMRES leaves garbage as initial guess
            try:
                its = solve(self.ksp, self.rhs, self._x, "membrane step")
            except SolverError:
                if refactor:
                    raise
                log.info("membrane: GMRES failed with a stale factorization; refactoring")
                continue
            self.n_factorizations += refactor
            self._refactor = its > self.refactor_its
            self.last_its = its
            return

    def _load_state_into_w(self) -> None:
        s = self.state
        for m, f in zip(self._maps, (s.phi, s.omega, s.g)):
            self.w.x.array[m] = f.x.array
        if self.space is not None:  # the initial guess lives in the MPC-layout vector
            n = self.W.dofmap.index_map.size_local
            with self._x.localForm() as loc:
                loc.array[:n] = self.w.x.array[:n]
            self._x.ghostUpdate(addv=PETSc.InsertMode.INSERT, mode=PETSc.ScatterMode.FORWARD)

    # ------------------------------------------------------------ the step
    def advance(self, dt: float) -> None:
        """One step n → n+1 of length dt: solve, check, write φ, ω, g into the State.

        Raises SolverError (State untouched) if the solve fails or is not finite."""
        s = self.state
        if dt != float(self.dt.value):
            self.check_dt(dt)
        self.dt.value = dt
        S_old = self.area()
        self.tau.value = area_tension(S_old, s.S0, self.cfg.physics.M_s)
        self._b()
        self._assemble()
        if self.iterative:
            self._load_state_into_w()
        self._solve()
        if self.space is not None:  # slaves from their masters, owned values into w
            self.space.finish(self._x)
            self.space.copy(self._x, self.w)
        self.w.x.scatter_forward()
        finite = bool(np.isfinite(self.w.x.array).all())
        if not s.comm.allreduce(finite, op=MPI.LAND):
            raise SolverError(f"membrane step: non-finite (φ, ω, g) at t = {s.t:g}, dt = {dt:g}; "
                              "State left at the previous step")
        for m, f in zip(self._maps, (s.phi, s.omega, s.g)):
            f.x.array[:] = self.w.x.array[m]
        self._check_area_feedback(S_old, self.area())

    def destroy(self) -> None:
        for obj in (self.ksp, self.A, self.rhs):
            obj.destroy()
        if self.space is not None:
            self._x.destroy()
        self._b.destroy()


def relax(state, cfg, n_steps: int, dt: float | None = None, callback=None,
          step: MembraneStep | None = None) -> list[dict[str, float]]:
    """No-flow relaxation: ``n_steps`` membrane steps with c, ω_c and u held fixed.

    Advances state.t and state.step. Returns the energies (MembraneEnergy) at
    the start and after every step (n_steps + 1 dicts). ``callback(state,
    energies)`` runs after every step; raise from it to stop.
    """
    dt = cfg.time.dt if dt is None else dt
    step = step or MembraneStep(state, cfg)
    energy = MembraneEnergy(state, cfg, space=step.scalar_space)
    out = [energy()]
    for _ in range(n_steps):
        step.advance(dt)
        state.t += dt
        state.step += 1
        out.append(energy())
        if callback is not None:
            callback(state, out[-1])
    return out
