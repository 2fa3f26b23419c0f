"""``solver.coupling = "implicit"``: the membrane, the flow and the composition in one
system per step (forms.coupled).

    (u, p, φ, ω, g, λ, c, ω_c, b̃)ⁿ⁺¹   backward Euler, Newton with the exact Jacobian
                                    (``ufl.derivative``), ≤ solver.newton_max iterations
                                    until max(|δφ|, |(1 − φ²)² δc|) ≤ solver.newton_tol, or the
                                    error estimated from the contraction is
                                    (``newton_error``)

Every mode ends by shifting c by the constant that restores ∫ζ(φ)c exactly
(``_conserve``), so the conservation does not depend on the stop tolerance.

The first step of a run may take 3 × newton_max iterations: it starts from the
analytic profile, not from a solution of the scheme, and the area multiplier swings
there (ε = 0.05, h = ε/2: τ_S 0 → −276 → −208 → … → −133.5, 16 iterations at
Δt = 10⁻⁵, linear convergence until the last three); later steps take 3–5.

The coupling terms cancel in the discrete energy law of the converged step
(forms/coupled.py, docs/coupled.md), so Δt is set by accuracy (``time.dt =
"auto"``, femvesicle.timestep), not by the explicit capillary and bending limits of
the split scheme. A Newton iteration that does not converge raises SolverError:
with ``time.dt = "auto"`` the step is then retried with a smaller Δt.

Why Newton with the exact Jacobian. A single step linearized the way the split
scheme's Step 1 is (f'' frozen in the bending term, the coupling geometry at φⁿ)
breaks the translation and rotation invariance of the linearized operator: at
Ca = 0.01, where the area-holding tension is strongly negative (τ_S ≈ −400), a
translating mode then grew by 5.9× per step at Δt = 0.01 (power iteration on the
step map; 1.6× at 3·10⁻³, 0.995 at 10⁻³). With the exact Jacobian the same runs
decay (docs/coupled.md, "Why the exact Jacobian").

Area. With ``solver.area = "multiplier"`` (default) a global tension τ_S is an
unknown with the constraint S(φⁿ⁺¹) = S₀. In each Newton iteration it is a Schur
step on one number: J x₀ = −F and J x₁ = −∂F/∂τ (two solves, one matrix), δτ from
the linearized constraint S(φᵏ) + ∫ω_S(φᵏ)(δφ₀ + δτ δφ₁) = S₀ (ω_S = δS/δφ),
δw = x₀ + δτ x₁; at convergence S(φⁿ⁺¹) = S₀ to round-off. The explicit penalty
M_s stays in the tension as in Step 1 (and in E_area). ``"penalty"``: the penalty
alone.

Constants. p̂ and λ̂ are fixed at one dof each, near a box corner, far from the
membrane (``pin``): p is then shifted to zero mean; λ's level is a uniform
tension, held by the pin, the global part of the area being τ_S's.

Solver (``solver.coupled``):

- "anderson" (default): a chord iteration wᵏ⁺¹ = wᵏ − P⁻¹F(wᵏ) with P the MUMPS LU of
  the Jacobian at an earlier iterate (kept over iterations and steps: one
  triangular solve and one residual assembly per iteration, no Jacobian assembly),
  accelerated by Anderson mixing over the last ``ANDERSON_DEPTH`` iterates (Walker &
  Ni, SINUM 49, 2011). The Jacobian is re-assembled and refactored at the best
  iterate when, after ``ANDERSON_REFRESH`` iterations on one LU, the last four have
  not halved the update, after ``ANDERSON_REFRESH_MAX`` in any case, when the
  iteration diverges, or when Δt is more than
  ``ANDERSON_DT_FACTOR`` from the Δt of the kept Jacobian. The residual is the exact
  F, so the converged step is Newton's (same scheme, same energy law); it stops when
  the chord update max(|δφ|, |(1 − φ²)² δc|) ≤ ``ANDERSON_TOL`` × solver.newton_tol
  (``_change_measure``). After a divergence it goes on by Newton (a Jacobian at every
  iterate, at most solver.newton_max of them) for the rest of the step. Measured (2D, ε = 0.05, h = ε/2, Δt = 0.008 from
  t = 0.2, one process): 2.9 s a step against 13.9 s for "iterative" (docs/implicit.md,
  "Anderson").
- "iterative" = Newton, GMRES preconditioned by a MUMPS LU of an earlier Jacobian,
  kept over iterations and steps and refactored when GMRES needs more than
  ``refactor_its`` (8) iterations;
- "direct" = Newton, MUMPS every iteration.
- "mg" = Newton, FGMRES (rtol 10⁻¹⁰) with the monolithic multigrid femvesicle.precond.CoupledMG
  on the whole system (options ``-coupled_mg_levels_...``, the
  scalar hierarchy ``-coupled_hierarchy_...``), kept over iterations and steps until FGMRES needs
  ``MG_GROWTH`` × the iterations of its first solve. Bounded memory and iterations on 3D meshes at Ca = 36 (Ca = 0.1
  measured in 2D only), but thousands of Poisson units a step, and no convergence at Ca = 0.01 (docs/implicit.md, "The
  whole coupled system by multigrid").

Every mode starts from the linear predictor wⁿ + Δt (wⁿ − wⁿ⁻¹)/(tⁿ − tⁿ⁻¹) (the
two latest step start times this stepper saw; none on its first step or after a
re-mesh), not from wⁿ: at Δt = 0.008 on the mesh above the first update falls from
5.5·10⁻² to 5·10⁻³ (Newton: 3 iterations → 2).

Options prefix ``coupled_``; the fieldsplit names are forms.coupled.FIELDS
(index sets per field). Why 8: with c, ω_c, b̃ in the system the LU has 72 % more
entries (shear_2d: 11.0·10⁶ against 6.4·10⁶), so each GMRES iteration costs more; at
Δt = 0.01 on shear_2d (h = 0.1) a step took 1.14 s with 8, 1.56 s with 15, 2.36 s with
30, 1.30 s with 4; at h = 0.05, 3.91 s with 8 and 3.95 s with 15.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle.boundary import Box, ConstrainedSpace, _wall_dofs, periodic_mpc, shear_profile, wall_tags
from femvesicle.fluid import default_gamma
from femvesicle.forms import coupled as forms
from femvesicle.forms import energy as E
from femvesicle.forms.composition import quadrature_degrees
from femvesicle.forms.membrane import b_expression, quadrature_degree
from femvesicle.membrane import is_periodic, phase_space
from femvesicle.precond import COUPLED_MG, COUPLED_MG_P1, CoupledMG
from femvesicle.solvers import (DIRECT, LinearSystem, Projector, Record, SolverError, StepInterrupted,
                                check_interrupt, lagged_lu)

log = logging.getLogger("femvesicle")

ITERATIVE = lagged_lu(rtol=1e-10, atol=1e-14)
#: solver.coupled = "mg": FGMRES with CoupledMG to the tolerance of "iterative"
MULTIGRID = {**COUPLED_MG, "ksp_rtol": 1e-10, "ksp_atol": 1e-14}
MULTIGRID_P1 = {**COUPLED_MG_P1, "ksp_rtol": 1e-10, "ksp_atol": 1e-14}
#: solver.coupled = "mg": the multigrid (its Galerkin products and ILU factorizations) is kept over
#: Newton iterations and steps until FGMRES needs more than this × the iterations of its first solve
MG_GROWTH = 1.5
#: solver.coupled = "anderson": iterations (one LU application each) per solver.newton_max
ANDERSON_PER_NEWTON = 4
#: the mixing depth: differences of the last iterates kept
ANDERSON_DEPTH = 5
#: refactor when, after at least this many iterations on one LU, the last four did
#: not halve the update (a contraction above 0.84 an iteration: four more cost less
#: than the 0.7 s assembly and 3.4 s factorization of the mesh in the module docstring)
ANDERSON_REFRESH = 8
#: ... or after this many on one LU in any case
ANDERSON_REFRESH_MAX = 24
#: ... or when the update grows past this multiple of the smallest since the refactorization
ANDERSON_DIVERGED = 10.0
#: ... or when Δt / Δt of the kept Jacobian leaves [1/F, F]
ANDERSON_DT_FACTOR = 2.0
#: the Anderson iteration stops when its update (``_change_measure``) is below this ×
#: solver.newton_tol. It was 0.1 while ∫ζ(φ)c depended on it (a chord update conserves it
#: only up to (J − P)δ: 1.1·10⁻⁸ relative lost in six quiescent steps at 1); ``_conserve``
#: now restores ∫ζ(φ)c after the iteration, so the tolerance is newton_tol's own: 99
#: iterations instead of 134 over 12 steps (2D, ε = 0.05, h = ε/2), φ within 8·10⁻⁷.
ANDERSON_TOL = 1.0
#: a Newton update larger than this (``_change_measure``: |δφ| or |(1 − φ²)²δc|, fields of range
#: 2) ends the step as diverged. Why: continuing assembles Jacobians at meaningless iterates,
#: whose MUMPS factorizations then fail for want of workspace (INFOG(1) = −9) after minutes;
#: measured on V2 d₂ = 0.25, ε = 0.05 at t = 5.54 (docs/implicit.md), and in 3D from the profile
#: at Δt = 0.02 (updates 0.2, 1.0, 4.3, 28, 4.9·10³ before MUMPS stopped).
DIVERGED_UPDATE = 1.0
#: the first step of a run (from the initial state) may take this many times solver.newton_max
INITIAL_LAYER_NEWTON = 3
PREFIX = "coupled_"


def newton_error(change: float, previous: float) -> float:
    """The error left in the iterate after a Newton update of size ``change`` (the one
    before: ``previous``), estimated from the contraction Θ = change/previous as
    Θ/(1 − Θ)·change (the tail of a geometric series: a bound for linear convergence,
    an overestimate for quadratic); inf without a contraction (Θ ≥ 1 or no previous).

    Why: the test max |δφ| ≤ newton_tol alone spends one more iteration (a matrix
    assembly and two solves) to find that the last update was already small. At
    ε = 0.05, h = ε/2, Ca = 36, Δt = 0.01 the changes are 5.3e-2, 8.5e-4, 1.7e-5,
    2.7e-9: after the third, Θ = 0.020 and the estimate 3.4e-7 ≤ 1e-6, so three
    iterations instead of four, for an error the fourth shows to be 2.7e-9."""
    if not np.isfinite(previous) or change >= previous:
        return np.inf
    theta = change / previous
    return theta / (1.0 - theta) * change


def pin(W, i: int, point) -> fem.DirichletBC:
    """A zero Dirichlet condition on sub-space i of W at its dof nearest to ``point``
    (the same dof on any number of ranks: nearest over all ranks, ties by coordinates)."""
    Vi, _ = W.sub(i).collapse()
    comm = W.mesh.comm
    dim = W.mesh.geometry.dim
    X = Vi.tabulate_dof_coordinates()[: Vi.dofmap.index_map.size_local, :dim]
    best = (np.inf, ())
    if len(X):
        k = int(np.argmin(np.linalg.norm(X - point, axis=1)))
        best = (float(np.linalg.norm(X[k] - point)), tuple(np.round(X[k], 12)))
    x0 = np.array(min(comm.allgather(best))[1])
    dofs = fem.locate_dofs_geometrical((W.sub(i), Vi),
                                       lambda x: np.all(np.abs(x[:dim].T - x0) < 1e-10, axis=1))
    zero = fem.Function(Vi)
    return fem.dirichletbc(zero, dofs, W.sub(i))


class ImplicitCoupled:
    """The coupled stepper with solver.coupling = "implicit" (module docstring).

    Reads and writes the State's u, p, φ, ω, g, λ, c, ω_c (p and λ in the paper's
    units, p = p̂/Re, λ = λ̂/Re); b̃'s first guess each step is the projection of b̃ⁿ."""

    W: fem.FunctionSpace  # P2ᵈ × P1 × Pk⁷ (u, p̂, φ, ω, g, λ̂, c, ω_c, b̃)
    w: fem.Function  # the Newton iterate
    system: LinearSystem  # J δw = −F (forms.coupled), prefix coupled_
    tau_S: float  # the area multiplier (0 with solver.area = "penalty")

    def __init__(self, state, cfg, refactor_its: int = 8):
        if not np.isfinite(state.S0):
            raise ValueError("ImplicitCoupled: State.S0 (the reference area) is not set")
        self.state, self.cfg = state, cfg
        p, i = cfg.physics, cfg.interface
        mesh, dim = state.mesh, state.dim
        self.W = W = fem.FunctionSpace(mesh, forms.mixed_element(mesh, state.degree, state.velocity_degree))
        box = Box.of(mesh)
        V0, _ = W.sub(0).collapse()
        self.u_wall = fem.Function(V0, name="u_wall")
        self.u_wall.interpolate(shear_profile(default_gamma(cfg), dim))
        walls = _wall_dofs((W.sub(0), V0), box, state.facet_tags, wall_tags(p.boundary, dim), mesh=mesh)
        corner = box.lo + 0.05 * (box.hi - box.lo)  # far from the vesicle, inside the box
        # Newton increments: zero on the walls and at the pinned p̂, λ̂ dofs (the iterate keeps them)
        self._zero_u = fem.Function(V0)
        bcs = [fem.dirichletbc(self._zero_u, walls, W.sub(0)), pin(W, 1, corner), pin(W, 5, corner)]
        self._wall_bc = fem.dirichletbc(self.u_wall, walls, W.sub(0))
        mpc = None
        if is_periodic(cfg):
            subs = [W.sub(0).sub(j) for j in range(dim)] + [W.sub(k) for k in range(1, len(forms.FIELDS))]
            mpc = periodic_mpc(W, box, bcs, subspaces=subs)
        self.space = ConstrainedSpace(W, mpc)

        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.first_dt))
        self.tau = fem.Constant(mesh, PETSc.ScalarType(0.0))  # the penalty's tension + τ_S
        self.delta = fem.Constant(mesh, PETSc.ScalarType(i.delta_zeta))
        # b̃ⁿ projected: the first guess of b̃ (a function of the State, so a resumed run starts alike)
        self._b = Projector(phase_space(state.V, cfg), lambda v: b_expression(state.c, state.omega_c, p, i.eps_c) * v,
                            "coupled_b_")
        self.p_hat = fem.Function(state.Vp, name="p_hat")
        self.lam_hat = fem.Function(state.V, name="lam_hat")
        self.p_hat.x.array[:] = p.Re * state.p.x.array
        self.lam_hat.x.array[:] = p.Re * state.lam.x.array
        self.w = fem.Function(W, name="coupled_iterate")
        F = forms.coupled_residual(W, self.w, state, self.tau, self.dt, p, i.eps_phi, i.eps_c, self.delta,
                                   qdeg=quadrature_degree(state.degree) or 2 * state.degree + 4,
                                   u_inflow=None if mpc is not None else self.u_wall, degree=state.degree,
                                   c_well=i.c_well)
        J = ufl.derivative(F, self.w, ufl.TrialFunction(W))
        self.mode = cfg.solver.coupled
        iterative = self.mode == "iterative"
        mg_defaults = MULTIGRID_P1 if state.velocity_degree == 1 else MULTIGRID
        defaults = {"iterative": ITERATIVE, "mg": mg_defaults}.get(self.mode, DIRECT)
        self.system = LinearSystem(
            fem.form(J), fem.form(-F), self.space, PREFIX, defaults, bcs=bcs,
            fields=(state.u, self.p_hat, state.phi, state.omega, state.g, self.lam_hat, state.c, state.omega_c,
                    self._b.out),
            splits=forms.FIELDS,
            lag=({"max_age": 10**9, "max_its": refactor_its} if iterative else
                 {"max_age": 10**9, "growth": MG_GROWTH} if self.mode == "mg" else None))
        self.mg = None
        if self.mode == "mg":
            self.mg = CoupledMG(self.space, forms.FIELDS.index("p"), PREFIX + "hierarchy_")
            self.mg.configure(self.system.ksp)
            self.system.after_reset = lambda: self.mg.configure(self.system.ksp)
        self.newton_max, self.newton_tol = cfg.solver.newton_max, cfg.solver.newton_tol
        #: iterations a step (after the first) may take before it is a solver failure
        if self.newton_max == 1 and self.mode == "anderson":
            self.mode = "direct"  # one linearized step is a Newton step (a chord step would be P's, not J's)
        self.iteration_limit = self.newton_max * (ANDERSON_PER_NEWTON if self.mode == "anderson" else 1)
        self.newton_its = 0
        self.refreshes = 0  # Jacobian assemblies with solver.coupled = "anderson"
        self.steps_done = self.iterations_done = 0  # successful advance() calls, their iterations
        self._jac_dt = None  # Δt of the Jacobian whose LU is kept (anderson); None: refactor
        self._starts = []  # (t, iterate at the start) of the two latest step start times: the predictor
        # the predictor's earlier start as Functions of the State's spaces (checkpoints)
        self._pred = [fem.Function(f.function_space, name=f"predictor_{n}")
                      for f, n in zip(self.system.fields, forms.FIELDS)]
        self.multiplier = cfg.solver.area == "multiplier"
        self._c_clip = E.log_clip(p.c_log_theta) if p.c_potential == "log" else None
        self.tau_S = 0.0
        phi_w = ufl.split(self.w)[forms.FIELDS.index("phi")]
        self._S_w = fem.form(E.zeta(phi_w, i.eps_phi) * ufl.dx(domain=mesh))
        if self.multiplier:
            self._e_form = fem.form(forms.area_column(W, self.w))
            self._e = self.space.new_vector()
            self._b0 = self.space.new_vector()
            self._x1 = fem.Function(W)
            dw = ufl.split(self.system.w)[forms.FIELDS.index("phi")]
            dx1 = ufl.split(self._x1)[forms.FIELDS.index("phi")]
            self._ell_0 = fem.form(forms.area_functional(dw, phi_w, i.eps_phi, mesh))
            self._ell_1 = fem.form(forms.area_functional(dx1, phi_w, i.eps_phi, mesh))
        self._S = fem.form(E.zeta(state.phi, i.eps_phi) * ufl.dx(domain=mesh))
        # ∫ζ(φ)c at the iterate and at the State, and ∫ζ(φ) at the iterate, with the c row's
        # quadrature (exact for P1/P2): the conservation correction of advance()
        dx_t = ufl.dx(domain=mesh, metadata={"quadrature_degree": quadrature_degrees(state.degree)[0]})
        c_w = ufl.split(self.w)[forms.FIELDS.index("c")]
        self._zc_w = fem.form(E.zeta(phi_w, i.eps_phi) * c_w * dx_t)
        self._zc_n = fem.form(E.zeta(state.phi, i.eps_phi) * state.c * dx_t)
        self._z_w = fem.form(E.zeta(phi_w, i.eps_phi) * dx_t)
        self._p_integral = fem.form(self.p_hat * ufl.dx(domain=mesh))
        self._volume = mesh.comm.allreduce(fem.assemble_scalar(fem.form(1.0 * ufl.dx(domain=mesh))), op=MPI.SUM)
        n = W.dofmap.index_map.size_global
        log.info("coupling: implicit, (u, p, phi, omega, g, lambda, c, omega_c, b) in one system of %d dofs (%s, up to %d Newton "
                 "iterations), area %s", n, cfg.solver.coupled, self.newton_max, cfg.solver.area)

    def _sum(self, form) -> float:
        return self.state.comm.allreduce(fem.assemble_scalar(form), op=MPI.SUM)

    def area(self) -> float:
        return self._sum(self._S)

    def _start(self, dt: float) -> None:
        """Δt, the projection b̃ of the State, and the iterate w at the State (u on the walls:
        the wall velocity): what every step starts from."""
        self.dt.value = dt
        self._b()
        self.system.gather(self.w)
        fem.set_bc(self.w.vector, [self._wall_bc])
        self.w.x.scatter_forward()

    def linearize(self, dt: float) -> None:
        """The first linear system of a step of length dt from the State: J(w) δw = −F(w) with w
        at the State, assembled into ``system.A`` and ``system.b`` (what the preconditioner
        benchmarks and tests solve). The State is not changed."""
        self._start(dt)
        self.system.assemble_matrix()
        self.system.assemble_rhs()

    def advance(self, dt: float) -> Record:
        """One step n → n+1 of length dt: the fully implicit coupled system solved by
        Newton with the exact (UFL) Jacobian or by the Anderson-accelerated chord
        iteration (module docstring), the area multiplier solved in each iteration.
        Raises SolverError with the State untouched."""
        t0 = time.perf_counter()
        s, sys, Re = self.state, self.system, self.cfg.physics.Re
        self._start(dt)
        mass = self._sum(self._zc_n)
        tau_pen = E.area_tension(self.area(), s.S0, self.cfg.physics.M_s)
        start = self.w.x.array.copy()
        self._predict(start, dt)
        measure = self._change_measure()
        # the first step of a run starts from the analytic profile, not a solution of the
        # scheme: an initial layer, where τ_S swings far from 0 (docs/implicit.md)
        n_max = self.iteration_limit * (INITIAL_LAYER_NEWTON if s.step == 0 and self.newton_max > 1 else 1)
        if self.mode == "anderson":
            try:
                rec, k, tau_S = self._anderson(tau_pen, measure, n_max, dt)
            except (SolverError, StepInterrupted):
                self._jac_dt = None  # the retry refactors
                raise
        else:
            rec, k, tau_S = self._newton(tau_pen, measure, n_max, dt)
        self._conserve(mass)
        self.newton_its, self.tau_S = k, tau_S
        self.steps_done, self.iterations_done = self.steps_done + 1, self.iterations_done + k
        if not s.comm.allreduce(bool(np.isfinite(self.w.x.array).all()), op=MPI.LAND):
            raise SolverError("coupled step: non-finite iterate; the state is left at the previous step")
        self._remember_start(start)
        sys.store(self.w)
        mean = self._sum(self._p_integral) / self._volume
        s.p.x.array[:] = (self.p_hat.x.array - mean) / Re
        s.lam.x.array[:] = self.lam_hat.x.array / Re
        rec.seconds = time.perf_counter() - t0
        return rec

    def _clip_c(self) -> None:
        """With the log well (physics.c_potential = "log"): c of the iterate clipped to
        ±``energy.log_clip`` (1/c* + 1: 2.04 at θ = 0.5), past the well's singular bound,
        where f'_log ≈ 3·10³, far above the drives met. It stops an iterate, not a solution:
        a Newton step taken where f'' = O(1) overshoots the bound (c reached −8.7 and 3.3 in the
        far tails |φ| > 0.98 in the first step of the 2D V3 analogue at h = 2ε, Ca = 1),
        and f_log(c) of such an iterate, in b̃ through ζ_c, threw the membrane rows off
        (docs/choices.md, "The log well"). In the runs measured it acted only where |φ| ≈ 1."""
        if self._c_clip is None:
            return
        m = self.system._maps[forms.FIELDS.index("c")]
        self.w.x.array[m] = np.clip(self.w.x.array[m], -self._c_clip, self._c_clip)

    def _conserve(self, mass: float) -> None:
        """Shift c of the converged iterate by the constant κ that restores ∫ζ(φ)c = ``mass``
        (its value at the step's start) to round-off: κ = (mass − ∫ζ(φ)c)/∫ζ(φ).

        Why: the c rows conserve ∫ζ(φ)c only at exact convergence (q_c = 1); a Newton
        update keeps it to first order, a chord update only up to (J − P)δ, so the loss
        would scale with the stop tolerance (1.1·10⁻⁸ relative in six quiescent steps
        at the chord's update 10⁻⁶). κ is of the size the stop test leaves (|κ| ≲
        solver.newton_tol) and a constant leaves ∇c, the transport and the mobility
        term unchanged; ∫ζ(φ)c is then conserved whatever the tolerance."""
        kappa = (mass - self._sum(self._zc_w)) / self._sum(self._z_w)
        self.w.x.array[self.system._maps[forms.FIELDS.index("c")]] += kappa
        log.debug("coupled: c shifted by %.3e to conserve the surface mass", kappa)

    def _change_measure(self):
        """The size of an update δw that the stop tests read: max(|δφ|, |(1 − φ²)² δc|)
        over all dofs, φ the iterate's at the step's first iterate (a function of δw).

        Why the weight: c matters where the membrane carries it; (1 − φ²)² is ζ(φ)/ζ(0)
        on the equilibrium profile, the weight with which δc enters ∫ζ(φ)c, the
        composition force ζc∇ω_c and κ_B(c)'s share of the bending energy. Off the
        membrane (ζ → 0) the c rows are a δ-regularized Cahn–Hilliard that converges
        slowly and acts on nothing: unweighted, max |δc| there was 3–10× its value in
        the band and held the Anderson iteration ~5 iterations after φ and the band's c
        had converged (2D, ε = 0.05, h = ε/2, docs/implicit.md)."""
        maps = self.system._maps
        m_phi, m_c = maps[forms.FIELDS.index("phi")], maps[forms.FIELDS.index("c")]
        weight = (1.0 - self.w.x.array[m_phi] ** 2) ** 2
        comm = self.state.comm

        def change(f: np.ndarray) -> float:
            local = max(float(np.abs(f[m_phi]).max(initial=0.0)), float(np.abs(weight * f[m_c]).max(initial=0.0)))
            return comm.allreduce(local, op=MPI.MAX)
        return change

    def _predict(self, start: np.ndarray, dt: float) -> None:
        """The first iterate wⁿ + Δt (wⁿ − wⁿ⁻¹)/(tⁿ − tⁿ⁻¹) from the latest earlier start
        time (a retry after a rejection has the same start time as the attempt: it
        extrapolates from the step before); wⁿ where there is none."""
        prev = self._earlier_start()
        if prev is not None:
            tp, w = prev
            self.w.x.array[:] = start + (dt / (self.state.t - tp)) * (start - w)
            self._clip_c()

    def shift_phi(self, delta: np.ndarray) -> None:
        """φ of the State was changed between steps by ``delta`` (all local dofs; the tail
        reinitialization): add it to the remembered starts too, so that the predictor
        extrapolates the steps' own change, not the reset (as StepControl.shift does for
        the error estimate): a reset of max |Δφ| 0.15 followed by a step 7× longer than
        the last would put the first iterate ~1 off in φ."""
        m = self.system._maps[forms.FIELDS.index("phi")]
        for _, w in self._starts:
            w[m] += delta

    def _remember_start(self, start: np.ndarray) -> None:
        t = self.state.t
        self._starts = [(tp, w) for tp, w in self._starts if tp < t][-1:] + [(t, start)]

    def _newton(self, tau_pen: float, measure, n_max: int, dt: float):
        """Newton from the iterate in ``w``; returns (Record, iterations, τ_S)."""
        s, sys = self.state, self.system
        tau_S = self.tau_S
        rec = Record()
        previous = np.inf
        for k in range(n_max):
            check_interrupt(f"coupled Newton iteration {k + 1}")
            self.tau.value = tau_pen + tau_S
            rec = rec + self._newton_step()
            if self.multiplier:
                tau_S += self._d_tau
            change = measure(sys.w.x.array)
            self._check_diverged(change, dt)
            self.w.x.array[:] += sys.w.x.array
            self._clip_c()
            remaining = newton_error(change, previous)
            log.debug("coupled Newton %d: max |dphi|, |(1 - phi^2)^2 dc| %.3e (remaining error ~%.1e), tau_S %.6g",
                      k + 1, change, remaining, tau_S)
            if min(change, remaining) <= self.newton_tol:
                break
            previous = change
        else:
            if self.newton_max > 1:
                raise SolverError(f"coupled step: Newton did not converge in {n_max} iterations "
                                  f"(last change of phi or c {change:.3g} > solver.newton_tol = {self.newton_tol:g}) "
                                  f"at t = {s.t:.6g}, dt = {dt:g}; reduce time.dt")
        return rec, k + 1, tau_S

    def _anderson(self, tau_pen: float, measure, n_max: int, dt: float):
        """The chord iteration on the kept LU with Anderson mixing (module docstring), from
        the iterate in ``w``; returns (Record, iterations, τ_S). The mixed quantity is
        (w, τ_S), the residual its chord update (δw, δτ), in the Euclidean norm of the
        owned dofs (the same on any number of ranks)."""
        s, sys, comm = self.state, self.system, self.state.comm
        n_own = self.W.dofmap.index_map.size_local * self.W.dofmap.index_map_bs
        tau_S = self.tau_S
        rec = Record()
        refresh = self._jac_dt is None or not 1.0 / ANDERSON_DT_FACTOR <= dt / self._jac_dt <= ANDERSON_DT_FACTOR
        X, G = [], []  # iterates (w, τ_S) and their updates, newest last
        best, best_x, since, column, changes = np.inf, None, 0, False, []
        newton, newton_its = False, 0  # after a divergence: Newton (a Jacobian at every iterate) for the rest of the step
        x_start = np.append(self.w.x.array, tau_S)  # where a divergence goes on by Newton from
        for k in range(n_max):
            check_interrupt(f"coupled Anderson iteration {k + 1}")
            if refresh:
                if best_x is not None:  # restart from the best iterate
                    self.w.x.array[:], tau_S = best_x[:-1], best_x[-1]
                self.tau.value = tau_pen + tau_S
                sys.assemble_matrix()  # a new matrix state: the next solve refactors (preonly)
                self._jac_dt, self.refreshes = dt, self.refreshes + 1
                X, G, best, best_x, since, column, refresh, changes = [], [], np.inf, None, 0, False, False, []
            self.tau.value = tau_pen + tau_S
            sys.assemble_rhs()
            d_tau = 0.0
            if self.multiplier:
                if not column:  # x₁ = P⁻¹(−∂F/∂τ), once per step and LU
                    rec = rec + self._column_solve()
                    column = True
            rec = rec + sys.solve("coupled step", guess="zero")
            f = sys.w.x.array.copy()
            if self.multiplier:
                d_tau = (s.S0 - self._sum(self._S_w) - self._sum(self._ell_0)) / self._sum(self._ell_1)
                f += d_tau * self._x1.x.array
            change = measure(f)
            log.debug("coupled %s %d: max |dphi|, |(1 - phi^2)^2 dc| %.3e, tau_S %.6g",
                      "Newton (after a divergence)" if newton else "Anderson", k + 1, change, tau_S + d_tau)
            if change <= ANDERSON_TOL * self.newton_tol:
                self.w.x.array[:] += f
                return rec, k + 1, tau_S + d_tau
            x = np.append(self.w.x.array, tau_S)
            g = np.append(f, d_tau)
            if newton:  # the Newton update, and a Jacobian at the new iterate
                self._check_diverged(change, dt)
                newton_its += 1
                if newton_its > self.newton_max:  # as many as solver.coupled = "direct" may take
                    break
                self.w.x.array[:] += f
                self._clip_c()
                tau_S += d_tau
                refresh = True
                continue
            if change < best:
                best, best_x = change, x.copy()
            since += 1
            changes.append(change)
            stalled = since >= ANDERSON_REFRESH and change > 0.5 * changes[-5]
            if change > ANDERSON_DIVERGED * best:
                # diverged: restarting from the best iterate with its own Jacobian would
                # repeat the same iterates (measured: the first step of a quiescent run at
                # Ca = 0.01, Δt = 0.05, three iterates over and over); go on by Newton, from
                # the step's first iterate: from the best one Newton diverged too (P1
                # velocity, Ca = 0.01, Δt = 0.01: 2.9e-2 → 9.4e-2 → 145), from the first it
                # converged as solver.coupled = "direct" does.
                newton = True
                best_x = x_start
            if stalled or since >= ANDERSON_REFRESH_MAX or newton:
                refresh = True
                continue
            X, G = (X + [x])[-(ANDERSON_DEPTH + 1):], (G + [g])[-(ANDERSON_DEPTH + 1):]
            x_new = x + g
            if len(X) > 1:
                dG = [G[j + 1] - G[j] for j in range(len(G) - 1)]
                dX = [X[j + 1] - X[j] for j in range(len(X) - 1)]
                own = np.r_[np.arange(n_own), len(x) - 1]  # the owned dofs and τ_S
                M = np.array([[a[own] @ b[own] for b in dG] for a in dG])
                r = np.array([a[own] @ g[own] for a in dG])
                M, r = comm.allreduce(M, op=MPI.SUM), comm.allreduce(r, op=MPI.SUM)
                if comm.size > 1:  # τ_S is on every rank: count it once
                    M -= (comm.size - 1) * np.outer([a[-1] for a in dG], [a[-1] for a in dG])
                    r -= (comm.size - 1) * np.array([a[-1] * g[-1] for a in dG])
                gamma = np.linalg.lstsq(M, r, rcond=1e-12)[0]
                for gj, a, b in zip(gamma, dX, dG):
                    x_new -= gj * (a + b)
            self.w.x.array[:], tau_S = x_new[:-1], x_new[-1]
            self._clip_c()
        raise SolverError(f"coupled step: the Anderson iteration did not converge in {k + 1} iterations "
                          f"({self.refreshes} Jacobians so far; last change of phi or c {change:.3g} > "
                          f"solver.newton_tol = {self.newton_tol:g}) at t = {s.t:.6g}, dt = {dt:g}; reduce time.dt")

    def _check_diverged(self, change: float, dt: float) -> None:
        """SolverError when a Newton update exceeds DIVERGED_UPDATE (or is not finite)."""
        if not change <= DIVERGED_UPDATE:
            raise SolverError(f"coupled step: Newton diverged (update of phi or c {change:.3g} > {DIVERGED_UPDATE:g}) "
                              f"at t = {self.state.t:.6g}, dt = {dt:g}; reduce time.dt")

    def _column_solve(self) -> Record:
        """x₁ = J⁻¹(−∂F/∂τ) into ``_x1`` (J: the system's matrix); the rhs ``b`` is kept."""
        sys = self.system
        sys.b.copy(self._b0)
        self.space.rhs(self._e_form, self._e)  # −∂F/∂τ (zero on every Dirichlet row)
        sys.b, self._e = self._e, sys.b
        try:
            rec = sys.solve("coupled step (area multiplier column)", guess="zero")
        finally:
            sys.b, self._e = self._e, sys.b
        self._x1.x.array[:] = sys.w.x.array
        self._b0.copy(sys.b)
        return rec

    def _newton_step(self) -> Record:
        """J δw = −F at the iterate, with the area multiplier's Schur step (its change
        δτ in ``_d_tau``); δw is left in ``system.w``."""
        s, sys = self.state, self.system
        sys.assemble_matrix()
        sys.assemble_rhs()
        if not self.multiplier:
            return sys.solve("coupled step", guess="zero")
        rec = self._column_solve()
        rec = rec + sys.solve("coupled step", guess="zero")
        # S(φᵏ) + ∫ω_S(φᵏ)(δφ₀ + δτ δφ₁) = S₀
        self._d_tau = (s.S0 - self._sum(self._S_w) - self._sum(self._ell_0)) / self._sum(self._ell_1)
        sys.w.x.array[:] += self._d_tau * self._x1.x.array
        return rec

    def _earlier_start(self):
        """(t, iterate) of the latest start before the State's time, or None."""
        older = [(tp, w) for tp, w in self._starts if tp < self.state.t]
        return older[-1] if older else None

    def predictor_state(self) -> tuple[dict, float | None]:
        """What the next step's predictor reads, for a checkpoint: the earlier start as
        Functions named ``predictor_<field>`` and its time (None: no predictor, the
        Functions are zero)."""
        prev = self._earlier_start()
        for f, m in zip(self._pred, self.system._maps):
            f.x.array[:] = prev[1][m] if prev is not None else 0.0
        return {f.name: f for f in self._pred}, (prev[0] if prev is not None else None)

    def load_predictor(self, functions: dict, t: float) -> None:
        """Take back :meth:`predictor_state` (Functions on the same spaces, by name)."""
        w = np.zeros_like(self.w.x.array)
        for f, m in zip(self._pred, self.system._maps):
            f.x.array[:] = functions[f.name].x.array
            f.x.scatter_forward()
            w[m] = f.x.array
        self._starts = [(float(t), w)]

    def summary(self) -> str:
        """One line for the run log: steps, iterations and (anderson) Jacobians of this stepper."""
        what = f", {self.refreshes} Jacobians factored" if self.mode == "anderson" else ""
        return (f"coupled ({self.mode}): {self.steps_done} steps, {self.iterations_done} iterations{what} "
                f"(since this stepper was built)")

    def forget_jacobian(self) -> None:
        """The next step assembles and factors a new Jacobian (anderson), as a new stepper does."""
        self._jac_dt = None

    def history(self) -> list[fem.Function]:
        """Functions beyond the State that the next step reads (for snapshots and checkpoints)."""
        return [self.p_hat, self.lam_hat]

    def destroy(self) -> None:
        self.system.destroy()
        if self.mg is not None:
            self.mg.destroy()
        self._b.destroy()
        if self.multiplier:
            self._e.destroy()
            self._b0.destroy()
