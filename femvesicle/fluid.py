"""Steps 3 and 4: the fluid projection (ũ, p̃, uⁿ⁺¹, pⁿ⁺¹) and the inextensibility multiplier λⁿ⁺¹.

The weak forms are in :mod:`femvesicle.forms.fluid` and
:mod:`femvesicle.forms.inextensibility`; the boundary conditions in
:mod:`femvesicle.boundary`. As in OasisX, each sub-step is a method with its own
solvers.LinearSystem (``velocity``, ``pressure``, ``update``, ``InextensibilityStep.system``)
and options prefix (``-<prefix>ksp_type`` ... override the defaults); forms are
compiled and constant matrices assembled once in the constructor:

=====================  ====================  =========================================  =========
sub-step               prefix                default                                    matrix
=====================  ====================  =========================================  =========
tentative velocity ũ   ``velocity_``         CG + one BoomerAMG V-cycle per component   once per Δt (every step if μ_in ≠ μ_out,
                                             (additive fieldsplit), previous ũ as guess  preconditioner then lagged: PCLag)
pressure increment p̃   ``pressure_``         CG + BoomerAMG, constant null space        once
velocity update uⁿ⁺¹   ``update_``           CG + Jacobi, product with one scalar       once
                                             mass block (solvers.componentwise)
multiplier λⁿ⁺¹        ``inextensibility_``  CG + BoomerAMG, constant null space        every step (φ changes)
=====================  ====================  =========================================  =========

The State is written only by a sub-step that succeeded. The boundary
(physics.boundary) and the pressure update (solver.pressure_update) come from the
config. A coupled step (membrane → composition → fluid → inextensibility)::

    fluid = FluidStep(state, cfg)
    inext = InextensibilityStep(state, cfg, boundary=fluid.boundary)   # share the MPCs
    ...
    fluid.advance(dt)   # reads φ, g, c, ω_c (n+1), uⁿ, pⁿ, λⁿ; writes state.u, state.p
    inext.advance()     # reads φⁿ⁺¹, uⁿ⁺¹; writes state.lam
"""
from __future__ import annotations

import logging
import time

import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
from femvesicle.boundary import FluidBoundary, fluid_boundary
from femvesicle.forms import fluid as forms
from femvesicle.forms.energy import mu
from femvesicle.forms.inextensibility import inextensibility
from femvesicle.solvers import DIRECT, LinearSystem, Record, componentwise

log = logging.getLogger("femvesicle")

#: CG + BoomerAMG (symmetric relaxation, so a valid CG preconditioner).
AMG = {"ksp_type": "cg", "pc_type": "hypre", "pc_hypre_type": "boomeramg",
       "ksp_rtol": 1e-10, "ksp_atol": 1e-13, "ksp_max_it": 500}
#: BoomerAMG tuned for 3D P2 (PLATFORM.md): fewer, cheaper levels than hypre's defaults.
AMG_3D = {"pc_hypre_boomeramg_strong_threshold": 0.5, "pc_hypre_boomeramg_coarsen_type": "HMIS",
          "pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": 4,
          "pc_hypre_boomeramg_agg_nl": 1}
#: The P2 mass matrix is well conditioned: CG + Jacobi (ũ as a guess saved no iterations).
MASS = {"ksp_type": "cg", "pc_type": "jacobi", "ksp_rtol": 1e-12, "ksp_atol": 1e-15,
        "ksp_max_it": 1000}
#: A lagged ũ preconditioner (μ_in ≠ μ_out) is rebuilt at least every this many steps;
#: override with -velocity_pc_lag N (1: every step).
PC_LAG = 10


