"""The implicitly coupled step (solver.coupling = "implicit", femvesicle.coupled) and the
adaptive time step (time.dt = "auto", femvesicle.timestep). Numbers measured are in
docs/coupled.md."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle import config
from femvesicle.coupled import ImplicitCoupled
from femvesicle.initial import set_omega
from femvesicle.forms import energy as E
from femvesicle.forms.coupled import FIELDS
from femvesicle.io import read_csv
from femvesicle.run import run
from femvesicle.solvers import SolverError
from femvesicle.timestep import EnergyMonitor, StepControl
from helpers import assert_same_columns, run_on_all_ranks_and_one, setup

COMM = MPI.COMM_WORLD
#: the main job's coarse 2D vesicle (h = ε = 0.1): a few tenths of a second per step
COARSE = ["mesh.h_membrane=0.1", "mesh.h_bulk=0.25", "interface.eps_phi=0.1", "interface.eps_c=0.1",
          "composition.a_ld=0.7", "solver.coupling='implicit'"]


def coupled(extra=()):
    cfg, st, _ = setup(COARSE + list(extra))
    return cfg, st, ImplicitCoupled(st, cfg)


def integral(st, expr) -> float:
    return COMM.allreduce(fem.assemble_scalar(fem.form(expr * ufl.dx(domain=st.mesh))), op=MPI.SUM)


def surface_mass(st, cfg):
    """ζ(φ)c: its integral is what the composition rows conserve."""
    from femvesicle.forms.energy import zeta

    return zeta(st.phi, cfg.interface.eps_phi) * st.c


def mass_scale(st, cfg) -> float:
    """∫ζ(φ)|c|: the scale of ∫ζ(φ)c (which is ~0 for a_ld = 0.5)."""
    from femvesicle.forms.energy import zeta

    return integral(st, zeta(st.phi, cfg.interface.eps_phi) * abs(st.c))


def block(A, rows, cols):
    return A.createSubMatrix(rows, cols)


def field_is(W, name):
    """Owned W dofs of one field, in the collapsed space's order (the same basis order for
    fields of the same element)."""
    from petsc4py import PETSc

    k = FIELDS.index(name)
    Vk, m = W.sub(k).collapse()
    bs = Vk.dofmap.index_map_bs
    m = np.asarray(m)[: Vk.dofmap.index_map.size_local * bs]
    start = W.dofmap.index_map.local_range[0]
    return PETSc.IS().createGeneral((m + start).astype(PETSc.IntType), comm=W.mesh.comm), Vk


@pytest.mark.parametrize("boundary, vdeg", [("box_shear", 2), ("walls_periodic", 2), ("walls_periodic", 1)])
def test_coupling_blocks_cancel_in_the_energy_law(boundary, vdeg):
    """The φ transport by u and the membrane force on u are one form with its arguments
    exchanged: in the Jacobian A_φu = −Δt A_ugᵀ exactly (the φ row is multiplied by Δt);
    so are the c transport and the composition force: A_cu = −Δt A_uω_cᵀ; and the λ
    column of the momentum is the transpose of the λ row's u part: A_uλ = A_λuᵀ. With u in
    P1 (vdeg 1) the p̂ block is the Brezzi–Pitkäranta term: symmetric and negative
    definite off the pinned dof, so the continuity row tested with p̂ only dissipates."""
    cfg, st, step = coupled(["physics.flow='shear'", f"physics.boundary='{boundary}'",
                             f"mesh.velocity_degree={vdeg}"])
    dt = 0.02
    step.dt.value = dt
    step.system.gather(step.w)  # the Jacobian at the State
    step.system.assemble_matrix()
    A, W = step.system.A, step.W
    (iu, _), (iphi, Vphi), (ig, Vg), (ilam, _) = (field_is(W, n) for n in ("u", "phi", "g", "lam"))
    assert np.allclose(Vphi.tabulate_dof_coordinates(), Vg.tabulate_dof_coordinates())
    A_phiu, A_ug = block(A, iphi, iu), block(A, iu, ig)
    D = A_ug.copy()
    D.transpose()
    D.scale(-dt)
    D.axpy(-1.0, A_phiu)
    assert D.norm() <= 1e-12 * A_phiu.norm(), D.norm() / A_phiu.norm()
    (ic, Vc), (iwc, Vwc) = (field_is(W, n) for n in ("c", "omega_c"))
    assert np.allclose(Vc.tabulate_dof_coordinates(), Vwc.tabulate_dof_coordinates())
    A_cu, A_uwc = block(A, ic, iu), block(A, iu, iwc)
    assert A_cu.norm() > 0
    D = A_uwc.copy()
    D.transpose()
    D.scale(-dt)
    D.axpy(-1.0, A_cu)
    assert D.norm() <= 1e-12 * A_cu.norm(), D.norm() / A_cu.norm()
    A_ulam, A_lamu = block(A, iu, ilam), block(A, ilam, iu)
    D = A_lamu.copy()
    D.transpose()
    D.axpy(-1.0, A_ulam)
    assert D.norm() <= 1e-12 * A_ulam.norm()
    ip, _ = field_is(W, "p")
    A_pp = block(A, ip, ip)
    d = A_pp.getDiagonal()
    free = d.array < 0  # the pinned p̂ dof (and MPC slaves) have a unit diagonal
    if vdeg == 2:  # Taylor–Hood: no p̂ block besides the constraint rows
        assert not COMM.allreduce(bool(free.any()), op=MPI.LOR)
    else:
        D = A_pp.copy()
        D.transpose()
        D.axpy(-1.0, A_pp)
        assert D.norm() <= 1e-12 * A_pp.norm()
        x = d.duplicate()
        x.array[:] = np.where(free, np.sin(np.arange(free.size) + 7.0 * COMM.rank), 0.0)
        y = d.duplicate()
        A_pp.mult(x, y)
        assert COMM.allreduce(bool(free.sum() > 0), op=MPI.LOR)
        assert x.dot(y) < 0, x.dot(y)
    step.destroy()


@pytest.mark.parametrize("Ca, dt, vdeg", [(Ca, dt, 2) for Ca in (0.01, 36.0) for dt in (0.01, 0.05)]
                         + [(0.01, 0.05, 1), (36.0, 0.05, 1)])
def test_quiescent_energy_never_increases(Ca, dt, vdeg):
    """Walls at rest: F (diagnostics' E_total) is non-increasing at every step at Δt far
    above the split scheme's capillary limit (0.5 h/Cs = 1.9e-3 here) and at a Ca where its
    bending limit is far lower still; ∫φ and ∫ζ(φ)c are conserved and the area held. ω starts as the
    discrete one of φ⁰ (the L² projection): the analytic initial ω (initial.set_omega's
    default) has a different bending energy (+7 % here), which the first step replaces.
    vdeg 1: u in P1 with the pressure stabilization, the same law."""
    cfg, st, step = coupled(["physics.flow='quiescent'", f"physics.Ca={Ca}", f"mesh.velocity_degree={vdeg}"])
    set_omega(st, cfg, method="projection")
    energy = EnergyMonitor(st, cfg)
    phi0, S0, m0 = integral(st, st.phi), st.S0, integral(st, surface_mass(st, cfg))
    F = [energy()]
    for _ in range(6):
        step.advance(dt)
        F.append(energy())
    F = np.array(F)
    assert np.diff(F).max() <= 1e-12 * abs(F[0]), np.diff(F)
    assert abs(integral(st, st.phi) - phi0) <= 1e-10 * abs(phi0)
    # ∫ζ(φ)c to round-off: the iteration keeps it only to its tolerance (a chord update to
    # (J − P)δ: 1.1e-8 relative here without it), the shift of c after it restores it
    assert abs(integral(st, surface_mass(st, cfg)) - m0) <= 1e-12 * mass_scale(st, cfg)
    assert abs(step.area() / S0 - 1) < 1e-5
    step.destroy()


def test_quiescent_energy_with_saturated_heterogeneous_laws():
    """The energy law where the saturation of κ(c) acts: κ_B = 0.65, Ca = 0.1, walls at rest,
    Δt = 0.05, physics.c_saturation = 0.1. The bending drive puts c above 1 at the tips, on
    the saturated branch, whose convex part enters through κ'(cⁿ) as the paper's Step 2 takes
    it; F is still non-increasing at every step here (docs/choices.md)."""
    cfg, st, step = coupled(["physics.flow='quiescent'", "physics.Ca=0.1", "physics.kappa_B=0.65",
                             "physics.c_saturation=0.1", "mesh.velocity_degree=1"])
    set_omega(st, cfg, method="projection")
    energy = EnergyMonitor(st, cfg)
    F, c_max = [energy()], []
    for _ in range(8):
        step.advance(0.05)
        st.step, st.t = st.step + 1, st.t + 0.05
        F.append(energy())
        c_max.append(COMM.allreduce(float(st.c.x.array[np.abs(st.phi.x.array) < 0.9].max(initial=-np.inf)),
                                    op=MPI.MAX))
    step.destroy()
    assert np.diff(F).max() <= 1e-12 * abs(F[0]), np.diff(F)
    assert max(c_max) > 1.05, c_max  # the saturated branch is reached


LOG_WELL = ["physics.c_potential='log'", "physics.c_saturation=0", "interface.c_well='implicit'"]
#: Δt of the quiescent log-well test: at 0.01 its first step diverges, and Δt doubling from
#: 0.002 diverges at 0.008 (docs/choices.md, "The log well": a limit of Newton with it)
DT_LOG = (0.002,) * 8


#: the 2D analogue of V3 (configs/v3_small.toml in 2D: the ellipse (1, 0.565), ε = 0.1, u in
#: P1, the area by the penalty), without h_membrane: 0.2 (2ε) or 0.1 (ε) per test
V3_2D = ["mesh.dim=2", "mesh.half_lengths=[2.0,2.0]", "vesicle.shape='ellipse'", "vesicle.axes=[1.0,0.565]",
         "interface.eps_phi=0.1", "interface.eps_c=0.1", "mesh.h_bulk=1.0", "mesh.band_width=0.25",
         "mesh.velocity_degree=1", "solver.area='penalty'"]


def v3_2d_state(extra):
    """(cfg, State, mesh and facets) of the 2D V3 analogue with the overrides ``extra``."""
    from femvesicle.initial import initial_state
    from femvesicle.meshes.box import mesh_from_config
    cfg = config.load(Path(__file__).resolve().parent.parent / "configs" / "v3_small.toml", [*V3_2D, *extra])
    msh, _, facets = mesh_from_config(COMM, cfg)
    return cfg, initial_state(msh, facets, cfg), (msh, facets)


def v3_2d_steps(extra, steps, dt=2e-4):
    """(cfg, State) after ``steps`` coupled steps of length dt of the 2D V3 analogue."""
    cfg, st, _ = v3_2d_state(extra)
    step = ImplicitCoupled(st, cfg)
    try:
        for _ in range(steps):
            step.advance(dt)
            st.step, st.t = st.step + 1, st.t + dt
    finally:
        step.destroy()
    return cfg, st


def test_quiescent_energy_with_the_log_well():
    """The energy law with the log well (physics.c_potential = "log", f'(c) at the new c:
    interface.c_well = "implicit"): κ_B = 0.65, Ca = 0.1, walls at rest, Δt = 0.002 (``DT_LOG``), the
    paper's linear laws. F is non-increasing at every step, ∫ζ(φ)c is conserved, and c on the
    membrane stays within the well's bound 1/c* (1.044) up to its stiff continuation (the
    double well with saturated laws puts it above 1.05 at Δt = 0.05: the test above)."""
    cfg, st, step = coupled(["physics.flow='quiescent'", "physics.Ca=0.1", "physics.kappa_B=0.65",
                             "mesh.velocity_degree=1", *LOG_WELL])
    set_omega(st, cfg, method="projection")
    energy = EnergyMonitor(st, cfg)
    m0 = integral(st, surface_mass(st, cfg))
    F, c_max = [energy()], []
    for dt in DT_LOG:
        step.advance(dt)
        st.step, st.t = st.step + 1, st.t + dt
        F.append(energy())
        c_max.append(COMM.allreduce(float(np.abs(st.c.x.array[np.abs(st.phi.x.array) < 0.9]).max(initial=0.0)),
                                    op=MPI.MAX))
    step.destroy()
    assert np.diff(F).max() <= 1e-12 * abs(F[0]), np.diff(F)
    assert abs(integral(st, surface_mass(st, cfg)) - m0) <= 1e-12 * mass_scale(st, cfg)
    bound = 1 / E.log_well_constants(0.5)[0]
    assert max(c_max) <= bound + 0.02, (c_max, bound)


def test_log_well_holds_c_where_the_double_well_lets_it_run():
    """Section 4.1's parameters at Ca = 0.035 on the 2D V3 analogue (h = ε = 0.1), 40 steps
    of 2·10⁻⁴ in shear. With the log well c stays within 1.1 on the membrane and in the outer
    profile 0.9 < |φ| < 0.99 (measured 1.07) and within 1.2 everywhere (1.13), while with the
    double well and saturated κ(c), σ(c) the first step of the same length diverges (at
    10⁻⁴ it runs, and c reaches −1.8 on the membrane and −2.2 in the outer profile:
    docs/choices.md, "The log well")."""
    def c_sizes(extra, steps):
        _, st = v3_2d_steps(["mesh.h_membrane=0.1", "physics.Ca=0.035", *extra], steps)
        phi, c = st.phi.x.array, st.c.x.array
        outer = (np.abs(phi) > 0.9) & (np.abs(phi) < 0.99)
        big = lambda a: COMM.allreduce(float(np.abs(a).max(initial=0.0)), op=MPI.MAX)  # noqa: E731
        return big(c[np.abs(phi) < 0.9]), big(c[outer]), big(c)

    membrane, outer, everywhere = c_sizes(LOG_WELL, 40)
    assert membrane <= 1.1 and outer <= 1.1 and everywhere <= 1.2, (membrane, outer, everywhere)
    with pytest.raises(SolverError, match="diverged"):  # the double well, saturated laws, the same Δt
        c_sizes(["physics.c_saturation=0.1"], 1)


def test_log_well_iterates_need_the_clip(monkeypatch):
    """The clip of the iterate's c (coupled._clip_c, at 1/c* + energy.LOG_CLIP_MARGIN) is what
    lets the first step at Ca = 0.035 converge: without it (a margin of 10³) Newton diverges."""
    from femvesicle.initial import initial_state
    cfg, _, (msh, facets) = v3_2d_state(["mesh.h_membrane=0.1", "physics.Ca=0.035", *LOG_WELL])
    for margin, converges in ((1e3, False), (E.LOG_CLIP_MARGIN, True)):
        monkeypatch.setattr(E, "LOG_CLIP_MARGIN", margin)
        st = initial_state(msh, facets, cfg)
        step = ImplicitCoupled(st, cfg)
        try:
            if converges:
                step.advance(2e-4)
            else:
                with pytest.raises(SolverError, match="diverged"):
                    step.advance(2e-4)
        finally:
            step.destroy()


def test_area_held_in_shear_and_penalty_shrinks_it():
    """In shear the multiplier holds S to first order (|S/S₀ − 1| ~ 1e-6); the penalty alone
    lets surface tension shrink it toward −Cs/M_s = −1.35 %."""
    out = {}
    for area in ("multiplier", "penalty"):
        cfg, st, step = coupled(["physics.flow='shear'", "physics.boundary='walls_periodic'",
                                 f"solver.area='{area}'"])
        for _ in range(5):
            step.advance(0.01)
        out[area] = step.area() / st.S0 - 1
        step.destroy()
    assert abs(out["multiplier"]) < 2e-5, out
    assert out["penalty"] < -1e-3, out


@pytest.mark.mpi
@pytest.mark.parametrize("vdeg", [2, 1])
def test_same_diagnostics_on_any_number_of_ranks(shared_tmp, vdeg):
    cfg = config.load(overrides=COARSE + ["physics.flow='shear'", "physics.boundary='walls_periodic'",
                                          "time.dt=0.02", "time.t_end=0.1", "output.every=1",
                                          f"mesh.velocity_degree={vdeg}"])
    a, b = run_on_all_ranks_and_one(cfg, shared_tmp)
    assert len(a["t"]) == 6
    assert_same_columns(a, b, 1e-8)


class _FailOnce:
    """A stepper that scribbles on the State and raises on its first step."""

    def __init__(self, inner, state):
        self.inner, self.state, self.failed = inner, state, False

    def history(self):
        return self.inner.history()

    def advance(self, dt):
        if not self.failed:
            self.failed = True
            self.state.phi.x.array[:] += 0.1
            raise SolverError("injected")
        return self.inner.advance(dt)


def test_rejected_step_leaves_no_trace():
    """A failed attempt restores the State bit for bit and shrinks Δt; the retry is accepted."""
    cfg, st, step = coupled(["physics.flow='shear'", "physics.boundary='walls_periodic'", "time.dt='auto'",
                             "time.dt_min=1e-4"])
    ctrl = StepControl(st, cfg)
    ctrl.start()
    before = {n: getattr(st, n).x.array.copy() for n in ("phi", "omega", "g", "c", "u", "p", "lam")}
    flaky = _FailOnce(step, st)
    rec, reason = ctrl.attempt(flaky, 4e-4)
    assert rec is None and "injected" in reason and ctrl.dt == pytest.approx(2e-4)
    for n, a in before.items():
        assert np.array_equal(getattr(st, n).x.array, a), n
    rec, reason = ctrl.attempt(flaky, ctrl.dt)
    assert reason is None and rec.iterations > 0
    step.destroy()


def test_error_estimate_reads_c_on_the_membrane_only():
    """φ held and c moving (a domain carried along a membrane that keeps its shape): the
    estimate must see c, weighted by (1 − φ²)² as the stop test. Three steps of a steady
    motion of c (backward Euler exact, estimate 0); then a jump of 50 × tol in c only where
    |φ| > 0.999 (weight < 4·10⁻⁶): accepted; then the same jump where the weight is > 0.5:
    rejected, with the estimate Δt/(Δt + Δt_old) max|(1 − φ²)² jump| / tol, and the State
    restored. (With φ alone in the estimate every one of these steps reads 0.)"""
    from femvesicle.solvers import Record

    cfg, st, _ = setup(COARSE + ["time.dt='auto'", "physics.flow='shear'"])
    ctrl = StepControl(st, cfg)
    ctrl.start()
    n = st.V.dofmap.index_map.size_local
    X = st.V.tabulate_dof_coordinates()
    weight = (1.0 - st.phi.x.array**2) ** 2
    on, off = weight > 0.5, np.abs(st.phi.x.array) > 0.999
    assert COMM.allreduce(int(on[:n].sum())) > 0 and COMM.allreduce(int(off[:n].sum())) > 0
    rate = 1e-2 * (1.0 + X[:, 0])

    class Carried:
        jump = None

        def advance(self, dt):
            st.c.x.array[:] += dt * rate + (self.jump if self.jump is not None else 0.0)
            self.jump = None
            return Record()

    stepper, dt = Carried(), 0.01
    for _ in range(3):
        assert ctrl.attempt(stepper, dt)[1] is None
        dt = ctrl.dt
    assert ctrl.last_c_error < 1e-9
    stepper.jump = np.where(off, 50 * cfg.time.tol, 0.0)
    assert ctrl.attempt(stepper, dt)[1] is None and ctrl.last_c_error < 1e-3
    dt_old, dt = dt, ctrl.dt
    before = st.c.x.array.copy()
    jump = np.where(on, 50 * cfg.time.tol, 0.0)
    stepper.jump = jump
    rec, reason = ctrl.attempt(stepper, dt)
    expected = dt / (dt + dt_old) * COMM.allreduce(float((weight * jump)[:n].max()), op=MPI.MAX) / cfg.time.tol
    assert rec is None and "error estimate" in reason
    assert ctrl.last_c_error == pytest.approx(expected, rel=1e-9) and expected > 10
    assert f"c {ctrl.last_c_error:.3g}" in reason and ctrl.last_phi_error < 1e-3  # the log names c
    assert np.array_equal(st.c.x.array, before)


def test_diverging_newton_stops_before_a_meaningless_factorization():
    """The library defaults at ε = h = 0.05, first step from the profile (docs/implicit.md,
    "Known failure"): Newton's updates go 8.9e-3, 0.71, 0.34, 0.37, 0.16, 3.8, 19, 4.6e3 and
    MUMPS then fails with INFOG(1) = −9 after 84 s, raising ICNTL(14) for the rest of the run.
    The step must end as diverged at the first update above DIVERGED_UPDATE, with the State
    untouched and ICNTL(14) at its default."""
    from petsc4py import PETSc

    from femvesicle import coupled as C

    cfg, st, _ = setup(["mesh.h_membrane=0.05", "interface.eps_phi=0.05", "interface.eps_c=0.05",
                        "solver.coupling='implicit'", "physics.flow='shear'", "solver.coupled='direct'"])
    step = ImplicitCoupled(st, cfg)
    before = st.phi.x.array.copy()
    with pytest.raises(SolverError, match="diverged"):
        step.advance(1e-5)
    assert np.array_equal(st.phi.x.array, before)
    assert PETSc.Options().getInt(C.PREFIX + "mat_mumps_icntl_14") == 200
    step.destroy()


def test_auto_dt_rows_on_output_times(tmp_path):
    """time.dt = "auto": rows at exactly k·output.interval, Δt grows from dt_min, the area is held."""
    cfg = config.load(overrides=COARSE + ["physics.flow='shear'", "physics.boundary='walls_periodic'",
                                          "time.dt='auto'", "time.t_end=0.12", "output.interval=0.04"])
    res = run(cfg, out=tmp_path / "auto", quiet=True)
    d = read_csv(res.out / "diagnostics.csv")
    assert np.array_equal(d["t"], [0.0, 0.04, 0.08, 0.12])
    assert np.abs(d["area"] / d["area"][0] - 1).max() < 2e-5
    assert res.state.step < 60  # Δt grew: ~0.12/60 would be 2e-3


@pytest.mark.parametrize("dim, degree", [(2, 2), pytest.param(3, 1, marks=pytest.mark.slow)])
def test_coupled_step_p2_and_3d(dim, degree):
    """P2 phase fields (2D) and a small 3D shear box (walls_periodic): Newton converges, the
    area is held and ∫φ conserved. In 3D the first step from the analytic profile is taken
    at Δt = 10⁻⁵, as time.dt = "auto" does (at Δt = 10⁻³ or more Newton diverges from that
    profile on this coarse mesh, docs/implicit.md, '3D'), then one at 10⁻³."""
    over = COARSE + ["mesh.degree=2", "mesh.h_membrane=0.2"] if dim == 2 else [
        "mesh.dim=3", "mesh.half_lengths=[1.2, 1.0, 1.0]", "vesicle.axes=[0.6, 0.45, 0.45]",
        "mesh.h_membrane=0.25", "mesh.h_bulk=0.5", "interface.eps_phi=0.125", "interface.eps_c=0.125",
        "mesh.band_width=0.25", "solver.coupling='implicit'", "solver.coupled='direct'"]
    cfg, st, _ = setup(over + ["physics.flow='shear'", "physics.boundary='walls_periodic'"])
    step = ImplicitCoupled(st, cfg)
    phi0, m0 = integral(st, st.phi), integral(st, surface_mass(st, cfg))
    for dt in ((0.02,) if dim == 2 else (1e-5, 1e-3)):
        step.advance(dt)  # (the composition step counts state.step: the second is no initial layer)
        assert step.newton_its < step.iteration_limit
    assert abs(step.area() / st.S0 - 1) < 1e-8
    assert abs(integral(st, st.phi) - phi0) <= 1e-9 * abs(phi0)
    assert abs(integral(st, surface_mass(st, cfg)) - m0) <= 1e-12 * mass_scale(st, cfg)  # round-off
    step.destroy()


def test_newton_error_estimate():
    """The error left after an update: Θ/(1 − Θ)·change for a contraction Θ < 1 (the tail of the
    geometric series: exact for linear convergence), inf without one."""
    from femvesicle.coupled import newton_error

    # linear convergence with Θ = 0.5: updates 1, 0.5, 0.25, ... leave 0.5 + 0.25 + ... = 0.5 after the second
    assert newton_error(0.5, 1.0) == pytest.approx(0.5, rel=1e-15)
    assert newton_error(1e-5, 1e-3) == pytest.approx(0.01 / 0.99 * 1e-5, rel=1e-14)
    assert newton_error(2.0, 1.0) == np.inf  # growing: no estimate
    assert newton_error(1e-3, np.inf) == np.inf  # first iteration
    # the measured sequence of docs/implicit.md: the third update stops Newton at tol 1e-6
    assert newton_error(1.7e-5, 8.5e-4) < 1e-6 < newton_error(8.5e-4, 5.3e-2)


def test_p1_velocity_tank_treading_angle_near_taylor_hood(tmp_path):
    """configs/tank_treading_2d.toml (h = ε = 0.1), implicit, Δt = auto, to t = 1: θ with u in
    P1 (mesh.velocity_degree = 1, the Brezzi–Pitkäranta term) within 0.2° of Taylor–Hood's
    (measured 0.07°; with β = 0.4 instead of 0.001 it is 0.51°: docs/implicit.md, "The P1–P1
    velocity"); ∫φ and the area the same to 1e-9 in both."""
    from pathlib import Path

    tt = Path(__file__).resolve().parent.parent / "configs" / "tank_treading_2d.toml"
    out = {}
    for vdeg in (2, 1):
        cfg = config.load(tt, overrides=["solver.coupling='implicit'", "time.dt='auto'", "time.t_end=1.0",
                                         "output.interval=0.5", f"mesh.velocity_degree={vdeg}"])
        run(cfg, out=tmp_path / f"u{vdeg}", quiet=True)
        out[vdeg] = read_csv(tmp_path / f"u{vdeg}" / "diagnostics.csv")
    a, b = out[1], out[2]
    assert a["t"][-1] == pytest.approx(1.0) and b["t"][-1] == pytest.approx(1.0)
    assert b["theta_deg"][-1] > 20  # it has turned into the flow
    assert abs(a["theta_deg"][-1] - b["theta_deg"][-1]) < 0.2, (a["theta_deg"], b["theta_deg"])
    for k in ("volume", "area"):
        assert abs(a[k][-1] / b[k][-1] - 1) < 1e-9, k


def test_p1_velocity_survives_a_remesh(tmp_path):
    """mesh.adapt with u in P1 (box_shear, re-meshed every 3 steps): the velocity moves to
    the new mesh as P1 (the Taylor–Hood divergence-free projection is skipped: the implicit
    step solves for u), each re-mesh keeps ∫φ, and the run reaches t_end. (box_shear itself
    is not exactly conservative: ∫φ drifts by 1e-7 over these 8 steps with u in P1 and by
    4e-9 with P2, re-meshed or not.)"""
    import re

    cfg = config.load(overrides=COARSE + ["physics.flow='shear'", "physics.boundary='box_shear'",
                                          "mesh.velocity_degree=1", "mesh.adapt=true", "mesh.remesh_every=3",
                                          "time.dt=0.005", "time.t_end=0.04", "output.every=1"])
    run(cfg, out=tmp_path, quiet=True)
    d = read_csv(tmp_path / "diagnostics.csv")
    assert d["t"][-1] == pytest.approx(0.04) and np.isfinite(d["E_total"]).all()
    log = (tmp_path / "run.log").read_text()
    kept = re.findall(r"int phi (\S+) -> (\S+) ", log)
    assert len(kept) >= 2 and log.count("remesh (gmsh)") == len(kept)
    for before, after in kept:
        assert abs(float(after) / float(before) - 1) < 1e-10, (before, after)


def test_bending_heterogeneity_at_low_ca_first_step():
    """Section 4.1's parameters (κ_B = 0.65, Ca = 0.035, Cn = 0.05, Pe_Γ = 1) on a coarse 2D
    ellipse: the first step converges. The bending source κ'ω²/(2ε Ca) of the ω_c row is
    weighted by energy.membrane_weight(ζ); unweighted, it drove c off the membrane (ζ ≈ 0)
    to O(100) through the δ-regularized rows, and Newton diverged at any Δt (update 7.5 at
    Δt = 10⁻⁵ here)."""
    v3 = Path(__file__).resolve().parent.parent / "configs" / "v3_small.toml"
    cfg = config.load(v3, V3_2D)
    assert (cfg.physics.kappa_B, cfg.physics.Ca, cfg.physics.Cn) == (0.65, 0.03, 0.05)
    cfg, st, _ = v3_2d_state(["mesh.h_membrane=0.2", "solver.coupled='direct'", "physics.Ca=0.035"])
    step = ImplicitCoupled(st, cfg)
    step.advance(1e-5)
    assert step.newton_its <= 10
    # on the membrane c stays in its range (off it, in the tails |φ| > 0.999 of this h = 2ε
    # mesh, it reaches 10: docs/implicit.md, "Bending heterogeneity at low Ca")
    membrane = np.abs(st.phi.x.array) < 0.9
    assert COMM.allreduce(float(np.abs(st.c.x.array[membrane]).max(initial=0.0)), op=MPI.MAX) <= 1.02
    step.destroy()


def test_saturated_laws_carry_low_ca_bending_heterogeneity():
    """Section 4.1's parameters at Ca = 0.1 on a coarse 2D ellipse (h = 2ε), Δt = 2·10⁻⁴. With
    the linear laws extrapolated (physics.c_saturation = 0), the bending drive pushes c in the
    outer profile 0.9 < |φ| < 0.99 to 3.6 in two steps, and Newton diverges in the third: its
    iterates carry c to O(10) there, where κ(c) < 0 (κ = 0 at c = 4.7 for κ_B = 0.65) and the
    bending energy is unbounded below. Read through saturate(c, 0.1), κ stays ≥ κ(1.1) > 0: 40
    steps converge and c at the tips stays within 1.2 (docs/choices.md, "κ(c) and σ(c) outside
    [−1, 1]")."""
    def advance_steps(delta, steps):
        cfg, st = v3_2d_steps(["mesh.h_membrane=0.2", "physics.Ca=0.1", f"physics.c_saturation={delta}"], steps)
        phi, c = st.phi.x.array, st.c.x.array
        outer = (np.abs(phi) > 0.9) & (np.abs(phi) < 0.99)
        kappa_min = COMM.allreduce(float(E.kappa_of(c[outer], cfg.physics).min(initial=np.inf)), op=MPI.MIN)
        tips = COMM.allreduce(float(c[np.abs(phi) < 0.9].max(initial=-np.inf)), op=MPI.MAX)
        return kappa_min, tips

    with pytest.raises(SolverError):
        advance_steps(0.0, 6)
    kappa_saturated, tips = advance_steps(0.1, 40)
    assert kappa_saturated >= E.kappa(1.1, 0.65) > 0
    assert 1.0 < tips <= 1.2, tips
