"""Δt set by accuracy: ``time.dt = "auto"`` (docs/coupled.md, "Adaptive Δt").

Each step is first order (backward Euler in φ and u). Its local error is estimated
from the step itself and the two before it, with no extra solve: with the linear
predictor x_p = xⁿ + (Δt/Δt_old)(xⁿ − xⁿ⁻¹),

    e ≈ Δt/(Δt + Δt_old) · (xⁿ⁺¹ − x_p)

(the backward-Euler error is −Δt²x''/2, the predictor's +Δt(Δt + Δt_old)x''/2).
The measure is err = max(‖e_φ‖∞, ‖e_u‖∞/U) / tol with U = max(γH, ‖u‖∞). A step
with err ≤ 1 is accepted and the next Δt is Δt·min(1.5, max(0.2, 0.8/√err)); one with
err > 1, a solver failure, non-finite fields, or (without shear) an energy increase
is rejected: the State and the stepper's history are restored, Δt shrinks, the
step is retried, and the log says why. Below time.dt_min the run stops with
SolverError.

The velocity. At Re < ``RE_ALGEBRAIC`` the mass term of the momentum equation is
negligible on every mesh scale (Re ℓ²/(μΔt) ≪ 1, docs/fluid.md), so u is an
algebraic variable of an index-1 system: it follows φ instantly, its error is that
of φ, and during the stiff start-up (the profile relaxing) its predictor
difference is a decaying transient, not an error (measured on shear_2d: 22 × tol
at Δt = 2·10⁻⁵ with φ's at 0.07, falling as Δt grew). As SUNDIALS IDA's
``suppressalg`` does for algebraic components, ‖e_u‖ is then computed and
reported (``last_u_error``) but not tested. Above it, u is tested from the second
solved velocity on.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle.forms import energy as E
from femvesicle.solvers import SolverError

log = logging.getLogger("femvesicle")

#: Below this Re the velocity is algebraic and left out of the error test (module docstring).
RE_ALGEBRAIC = 1e-2

#: Fields of the State a step changes (restored on rejection).
FIELDS = ("phi", "omega", "g", "c", "omega_c", "u", "p", "lam")


class Snapshot:
    """The arrays of the State's fields and of the stepper's ``history()`` Functions."""

    def __init__(self, state, stepper):
        self.funcs = [getattr(state, n) for n in FIELDS] + list(getattr(stepper, "history", lambda: [])())
        self.arrays = [f.x.array.copy() for f in self.funcs]

    def restore(self) -> None:
        for f, a in zip(self.funcs, self.arrays):
            f.x.array[:] = a


class EnergyMonitor:
    """F = Σ energy.terms + area penalty, with the State's ω (as diagnostics.csv's E_total)."""

    def __init__(self, state, cfg):
        i = cfg.interface
        t = E.terms(state.phi, state.omega, state.c, state.u, cfg.physics, i.eps_phi, i.eps_c)
        dx = ufl.dx(domain=state.mesh)
        self._F = fem.form((t["bending"] + t["surface"] + t["line"] + t["kinetic"]) * dx)
        self._S = fem.form(t["S"] * dx)
        self.state, self.M_s = state, cfg.physics.M_s

    def __call__(self) -> float:
        comm = self.state.comm
        F, S = (comm.allreduce(fem.assemble_scalar(f), op=MPI.SUM) for f in (self._F, self._S))
        return F + E.area_penalty(S, self.state.S0, self.M_s)


class StepControl:
    """The Δt of the next step and the decision on the last one (module docstring)."""

    def __init__(self, state, cfg):
        t = cfg.time
        self.auto, self.tol, self.dt_min, self.dt_max = t.auto, t.tol, t.dt_min, t.dt_max
        self.dt = t.first_dt
        self.state, self.cfg = state, cfg
        p = cfg.physics
        H = float(cfg.mesh.half_lengths[-1])
        self.U = abs(p.gamma) * H if p.flow == "shear" else 0.0
        self.test_u = p.Re >= RE_ALGEBRAIC
        self.last_u_error = float("nan")  # ‖e_u‖∞/U / tol of the last estimate
        self.energy = EnergyMonitor(state, cfg) if self.auto and p.flow != "shear" else None
        self._hist = []  # (φ, u, Δt) of the last two accepted steps, newest last
        self.accepted = self.rejected = 0

    def rebuild(self, state) -> None:
        """After re-meshing: the history lives on the old mesh, so the estimate restarts."""
        self.state = state
        if self.energy is not None:
            self.energy = EnergyMonitor(state, self.cfg)
        self._hist = []
        self.start()

    def _norm(self, a) -> float:
        return self.state.comm.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)

    def _owned(self):
        s = self.state
        return s.phi.x.array[:s.V.dofmap.index_map.size_local], \
            s.u.x.array[:s.Vu.dofmap.index_map.size_local * s.Vu.dofmap.index_map_bs]

    def error(self, dt: float) -> float | None:
        """The normalized error estimate of the step just taken; None without two earlier states."""
        if len(self._hist) < 2:
            return None
        (phi_nm, u_nm, _), (phi_n, u_n, dt_old) = self._hist
        w, r = dt / (dt + dt_old), dt / dt_old
        phi, u = self._owned()
        err = self._norm(w * (phi - phi_n - r * (phi_n - phi_nm))) / self.tol
        U = max(self.U, self._norm(u))
        if u_nm is not None and U > 0:
            self.last_u_error = self._norm(w * (u - u_n - r * (u_n - u_nm))) / U / self.tol
            if self.test_u:
                err = max(err, self.last_u_error)
        return err

    def _remember(self, dt: float, solved_u: bool) -> None:
        phi, u = self._owned()
        self._hist = (self._hist + [(phi.copy(), u.copy() if solved_u else None, dt)])[-2:]

    def start(self) -> None:
        """The State at t = 0 is the first history entry (its u is not a solved one)."""
        self._remember(float("nan"), solved_u=False)

    def attempt(self, stepper, dt: float):
        """Advance by dt; returns (Record, None) when accepted, (None, reason) when
        rejected (State restored). Fixed Δt: a failure raises as before."""
        if not self.auto:
            return stepper.advance(dt), None
        snap = Snapshot(self.state, stepper)
        E0 = self.energy() if self.energy is not None else None
        try:
            rec = stepper.advance(dt)
            reason = None if self.state.all_finite() else "non-finite fields"
        except SolverError as e:
            rec, reason = None, f"solver failed ({e})"
        err = None
        if reason is None:
            err = self.error(dt)
            if err is not None and err > 1.0:
                reason = f"error estimate {err:.3g} × tol"
            elif E0 is not None:
                E1 = self.energy()
                if E1 > E0 + 1e-10 * abs(E0):
                    reason = f"energy increased by {E1 - E0:.3g} without shear"
        if reason is not None:
            snap.restore()
            self.rejected += 1
            factor = 0.5 if err is None or err <= 1.0 else max(0.2, 0.8 / math.sqrt(err))
            new = dt * factor
            if new < self.dt_min * (1 - 1e-12):
                raise SolverError(f"step at t = {self.state.t:.6g} rejected ({reason}) and dt = {new:.3g} "
                                  f"would fall below time.dt_min = {self.dt_min:g}")
            log.info("step rejected at t = %.6g, dt = %.3g: %s; retrying with dt = %.3g",
                     self.state.t, dt, reason, new)
            self.dt = new
            return None, reason
        self.accepted += 1
        grow = 1.5 if err is None else min(1.5, max(0.2, 0.8 / math.sqrt(max(err, 1e-12))))
        self._remember(dt, solved_u=True)
        self.dt = min(self.dt_max, max(self.dt_min, dt * grow))
        return rec, None