def velocity_iterative(dim: int) -> dict:
    """Defaults of the iterative ũ solve: CG, preconditioned by one BoomerAMG V-cycle on
    each velocity component's diagonal block (additive fieldsplit of the interleaved dofs).

    D(u):D(v) is spectrally equivalent to its component-diagonal part (Korn), so the
    component blocks cost a few more iterations than BoomerAMG on the coupled matrix
    but a V-cycle on them reads 1/d of the entries, and their setup is cheaper; in 3D
    (h = 0.1) 16 iterations at 2.8 s instead of 21 at 7.9 s (docs/fluid.md). HMIS + ext+i + P_max 4 keep the P2 hierarchies sparse; l1 Gauss–Seidel
    forward down, backward up is a symmetric cycle (CG) at half the cost of hypre's
    symmetric hybrid SOR. The previous ũ is the initial guess (the test ‖r‖ ≤ rtol‖b‖
    of PETSc's default convergence test is unchanged by a guess).
    """
    d = {"ksp_type": "cg", "ksp_rtol": 1e-10, "ksp_atol": 1e-13, "ksp_max_it": 500,
         "ksp_initial_guess_nonzero": True,
         "pc_type": "fieldsplit", "pc_fieldsplit_type": "additive", "pc_fieldsplit_block_size": dim}
    sub = {"ksp_type": "preonly", "pc_type": "hypre", "pc_hypre_type": "boomeramg",
           "pc_hypre_boomeramg_strong_threshold": 0.25 if dim == 2 else 0.5,
           "pc_hypre_boomeramg_coarsen_type": "HMIS", "pc_hypre_boomeramg_interp_type": "ext+i",
           "pc_hypre_boomeramg_P_max": 4,
           "pc_hypre_boomeramg_relax_type_down": "l1-Gauss-Seidel",
           "pc_hypre_boomeramg_relax_type_up": "backward-l1-Gauss-Seidel"}
    for i in range(dim):
        d.update({f"fieldsplit_{i}_{k}": v for k, v in sub.items()})
    return d


def default_gamma(cfg) -> float:
    """The wall shear rate: physics.gamma with physics.flow = "shear", else 0 (walls at rest)."""
    return cfg.physics.gamma if cfg.physics.flow == "shear" else 0.0


def pressure_space(state):
    """P1 space of p: ``State.Vp`` (the same object as ``State.V`` for P1 phase fields)."""
    Vp = getattr(state, "Vp", None)
    return state.V if Vp is None else Vp


def _boundary(state, cfg, boundary, gamma) -> FluidBoundary:
    """The FluidBoundary to share, or the config's (physics.boundary) with shear rate gamma."""
    if boundary is not None:
        return boundary
    gamma = default_gamma(cfg) if gamma is None else gamma
    return fluid_boundary(cfg.physics.boundary, pressure_space(state), state.Vu, state.facet_tags, gamma)


def amg_defaults(dim: int) -> dict:
    return dict(AMG, **(AMG_3D if dim == 3 else {}))


class _ZeroMean:
    """Shift a P1 function to zero mean, and remove the mean of a source's load vector."""

    def __init__(self, space, f: fem.Function):
        V = space.V
        dx = ufl.dx(domain=V.mesh)
        self.comm = V.mesh.comm
        self.f = f
        self.integral = fem.form(f * dx)
        self.volume = self.comm.allreduce(fem.assemble_scalar(fem.form(1.0 * dx)), op=MPI.SUM)
        # load vector of the constant 1, in the (MPC-reduced) layout of the systems
        self.ones = space.rhs(fem.form(ufl.TestFunction(V) * dx), space.new_vector())

    def shift(self) -> float:
        """f ← f − ∫f/|Ω|; returns the mean removed."""
        mean = self.comm.allreduce(fem.assemble_scalar(self.integral), op=MPI.SUM) / self.volume
        self.f.x.array[:] -= mean
        return mean

    def make_compatible(self, b: PETSc.Vec) -> float:
        """b ← b − (Σb/Σm) m with m the load of 1: the source minus its mean. Returns Σb/‖b‖."""
        total, norm = b.sum(), b.norm()
        b.axpy(-total / self.ones.sum(), self.ones)
        return abs(total) / norm if norm > 0 else 0.0

    def destroy(self):
        self.ones.destroy()


