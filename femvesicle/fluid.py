"""Steps 3 and 4: the fluid projection (ũ, p̃, uⁿ⁺¹, pⁿ⁺¹) and the inextensibility multiplier λⁿ⁺¹.

The weak forms are in :mod:`femvesicle.forms.fluid` and
:mod:`femvesicle.forms.inextensibility`; the boundary conditions in
:mod:`femvesicle.boundary`. As in OasisX, each sub-step is a method with its own
KSP and options prefix, forms are compiled and constant matrices assembled once
in the constructor:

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

Any ``-<prefix>ksp_type``/``-<prefix>pc_type``... on the command line or in
PETSC_OPTIONS overrides these (solvers.make_ksp). Every solve checks the converged
reason and NaN (solvers.solve, SolverError) into a work vector first: the State is
written only by a sub-step that succeeded.

A coupled step (membrane → composition → fluid → inextensibility)::

    fluid = FluidStep(state, cfg, boundary="walls_periodic")
    inext = InextensibilityStep(state, cfg, boundary=fluid.boundary)
    ...
    fluid.advance(dt)   # reads φ, g, c, ω_c (n+1), uⁿ, pⁿ, λⁿ; writes state.u, state.p
    inext.advance()     # reads φⁿ⁺¹, uⁿ⁺¹; writes state.lam
"""
from __future__ import annotations

import logging
import math

import ufl
from dolfinx import fem
from mpi4py import MPI
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401  (fem.petsc)
from femvesicle.boundary import FluidBoundary, fluid_boundary
from femvesicle.forms import fluid as forms
from femvesicle.forms.energy import mu
from femvesicle.forms.inextensibility import inextensibility
from femvesicle.solvers import DIRECT, PCLag, SolverError, componentwise, make_ksp, solve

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


PRESSURE_UPDATES = ("incremental", "rotational")


def default_gamma(cfg) -> float:
    """The wall shear rate: physics.gamma with physics.flow = "shear", else 0 (walls at rest)."""
    return cfg.physics.gamma if cfg.physics.flow == "shear" else 0.0


def pressure_space(state):
    """P1 space of p: ``State.Vp`` (the same object as ``State.V`` for P1 phase fields)."""
    Vp = getattr(state, "Vp", None)
    return state.V if Vp is None else Vp


