"""Δt set by accuracy: ``time.dt = "auto"`` (docs/coupled.md, "Adaptive Δt").

Each step is first order (backward Euler in φ and u). Its local error is estimated
from the step itself and the two before it, with no extra solve: with the linear
predictor x_p = xⁿ + (Δt/Δt_old)(xⁿ − xⁿ⁻¹),

    e ≈ Δt/(Δt + Δt_old) · (xⁿ⁺¹ − x_p)

(the backward-Euler error is −Δt²x''/2, the predictor's +Δt(Δt + Δt_old)x''/2).
The measure is err = max(‖e_φ‖∞, ‖(1 − φ²)² e_c‖∞, ‖e_u‖∞/U) / tol with U = max(γH, ‖u‖∞).
The weight of c is the stop test's (femvesicle.coupled, ``_change_measure``): ζ(φ)/ζ(0) on
the equilibrium profile, so c counts on the membrane, where it acts, and not in the bulk,
where it is a δ-regularized Cahn–Hilliard that carries nothing. Why c at all: where the
domains move along a membrane that keeps its shape (tank treading carrying a domain,
phase treading, a fixed membrane) the φ estimate is near zero and would let Δt grow to
dt_max whatever the domain boundaries do. A step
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

After a reset (``interface.reinit_every``, ``shift``). The reset moves φ between two
steps; the history is shifted by the same amount, so the predictor does not read it as
motion. But the reset profile is not a solution of the scheme, and the first step after
it relaxes it. The estimate of that step measures the relaxation, whose size hardly
depends on Δt. On the V2 d₂ = 0.7 case (ε = 0.1, reset every 0.05) the first estimate
after a reset was 1.34–1.51 × tol, and 1.0–1.05 × tol again at 0.5–0.64 × the Δt. That
made 4 rejections every 0.1 shear time: 1,404 rejected against 4,633 accepted to t = 40.
So the first step after a reset is accepted without an estimate, at half the Δt the
estimate had chosen (not below dt_min; the relaxation then ends as accurately as the
rejections made it), and the next step goes back to that Δt. Never twice in a row:
a reset right after the untested step is tested as before (with Δt/2 ≥ reinit_every
every step would otherwise go untested). The history is re-seeded (``_reseed``):
the state the step reached, and that state moved back by Δt along the slope of the
last step before the reset. The next step is tested as usual, and its predictor reads
neither the reset nor the relaxation. Measured on that case to t = 3 (docs/implicit.md):
198 attempts against 380, θ and E_bend as close to a tol/4 run as before.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle.forms import energy as E
from femvesicle.solvers import SolverError, StepInterrupted

log = logging.getLogger("femvesicle")

#: Below this Re the velocity is algebraic and left out of the error test (module docstring).
RE_ALGEBRAIC = 1e-2

#: The untested step after a reset takes this fraction of the proposed Δt (module
#: docstring). Why a half: at the full Δt (V2 d₂ = 0.7, ε = 0.1, to t = 3) E_bend(3) was
#: 0.33 % above a run at tol/4, against 0.02 % with the rejections; at a half, 0.02 %,
#: and the factor 2 keeps the anderson LU (solver.coupled, ANDERSON_DT_FACTOR).
UNTESTED_DT = 0.5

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
        self.last_c_error = float("nan")  # ‖(1 − φ²)² e_c‖∞ / tol of the last estimate
        self.last_phi_error = float("nan")  # ‖e_φ‖∞ / tol of the last estimate
        self.energy = EnergyMonitor(state, cfg) if self.auto and p.flow != "shear" else None
        self._hist = []  # (φ, c, u, Δt) of the last two accepted steps, newest last
        self.accepted = self.rejected = 0
        self._warned = False
        self._untested = False  # the next step follows a reset: accepted without an estimate, at UNTESTED_DT
        self._reseeded = False  # the last accepted step was that untested one
        self._resume_dt = None  # the Δt proposed before the reset, taken back after the untested step

    def rebuild(self, state) -> None:
        """After re-meshing: the history lives on the old mesh, so the estimate restarts."""
        self.state = state
        if self.energy is not None:
            self.energy = EnergyMonitor(state, self.cfg)
        self._hist = []
        self.start()

    def shift(self, delta_phi, delta_c=None) -> None:
        """φ (and c) were changed between steps by delta_phi (delta_c) (owned dofs; the tail
        reinitialization, whose conservation fix moves c): add them to the history too, so
        that the predictor sees the steps' own changes only, and take the next step untested
        (module docstring, "After a reset")."""
        dc = 0.0 if delta_c is None else delta_c
        self._hist = [(phi + delta_phi, None if c is None else c + dc, u, dt) for phi, c, u, dt in self._hist]
        # not twice in a row: with Δt/2 ≥ reinit_every every step would be untested
        self._untested = len(self._hist) == 2 and not self._reseeded
        if self._untested:
            self._resume_dt = self.dt
            self.dt = max(self.dt_min, self.dt * UNTESTED_DT)

    def _norm(self, a) -> float:
        return self.state.comm.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)

    def _owned(self):
        s = self.state
        n = s.V.dofmap.index_map.size_local
        return s.phi.x.array[:n], s.c.x.array[:n], \
            s.u.x.array[:s.Vu.dofmap.index_map.size_local * s.Vu.dofmap.index_map_bs]

    def error(self, dt: float) -> float | None:
        """The normalized error estimate of the step just taken; None without two earlier states."""
        if len(self._hist) < 2:
            return None
        (phi_nm, c_nm, u_nm, _), (phi_n, c_n, u_n, dt_old) = self._hist
        w, r = dt / (dt + dt_old), dt / dt_old
        phi, c, u = self._owned()
        err = self.last_phi_error = self._norm(w * (phi - phi_n - r * (phi_n - phi_nm))) / self.tol
        self._last_parts = {"phi": err}
        if c_nm is not None and c_n is not None:
            self.last_c_error = self._norm((1.0 - phi**2) ** 2 * w * (c - c_n - r * (c_n - c_nm))) / self.tol
            err = max(err, self.last_c_error)
            self._last_parts["c"] = self.last_c_error
        U = max(self.U, self._norm(u))
        if u_nm is not None and U > 0:
            self.last_u_error = self._norm(w * (u - u_n - r * (u_n - u_nm))) / U / self.tol
            if self.test_u:
                err = max(err, self.last_u_error)
                self._last_parts["u"] = self.last_u_error
        return err

    def _parts(self) -> str:
        """Which field set the last estimate: the parts it was made of, each / tol."""
        return ", ".join(f"{k} {v:.3g}" for k, v in getattr(self, "_last_parts", {}).items())

    def _reseed(self, dt: float) -> None:
        """The history after the untested step that follows a reset: the state it reached
        and, before it, that state moved back by Δt along the slope of the last step
        before the reset, so the next estimate sees neither the reset nor the relaxation
        it set off (module docstring)."""
        (phi_a, c_a, u_a, _), (phi_b, c_b, u_b, dt_b) = self._hist
        phi, c, u = self._owned()
        r = dt / dt_b
        back_u = None if u_a is None or u_b is None else u - r * (u_b - u_a)
        back_c = None if c_a is None or c_b is None else c - r * (c_b - c_a)
        self._hist = [(phi - r * (phi_b - phi_a), back_c, back_u, dt_b), (phi.copy(), c.copy(), u.copy(), dt)]
        self._untested, self._reseeded, self._resume_dt = False, True, None

    def _remember(self, dt: float, solved_u: bool) -> None:
        phi, c, u = self._owned()
        self._hist = (self._hist + [(phi.copy(), c.copy(), u.copy() if solved_u else None, dt)])[-2:]

    def start(self) -> None:
        """Start (or restart after re-meshing) the estimate: the history begins with the
        first solved state. The initial state is not part of it: its profile, ω and u are
        not a solution of the scheme, and the first step's change is an initial layer
        (the stiff modes relaxing in one backward-Euler step), not a truncation error;
        measured on shear_2d at Ca = 0.01, it alone made the second step's estimate
        5.9 × tol at Δt = 1.5e-5."""
        self._hist = []
        self._untested = self._reseeded = False
        self._resume_dt = None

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
        except StepInterrupted:
            snap.restore()  # no trace of the abandoned step
            raise
        err = None
        if reason is None:
            err = None if self._untested else self.error(dt)  # (the energy test stays)
            if err is not None and err > 1.0 and dt > self.dt_min * (1 + 1e-12):
                reason = f"error estimate {err:.3g} × tol ({self._parts()})"
            elif err is not None and err > 1.0 and not self._warned:
                self._warned = True
                log.warning("t = %.6g: error estimate %.3g × tol at dt = time.dt_min = %g; accepted (lower "
                            "time.dt_min or raise time.tol if this persists)", self.state.t, err, dt)
            elif E0 is not None:
                E1 = self.energy()
                if E1 > E0 + 1e-10 * abs(E0):
                    reason = f"energy increased by {E1 - E0:.3g} without shear"
        if reason is not None:
            snap.restore()
            self.rejected += 1
            factor = 0.5 if err is None or err <= 1.0 else max(0.2, 0.8 / math.sqrt(err))
            new = dt * factor
            if dt <= self.dt_min * (1 + 1e-12):
                raise SolverError(f"step at t = {self.state.t:.6g} failed at dt = time.dt_min = {self.dt_min:g} "
                                  f"({reason})")
            new = max(new, self.dt_min)
            log.info("step rejected at t = %.6g, dt = %.3g: %s; retrying with dt = %.3g",
                     self.state.t, dt, reason, new)
            self._resume_dt = None  # (an untested step that failed: grow from the Δt that worked)
            self.dt = new
            return None, reason
        self.accepted += 1
        grow = 1.5 if err is None else min(1.5, max(0.2, 0.8 / math.sqrt(max(err, 1e-12))))
        new = dt * grow
        if self._untested:  # after a reset: back to the Δt proposed before it, the history re-seeded
            log.debug("t = %.6g: the step after the reset accepted without an estimate (dt = %.3g)",
                      self.state.t, dt)
            new = self._resume_dt if self._resume_dt is not None else dt / UNTESTED_DT
            self._reseed(dt)
        else:
            self._remember(dt, solved_u=True)
            self._reseeded = False
        self.dt = min(self.dt_max, max(self.dt_min, new))
        if err is not None and err <= 1.0:
            self._warned = False
        return rec, None

    # ------------------------------------------------------------ checkpoints (issue 13)
    def state_dict(self) -> dict:
        """What a checkpoint keeps of the controller (JSON): Δt of the next step, the counters,
        the last u error and, per predictor-history entry, its Δt and whether it has a solved
        u and a c. The entries' φ, c and u arrays are :meth:`history_functions`."""
        return {"auto": bool(self.auto), "dt": float(self.dt), "accepted": int(self.accepted),
                "rejected": int(self.rejected), "last_u_error": float(self.last_u_error),
                "warned": bool(getattr(self, "_warned", False)), "untested": bool(self._untested),
                "reseeded": bool(self._reseeded), "resume_dt": self._resume_dt,
                "hist": [{"dt": float(dt), "u": u is not None, "c": c is not None} for _, c, u, dt in self._hist]}

    def history_functions(self) -> dict:
        """The predictor history (owned dofs of the current partition) as Functions on the
        State's V and Vu, named ``control_phi_<i>`` / ``control_c_<i>`` / ``control_u_<i>``: stored with the
        checkpoint, they make the error estimate after a resume the unbroken run's, on any
        number of ranks. Empty with a fixed Δt (no estimate)."""
        if not self.auto:
            return {}
        from dolfinx import fem

        s, out = self.state, {}
        for i, (phi, c, u, _) in enumerate(self._hist):
            for name, arr, V in (("phi", phi, s.V), ("c", c, s.V), ("u", u, s.Vu)):
                if arr is None:
                    continue
                f = fem.Function(V, name=f"control_{name}_{i}")
                f.x.array[: len(arr)] = arr
                f.x.scatter_forward()
                out[f.name] = f
        return out

    def load_state_dict(self, d: dict, functions: dict | None = None) -> None:
        """Take back :meth:`state_dict` (and :meth:`history_functions`, on the current State's
        spaces). Without the history functions (or a fixed Δt) the estimate restarts from the
        current State as after a re-mesh: the first two steps are then accepted untested.
        A checkpoint without ``control_c_<i>`` (written before c was in the estimate) restores
        φ and u; c joins the estimate once two new steps are in the history."""
        self.dt = float(d["dt"])
        self.accepted, self.rejected = int(d["accepted"]), int(d["rejected"])
        self.last_u_error = float(d.get("last_u_error", float("nan")))
        self._warned = bool(d.get("warned", False))
        self._untested = bool(d.get("untested", False))
        self._reseeded = bool(d.get("reseeded", False))
        self._resume_dt = d.get("resume_dt")
        functions = functions or {}
        hist = []
        for i, e in enumerate(d.get("hist", [])):
            f_phi, f_u = functions.get(f"control_phi_{i}"), functions.get(f"control_u_{i}")
            f_c = functions.get(f"control_c_{i}") if e.get("c", False) else None
            if f_phi is None or (e["u"] and f_u is None) or (e.get("c", False) and f_c is None):
                hist = None
                break
            n_phi = self.state.V.dofmap.index_map.size_local
            im = self.state.Vu.dofmap.index_map
            hist.append((f_phi.x.array[:n_phi].copy(),
                         f_c.x.array[:n_phi].copy() if f_c is not None else None,
                         f_u.x.array[: im.size_local * self.state.Vu.dofmap.index_map_bs].copy() if e["u"] else None,
                         float(e["dt"])))
        if hist is None or not hist:
            self._hist = []
            self.start()
        else:
            self._hist = hist