class FluidStep:
    """Step 3: incremental pressure-correction projection (forms.fluid, MODEL.md Step 3).

        (ũ − uⁿ)/Δt + ∇·(uⁿ⊗uⁿ) = (1/Re)∇·(μ(φⁿ⁺¹)D(ũ)) − ∇pⁿ + (1/Re)Fⁿ + ∇·(ζⁿ⁺¹Pⁿλⁿ) [+ f]
        Δp̃ = ∇·ũ/Δt,   uⁿ⁺¹ = ũ − Δt∇p̃,   pⁿ⁺¹ = pⁿ + p̃

    Reads φ, g, c, ω_c (already at n+1 after Steps 1 and 2), u, p, λ (at n) from
    the State; writes state.u and state.p (p shifted to zero mean: the pressure is
    pure Neumann / periodic). Pⁿ is built from ``phi_P``, a copy of φ taken at the
    end of the previous ``advance`` (at construction: the State's φ), i.e. from the
    φ that λⁿ was computed with, as the paper writes it.

    The boundary is the config's physics.boundary (walls moving with
    ``default_gamma(cfg)``) and the pressure update its solver.pressure_update:
    "incremental" (the paper's pⁿ⁺¹ = pⁿ + p̃) or "rotational" (pⁿ⁺¹ = pⁿ + p̃ −
    (μ(φ)/Re) ∇·ũ, Timmermans/Guermond; ∇·ũ lumped-mass projected to P1). See
    docs/fluid.md: with νΔt ≫ h² (the paper's Re = 3·10⁻⁴) the incremental form
    relaxes pressure errors by only νk²Δt/(1 + νk²Δt) per step; the rotational form
    removes them in one step (exactly for periodic constant-μ flow).

    Args:
        state: the State (its functions are captured: rebuild the step with the State).
        cfg: Config (physics.Re, mu_ratio, flow, gamma, boundary; interface.eps_phi;
            solver.fluid, pressure_update).
        boundary: a FluidBoundary to share (default: built from the config).
        gamma: wall shear rate instead of ``default_gamma(cfg)`` (manufactured solutions).
        source: optional body force f (UFL vector) added unscaled to the momentum
            equation (manufactured solutions); update its Constants before each step.
        delta: δ of |∇φ|_δ in n and P.
    """

    state: object  # the State
    boundary: FluidBoundary  # Dirichlet BCs and MPCs (boundary.describe() for logs)
    dt: fem.Constant  # Δt of the compiled forms
    u_tilde: fem.Function  # ũ, the tentative velocity (P2)
    p_tilde: fem.Function  # p̃, the pressure increment (P1)
    phi_P: fem.Function  # the φ that Pⁿ is built from (φⁿ)
    velocity: LinearSystem  # ũ (prefix velocity_); re-assembled when μ varies or Δt changes
    pressure: LinearSystem  # p̃ (prefix pressure_), constant Laplacian
    update: LinearSystem  # uⁿ⁺¹ (prefix update_), constant mass

    def __init__(self, state, cfg, boundary: FluidBoundary | None = None, gamma: float | None = None,
                 source=None, delta: float = forms.DELTA_N):
        self.pressure_update = cfg.solver.pressure_update
        self.state, self.cfg = state, cfg
        self.boundary = _boundary(state, cfg, boundary, gamma)
        mesh, V, Vu, Vp = state.mesh, state.V, state.Vu, pressure_space(state)
        bu, bp = self.boundary.velocity, self.boundary.constrained(Vp)
        bcs = self.boundary.bcs_u

        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.first_dt))
        self._dt_assembled = float(cfg.time.first_dt)  # the ũ matrix below is assembled with it
        self.u_tilde = fem.Function(Vu, name="u_tilde")
        self.p_tilde = fem.Function(Vp, name="p_tilde")
        self.phi_P = fem.Function(V, name="phi_P")
        self.phi_P.x.array[:] = state.phi.x.array
        s = state
        a_u, L_u = forms.tentative_velocity(Vu, s.u, s.p, s.phi, s.g, s.c, s.omega_c, s.lam,
                                            self.phi_P, self.dt, cfg.physics, cfg.interface.eps_phi,
                                            delta=delta, source=source)
        a_p, L_p = forms.pressure_correction(Vp, self.u_tilde, self.dt)
        a_m, L_m = forms.velocity_update(Vu, self.u_tilde, self.p_tilde, self.dt)
        #: μ(φ) varies only with a viscosity contrast: otherwise the ũ matrix changes only with Δt
        self._mu_varies = cfg.physics.mu_ratio != 1.0
        amg = amg_defaults(state.dim)
        # "direct": one MUMPS factorization, reused while the matrix is constant
        # (μ_in = μ_out, fixed Δt) — in 2D ~5× cheaper per step than the iterative default.
        vel = DIRECT if cfg.solver.fluid == "direct" else velocity_iterative(state.dim)
        lag = PETSc.Options().getInt("velocity_pc_lag", PC_LAG)
        self.velocity = LinearSystem(fem.form(a_u), fem.form(L_u), bu, "velocity_", vel, bcs=bcs,
                                     fields=[self.u_tilde], constant=True, guess="previous",
                                     lag={"max_age": lag, "growth": 1.5})
        self.pressure = LinearSystem(fem.form(a_p), fem.form(L_p), bp, "pressure_", amg,
                                     fields=[self.p_tilde], constant=True, nullspace=True)
        self.update = LinearSystem(fem.form(a_m), fem.form(L_m), bu, "update_", MASS, bcs=bcs,
                                   fields=[state.u], constant=True,
                                   operator=lambda M: componentwise(M, state.dim))  # 1/dim² of the reads
        self._mean_p = _ZeroMean(bp, state.p)
        self._ptilde_mean = _ZeroMean(bp, self.p_tilde)
        self._x_rot = bp.new_vector()
        self._p_rot = fem.Function(Vp, name="p_rotational")
        self._phi_on_p = state.phi if V is Vp else fem.Function(Vp, name="phi_P1")  # μ(φ) at p's nodes
        self.compatibility = 0.0  # |Σb|/‖b‖ of the last pressure right-hand side (≈ 0)
        if mesh.comm.rank == 0:
            log.info("fluid: %s", self.boundary.describe())

    # ------------------------------------------------------------ sub-steps
    def _set_dt(self, dt: float) -> None:
        self.dt.value = dt
        if self._mu_varies or self._dt_assembled != dt:
            # the only changes of the ũ matrix: untouched otherwise, so PETSc keeps its PC
            self.velocity.assemble_matrix()
            if self._dt_assembled != dt:
                self.velocity.lag.force()  # Δt rescales the mass part: not a small change
            self._dt_assembled = dt

    def tentative_velocity(self, dt: float) -> fem.Function:
        """ũ from the momentum equation with pⁿ, Fⁿ and λⁿ explicit; returns ``u_tilde``."""
        self._set_dt(dt)
        self.velocity.assemble_rhs()
        self.velocity.solve("tentative velocity")
        self.velocity.store()
        return self.u_tilde

    def pressure_correction(self, dt: float) -> fem.Function:
        """p̃ from Δp̃ = ∇·ũ/Δt, ∂p̃/∂n = 0 (constant removed, zero mean); returns ``p_tilde``."""
        self.dt.value = dt
        sys = self.pressure
        sys.assemble_rhs()
        if self.pressure_update == "rotational":
            self._rotational_term(dt)
        self.compatibility = self._ptilde_mean.make_compatible(sys.b)
        sys.nullspace.remove(sys.b)
        sys.solve("pressure correction")
        sys.store()
        self._ptilde_mean.shift()
        return self.p_tilde

    def _rotational_term(self, dt: float) -> None:
        """−(μ(φ)/Re) χ into ``_p_rot``, χ = ∇·ũ lumped-mass projected to P1: with b_p the
        assembled −(1/Δt)∫(∇·ũ)q_i and m_i = ∫q_i, χ_i = −Δt b_i/m_i (MPC layout, so
        periodic copies are summed; slaves back-substituted)."""
        bp = self.pressure.space
        x = self._x_rot
        x.pointwiseDivide(self.pressure.b, self._ptilde_mean.ones)
        x.scale(-dt)
        bp.finish(x)
        bp.copy(x, self._p_rot)
        if self._phi_on_p is not self.state.phi:
            self._phi_on_p.interpolate(self.state.phi)
        mu_nodal = mu(self._phi_on_p.x.array, self.cfg.physics.mu_ratio)  # forms.energy.mu at the nodes
        self._p_rot.x.array[:] *= -mu_nodal / self.cfg.physics.Re

    def velocity_update(self, dt: float) -> None:
        """uⁿ⁺¹ = ũ − Δt∇p̃ (L² projection onto P2, wall values imposed), pⁿ⁺¹ = pⁿ + p̃."""
        self._update_u(dt)
        self.state.p.x.array[:] += self.p_tilde.x.array
        if self.pressure_update == "rotational":
            self.state.p.x.array[:] += self._p_rot.x.array
        self._mean_p.shift()

    def _update_u(self, dt: float) -> None:
        """state.u = ũ − Δt∇p̃ (L² projection onto P2, wall values imposed)."""
        self.dt.value = dt
        self.update.assemble_rhs()
        self.update.solve("velocity update")
        self.update.store()

    def project(self) -> dict:
        """Make state.u as divergence free as a projection step leaves it (after a re-mesh,
        where the interpolated u is not): ũ = u, Δp̃ = ∇·ũ/Δt (∂p̃/∂n = 0, zero mean),
        u = ũ − Δt∇p̃ with the walls' values and the periodic constraints; p is left
        alone. Returns transfer.divergence_norms of u before and after."""
        from femvesicle.transfer import divergence_norms

        dt = self.cfg.time.first_dt
        before = divergence_norms(self.state.u)
        self.u_tilde.x.array[:] = self.state.u.x.array
        mode, self.pressure_update = self.pressure_update, "incremental"  # no μ∇·ũ term in p
        try:
            self.pressure_correction(dt)
        finally:
            self.pressure_update = mode
        self._update_u(dt)
        return {"before": before, "after": divergence_norms(self.state.u)}

    def advance(self, dt: float) -> Record:
        """One projection step n → n+1 (the three sub-steps); the Record sums them
        (each sub-step's is in ``<system>.last``)."""
        t0 = time.perf_counter()
        self.tentative_velocity(dt)
        self.pressure_correction(dt)
        self.velocity_update(dt)
        self.phi_P.x.array[:] = self.state.phi.x.array  # Pⁿ of the next step
        rec = self.velocity.last + self.pressure.last + self.update.last
        rec.seconds = time.perf_counter() - t0
        return rec

    def describe(self) -> str:
        return self.boundary.describe()

    def destroy(self) -> None:
        for obj in (self.velocity, self.pressure, self.update, self._x_rot, self._mean_p, self._ptilde_mean):
            obj.destroy()