def _boundary(state, boundary, gamma) -> FluidBoundary:
    if isinstance(boundary, FluidBoundary):
        return boundary
    return fluid_boundary(boundary, pressure_space(state), state.Vu, state.facet_tags, gamma)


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

    Args:
        state: the State (its functions are captured: rebuild the step with the State).
        cfg: Config (physics.Re, mu_ratio, flow, gamma; interface.eps_phi).
        boundary: "box_shear" (default), "walls_periodic" or a FluidBoundary to share.
        gamma: wall shear rate; default ``default_gamma(cfg)`` (0 for physics.flow = "none").
        source: optional body force f (UFL vector) added unscaled to the momentum
            equation (manufactured solutions); update its Constants before each step.
        delta: δ of |∇φ|_δ in n and P.
        pressure_update: "incremental" (default, the paper's pⁿ⁺¹ = pⁿ + p̃) or
            "rotational" (pⁿ⁺¹ = pⁿ + p̃ − (μ(φ)/Re) ∇·ũ, Timmermans/Guermond; ∇·ũ
            lumped-mass projected to P1). See docs/fluid.md: with νΔt ≫ h² (the
            paper's Re = 3·10⁻⁴) the incremental form relaxes pressure errors by only
            νk²Δt/(1 + νk²Δt) per step; the rotational form removes them in one step
            (exactly for periodic constant-μ flow).
    """

    state: object  # the State
    boundary: FluidBoundary  # Dirichlet BCs and MPCs (boundary.describe() for logs)
    dt: fem.Constant  # Δt of the compiled forms
    u_tilde: fem.Function  # ũ, the tentative velocity (P2)
    p_tilde: fem.Function  # p̃, the pressure increment (P1)
    phi_P: fem.Function  # the φ that Pⁿ is built from (φⁿ)
    iterations: dict  # KSP iterations of the last advance, by sub-step
    assemblies: dict  # matrix assemblies so far, by sub-step ("velocity", "pressure", "update")
    velocity_pc: PCLag  # builds of the ũ preconditioner: velocity_pc.setups

    def __init__(self, state, cfg, boundary="box_shear", gamma: float | None = None,
                 source=None, delta: float = forms.DELTA_N, pressure_update: str = "incremental"):
        if pressure_update not in PRESSURE_UPDATES:
            raise ValueError(f"pressure_update = {pressure_update!r} must be one of "
                             f"{', '.join(PRESSURE_UPDATES)}")
        self.pressure_update = pressure_update
        self.state, self.cfg = state, cfg
        gamma = default_gamma(cfg) if gamma is None else gamma
        self.boundary = _boundary(state, boundary, gamma)
        mesh, V, Vu, Vp = state.mesh, state.V, state.Vu, pressure_space(state)
        bu, bp = self.boundary.velocity, self.boundary.constrained(Vp)
        self._bp = bp
        bcs = self.boundary.bcs_u

        self.dt = fem.Constant(mesh, PETSc.ScalarType(cfg.time.dt))
        self._dt_assembled = float(cfg.time.dt)  # the ũ matrix below is assembled with it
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
        self._a_u, self._L_u = fem.form(a_u), fem.form(L_u)
        self._a_p, self._L_p = fem.form(a_p), fem.form(L_p)
        self._a_m, self._L_m = fem.form(a_m), fem.form(L_m)
        #: μ(φ) varies only with a viscosity contrast: otherwise the ũ matrix changes only with Δt
        self._mu_varies = cfg.physics.mu_ratio != 1.0

        # constant matrices: the pressure Laplacian and the P2 mass with the wall rows
        self._A_u = bu.matrix(self._a_u, bcs)
        self._A_p = bp.matrix(self._a_p)
        self._M = bu.matrix(self._a_m, bcs)
        self.assemblies = {"velocity": 1, "pressure": 1, "update": 1}
        self._M_op = componentwise(self._M, state.dim)  # M's product at 1/dim² of the reads
        self._nullspace = bp.constants()
        self._A_p.setNullSpace(self._nullspace)
        self._A_p.setTransposeNullSpace(self._nullspace)
        self._mean_p = _ZeroMean(bp, state.p)
        self._ptilde_mean = _ZeroMean(bp, self.p_tilde)

        self._b_u, self._x_u = bu.new_vector(), bu.new_vector()
        self._b_p, self._x_p = bp.new_vector(), bp.new_vector()
        self._b_m, self._x_m = bu.new_vector(), bu.new_vector()
        self._x_rot = bp.new_vector()
        self._p_rot = fem.Function(Vp, name="p_rotational")
        self._phi_on_p = state.phi if V is Vp else fem.Function(Vp, name="phi_P1")  # μ(φ) at p's nodes
        comm = mesh.comm
        amg = dict(AMG, **(AMG_3D if state.dim == 3 else {}))
        # "direct": one MUMPS factorization, reused while the matrix is constant
        # (μ_in = μ_out, fixed Δt) — in 2D ~5× cheaper per step than the iterative default.
        vel = DIRECT if cfg.solver.fluid == "direct" else velocity_iterative(state.dim)
        self._ksp_u = make_ksp(comm, "velocity_", vel, self._A_u)
        self._ksp_p = make_ksp(comm, "pressure_", amg, self._A_p)
        self._ksp_m = make_ksp(comm, "update_", MASS, self._M_op, self._M)
        if self._ksp_u.getType() == PETSc.KSP.Type.PREONLY:
            self._ksp_u.setInitialGuessNonzero(False)  # PETSc refuses a guess with preonly
        # owned slave dofs: zero in a guess (the MPC-reduced solution is 0 there, the
        # back-substituted previous one is not)
        self._slaves_u = bu.is_slave_owned().nonzero()[0]
        lag = PETSc.Options().getInt("velocity_pc_lag", PC_LAG)
        self.velocity_pc = PCLag(self._ksp_u, lag)
        self.iterations = {}
        self.compatibility = 0.0  # |Σb|/‖b‖ of the last pressure right-hand side (≈ 0)
        self._div = fem.form(ufl.div(state.u) ** 2 * ufl.dx(domain=mesh))
        if comm.rank == 0:
            log.info("fluid: %s", self.boundary.describe())

    # ------------------------------------------------------------ sub-steps
    def _set_dt(self, dt: float) -> None:
        self.dt.value = dt
        if self._mu_varies or self._dt_assembled != dt:
            # the only changes of the ũ matrix: untouched otherwise, so PETSc keeps its PC
            self.boundary.velocity.matrix(self._a_u, self.boundary.bcs_u, A=self._A_u)
            self.assemblies["velocity"] += 1
            if self._dt_assembled != dt:
                self.velocity_pc.force()  # Δt rescales the mass part: not a small change
            self._dt_assembled = dt

    def _as_guess(self, x) -> None:
        """x (a back-substituted solution) as an initial guess of the reduced system."""
        if len(self._slaves_u):
            with x.localForm() as loc:
                loc.array[self._slaves_u] = 0.0

    @staticmethod
    def _zero(x) -> None:
        with x.localForm() as loc:
            loc.set(0.0)

    def _solve_velocity(self) -> int:
        """solvers.solve for ũ; a solve that fails with a lagged preconditioner is repeated
        once with a fresh one. A failed solve zeroes x_u: it is the next guess."""
        lag = self.velocity_pc
        for retry in (False, True):
            lag.prepare()
            try:
                its = solve(self._ksp_u, self._b_u, self._x_u, "tentative velocity")
                break
            except SolverError:
                self._zero(self._x_u)
                if retry or not lag.reused:
                    raise
                log.info("tentative velocity: failed with a lagged preconditioner, rebuilding it")
                lag.force()
        lag.record(its)
        return its

    def tentative_velocity(self, dt: float) -> fem.Function:
        """ũ from the momentum equation with pⁿ, Fⁿ and λⁿ explicit; returns ``u_tilde``."""
        self._set_dt(dt)
        bu = self.boundary.velocity
        bu.rhs(self._L_u, self._b_u, self._a_u, self.boundary.bcs_u)
        self._as_guess(self._x_u)  # the previous ũ
        self.iterations["velocity"] = self._solve_velocity()
        bu.finish(self._x_u)
        bu.copy(self._x_u, self.u_tilde)
        return self.u_tilde

    def pressure_correction(self, dt: float) -> fem.Function:
        """p̃ from Δp̃ = ∇·ũ/Δt, ∂p̃/∂n = 0 (constant removed, zero mean); returns ``p_tilde``."""
        self.dt.value = dt
        bp = self._bp
        bp.rhs(self._L_p, self._b_p)
        if self.pressure_update == "rotational":
            self._rotational_term(dt)
        self.compatibility = self._ptilde_mean.make_compatible(self._b_p)
        self._nullspace.remove(self._b_p)
        self.iterations["pressure"] = solve(self._ksp_p, self._b_p, self._x_p, "pressure correction")
        bp.finish(self._x_p)
        bp.copy(self._x_p, self.p_tilde)
        self._ptilde_mean.shift()
        return self.p_tilde

    def _rotational_term(self, dt: float) -> None:
        """−(μ(φ)/Re) χ into ``_p_rot``, χ = ∇·ũ lumped-mass projected to P1: with b_p the
        assembled −(1/Δt)∫(∇·ũ)q_i and m_i = ∫q_i, χ_i = −Δt b_i/m_i (MPC layout, so
        periodic copies are summed; slaves back-substituted)."""
        bp = self._bp
        x = self._x_rot
        x.pointwiseDivide(self._b_p, self._ptilde_mean.ones)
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
        bu = self.boundary.velocity
        bu.rhs(self._L_m, self._b_m, self._a_m, self.boundary.bcs_u)
        self.iterations["update"] = solve(self._ksp_m, self._b_m, self._x_m, "velocity update")
        bu.finish(self._x_m)
        bu.copy(self._x_m, self.state.u)

    def project(self) -> dict:
        """Make state.u as divergence free as a projection step leaves it (after a re-mesh,
        where the interpolated u is not): ũ = u, Δp̃ = ∇·ũ/Δt (∂p̃/∂n = 0, zero mean),
        u = ũ − Δt∇p̃ with the walls' values and the periodic constraints; p is left
        alone. Returns transfer.divergence_norms of u before and after."""
        from femvesicle.transfer import divergence_norms

        dt = self.cfg.time.dt
        before = divergence_norms(self.state.u)
        self.u_tilde.x.array[:] = self.state.u.x.array
        mode, self.pressure_update = self.pressure_update, "incremental"  # no μ∇·ũ term in p
        try:
            self.pressure_correction(dt)
        finally:
            self.pressure_update = mode
        self._update_u(dt)
        return {"before": before, "after": divergence_norms(self.state.u)}

    def advance(self, dt: float) -> dict:
        """One projection step n → n+1 (the three sub-steps); returns KSP iterations by sub-step."""
        self.tentative_velocity(dt)
        self.pressure_correction(dt)
        self.velocity_update(dt)
        self.phi_P.x.array[:] = self.state.phi.x.array  # Pⁿ of the next step
        return dict(self.iterations)

    # ------------------------------------------------------------ diagnostics
    def divergence_norm(self) -> float:
        """‖∇·u‖_L² of state.u."""
        comm = self.state.comm
        return math.sqrt(comm.allreduce(fem.assemble_scalar(self._div), op=MPI.SUM))

    def describe(self) -> str:
        return self.boundary.describe()

    def destroy(self) -> None:
        ops = (self._M_op,) if self._M_op is not self._M else ()
        for obj in (self._ksp_u, self._ksp_p, self._ksp_m, self._A_u, self._A_p, self._M, *ops,
                    self._b_u, self._x_u, self._b_p, self._x_p, self._b_m, self._x_m, self._x_rot):
            obj.destroy()
        self._mean_p.destroy()
        self._ptilde_mean.destroy()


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
        state, cfg: as FluidStep (physics.xi, interface.eps_phi).
        boundary: "box_shear" (default: no constraint on λ), "walls_periodic" or the
            FluidStep's ``boundary`` (share it: λ must be periodic with the fluid).
        delta: δ of |∇φ|_δ in P.
    """

    def __init__(self, state, cfg, boundary="box_shear", delta: float = forms.DELTA_N):
        self.state, self.cfg = state, cfg
        self.boundary = _boundary(state, boundary, default_gamma(cfg))
        bp = self._bp = self.boundary.constrained(state.V)  # λ's space (P1 or P2)
        a, L = inextensibility(state.V, state.phi, state.u, cfg.physics.xi,
                               cfg.interface.eps_phi, delta)
        self._a, self._L = fem.form(a), fem.form(L)
        self._A = bp.matrix(self._a)
        self._nullspace = bp.constants()
        self._A.setNullSpace(self._nullspace)
        self._A.setTransposeNullSpace(self._nullspace)
        self._b, self._x = bp.new_vector(), bp.new_vector()
        self._mean = _ZeroMean(bp, state.lam)
        self.accumulate = cfg.solver.lam_update == "accumulate"
        if self.accumulate:
            self._increment = fem.Function(state.V)
            self._inc_mean = _ZeroMean(bp, self._increment)
        amg = dict(AMG, **(AMG_3D if state.dim == 3 else {}))
        self._ksp = make_ksp(state.comm, "inextensibility_", amg, self._A)
        self.iterations = 0
        self.source_mean = 0.0  # |Σb|/‖b‖ of the last source before its mean was removed

    def advance(self, dt: float | None = None) -> int:
        """Solve for λⁿ⁺¹ (dt unused: Step 4 has no time derivative); returns KSP iterations."""
        bp = self._bp
        bp.matrix(self._a, A=self._A)
        bp.rhs(self._L, self._b)
        self.source_mean = self._mean.make_compatible(self._b)
        self._nullspace.remove(self._b)
        self.iterations = solve(self._ksp, self._b, self._x, "inextensibility")
        bp.finish(self._x)
        if self.accumulate:  # Uzawa: λ builds up until the stretching it answers is gone
            bp.copy(self._x, self._increment)
            self._inc_mean.shift()
            self.state.lam.x.array[:] += self._increment.x.array
        else:
            bp.copy(self._x, self.state.lam)
            self._mean.shift()
        return self.iterations

    def destroy(self) -> None:
        for obj in (self._ksp, self._A, self._b, self._x):
            obj.destroy()
        self._mean.destroy()
        if self.accumulate:
            self._inc_mean.destroy()
