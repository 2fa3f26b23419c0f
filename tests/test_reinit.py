"""The tail reinitialization of φ (interface.reinit_every, femvesicle/reinit.py)."""
import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle.forms import energy as E
from femvesicle.reinit import PHI_CORE, reinitialize_tails
from femvesicle.run import run
from femvesicle import config
from femvesicle.transfer import conserved

from helpers import setup

COMM = MPI.COMM_WORLD
COARSE = ["mesh.h_membrane=0.1", "mesh.h_bulk=0.25", "interface.eps_phi=0.1", "interface.eps_c=0.1"]


def tail_energy(st, eps) -> float:
    """The double-well part ∫f(φ)/ε: zero where φ = ±1, raised by lifted tails."""
    form = fem.form(E.f(st.phi) / eps * ufl.dx(domain=st.mesh))
    return COMM.allreduce(fem.assemble_scalar(form), op=MPI.SUM)


@pytest.mark.mpi
def test_reset_restores_lifted_tails_and_keeps_the_conserved_integrals():
    """A streak of lifted tails (φ = −0.975 instead of ≈ −1 over a region outside the
    vesicle, as the flow draws them out) is reset to the equilibrium profile: the streak's
    φ returns to the initial profile's (itself tanh(−d/(√2ε))), ∫φ and ∫ζ_φ c are as
    before the reset to 1e-12 (the streak's ∫φ goes back into the membrane layer), and the
    membrane core moves only by that conservation correction."""
    cfg, st, _ = setup(COARSE)
    eps = cfg.interface.eps_phi
    f = st.phi.x.array
    X = st.V.tabulate_dof_coordinates()
    clean = f.copy()
    E_clean = tail_energy(st, eps)
    streak = (X[:, 0] > 1.3) & (np.abs(X[:, 1]) < 0.3) & (f < -0.99)
    assert COMM.allreduce(int(streak.sum())) > 10
    f[streak] = -0.975
    st.phi.x.scatter_forward()
    E_lifted = tail_energy(st, eps)
    assert E_lifted - E_clean > 1e-3  # the test can fail: the streak is visible
    before = conserved(st, eps)
    res = reinitialize_tails(st, cfg)
    after = conserved(st, eps)
    for k in ("int_phi", "int_zeta_c"):
        assert abs(after[k] - before[k]) <= 1e-12 * max(abs(before[k]), 1.0), (k, before[k], after[k])
    assert np.abs(st.phi.x.array[streak] - clean[streak]).max(initial=0.0) < 1e-3
    core = np.abs(clean) < PHI_CORE - 0.05
    # only the conservation correction (α(1 − φ̂²), small) moves the core
    assert np.abs(st.phi.x.array[core] - clean[core]).max(initial=0.0) < 0.02
    assert res["max_change"] > 0.02


@pytest.mark.mpi
def test_run_loop_resets_on_multiples_of_reinit_every(shared_tmp):
    """interface.reinit_every = 0.02 with Δt = 0.01 to t = 0.06: resets at t = 0.02, 0.04, 0.06,
    logged; ∫φ conserved over the run as without resets."""
    cfg = config.load(overrides=COARSE + ["interface.reinit_every=0.02", "time.dt=0.01", "time.t_end=0.06",
                                          "output.every=2"])
    res = run(cfg, out=shared_tmp / "r", quiet=True)
    log = (shared_tmp / "r" / "run.log").read_text()
    assert [ln.split("reinit at t = ")[1].split(":")[0] for ln in log.splitlines() if "reinit at" in ln] == \
        ["0.02", "0.04", "0.06"]
    vol = [r["volume"] for r in res.rows]
    assert max(abs(v - vol[0]) for v in vol) <= 1e-10 * vol[0]


@pytest.mark.mpi
def test_step_after_a_reset_is_untested_and_the_next_reads_the_old_slope():
    """StepControl around a reset (``shift``): φ moves at a constant rate, so backward
    Euler is exact and every estimate is 0. The reset adds δ between two steps and the
    first step after it a relaxation jump ρ (what the scheme does with a reset profile),
    |ρ| = 50 × tol. That step is accepted without an estimate at half the proposed Δt,
    the next goes back to it, its estimate reads neither δ nor ρ, and the controller's
    state (a checkpoint) carries the pending untested step. Two untested steps never
    follow each other (with Δt/2 ≥ reinit_every every step would be). Shift alone, as before, estimates the relaxing step at 30 × tol
    (Δt/(Δt + Δt_old) |ρ|) and rejects it."""
    from femvesicle.solvers import Record
    from femvesicle.timestep import StepControl

    cfg, st, _ = setup(COARSE + ["time.dt='auto'", "physics.flow='shear'"])
    ctrl = StepControl(st, cfg)
    ctrl.start()
    n = st.V.dofmap.index_map.size_local
    X = st.V.tabulate_dof_coordinates()
    rate = 1e-3 * (1.0 + X[:, 0])  # a smooth, steady motion of φ
    rho = np.where(X[:, 1] > 0, 50 * cfg.time.tol, 0.0)
    assert COMM.allreduce(int((rho[:n] > 0).sum())) > 0

    class Steady:
        relax = None

        def advance(self, dt):
            st.phi.x.array[:] += dt * rate + (self.relax if self.relax is not None else 0.0)
            self.relax = None
            return Record()

    seen = []
    estimate = ctrl.error
    ctrl.error = lambda dt: seen.append(estimate(dt)) or seen[-1]
    stepper, dt = Steady(), 0.01
    for _ in range(3):
        assert ctrl.attempt(stepper, dt)[1] is None
        dt = ctrl.dt
    assert seen[:2] == [None, None] and seen[2] < 1e-9
    delta = np.where(np.abs(X[:, 0]) < 0.5, 0.05, 0.0)  # the reset
    st.phi.x.array[:] += delta
    ctrl.shift(delta[:n])
    assert ctrl.state_dict()["untested"]
    assert ctrl.dt == 0.5 * dt
    stepper.relax = rho
    # untested: no estimate read; taken shorter (as the run loop evens steps out to an
    # output time), the next Δt is still the one proposed before the reset
    assert ctrl.attempt(stepper, 0.3 * ctrl.dt)[1] is None
    assert len(seen) == 3 and ctrl.dt == dt and ctrl.rejected == 0
    assert not ctrl.state_dict()["untested"]
    ctrl.shift(0.0 * delta[:n])  # a reset right after the untested step: not untested again
    assert not ctrl.state_dict()["untested"] and ctrl.dt == dt
    assert ctrl.attempt(stepper, dt)[1] is None
    assert len(seen) == 4 and seen[3] < 1e-9, seen