class InextensibilityStep:
    """Step 4: λⁿ⁺¹ from ξε_φ²∇·((φⁿ⁺¹)²∇λ) + ζⁿ⁺¹Pⁿ⁺¹:∇uⁿ⁺¹ = 0 (forms.inextensibility).

    ``solver.lam_update``: "paper" takes the solution as λⁿ⁺¹; "accumulate" (default)
    adds it to λⁿ, λⁿ⁺¹ = λⁿ + δλ, an Uzawa iteration on the constraint P:∇u = 0: the
    lagged λ then converges to the tension that removes the stretching, where the
    paper's update can remove at most half of it (docs/fluid.md, "Inextensibility").

    Pure Neumann (and periodic with walls_periodic): the source's mean is removed
    (the solvability condition ∫ζP:∇u = 0 is the sharp-limit dS/dt = 0, which a
    divergence-free u does not guarantee), the KSP carries the constant null space,
    and λ is shifted to zero mean. The matrix depends on φⁿ⁺¹ and is re-assembled
    each call. Reads state.phi and state.u, writes state.lam. KSP prefix
    ``inextensibility_`` (CG + BoomerAMG).

    Args:
        state, cfg: as FluidStep (physics.xi, boundary; interface.eps_phi).
        boundary: the FluidStep's ``boundary`` to share (λ must be periodic with the
            fluid); default: built from the config.
        delta: δ of |∇φ|_δ in P.
    """

    def __init__(self, state, cfg, boundary: FluidBoundary | None = None, delta: float = forms.DELTA_N):
        self.state, self.cfg = state, cfg
        self.boundary = _boundary(state, cfg, boundary, None)
        bp = self.boundary.constrained(state.V)  # λ's space (P1 or P2)
        a, L = inextensibility(state.V, state.phi, state.u, cfg.physics.xi,
                               cfg.interface.eps_phi, delta)
        self.accumulate = cfg.solver.lam_update == "accumulate"
        target = fem.Function(state.V) if self.accumulate else state.lam  # δλ, or λ itself
        self.system = LinearSystem(fem.form(a), fem.form(L), bp, "inextensibility_", amg_defaults(state.dim),
                                   fields=[target], nullspace=True)
        self._target_mean = _ZeroMean(bp, target)
        self.source_mean = 0.0  # |Σb|/‖b‖ of the last source before its mean was removed

    def advance(self, dt: float | None = None) -> Record:
        """Solve for λⁿ⁺¹ (dt unused: Step 4 has no time derivative)."""
        t0 = time.perf_counter()
        sys = self.system
        sys.assemble_matrix()
        sys.assemble_rhs()
        self.source_mean = self._target_mean.make_compatible(sys.b)
        sys.nullspace.remove(sys.b)
        rec = sys.solve("inextensibility")
        sys.store()
        self._target_mean.shift()
        if self.accumulate:  # Uzawa: λ builds up until the stretching it answers is gone
            self.state.lam.x.array[:] += sys.fields[0].x.array
        rec.seconds = time.perf_counter() - t0
        return rec

    def destroy(self) -> None:
        self.system.destroy()
        self._target_mean.destroy()
