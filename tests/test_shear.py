"""A vesicle in shear: transport through in/outflow faces, local inextensibility, tank
treading (configs/tank_treading_2d.toml; numbers in docs/coupled.md)."""
import math
from pathlib import Path

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle import analysis, config
from femvesicle.initial import initial_state
from femvesicle.io import read_csv
from femvesicle.membrane import MembraneStep
from femvesicle.meshes.box import mesh_from_config
from femvesicle.run import run
from helpers import assert_same_columns, run_on_all_ranks_and_one

TT = Path(__file__).resolve().parent.parent / "configs" / "tank_treading_2d.toml"
TUMBLE = TT.parent / "tumbling_2d.toml"


def test_inflow_faces_take_the_upwind_phase():
    """box_shear: fluid enters through x = ±L. A uniform φ = −1/2 in the shear u = (y, 0)
    (∇·(φu) = 0 in the bulk) changes ∫φ in one step only by the inflow of φ_in = −1:

        Δ∫φ = Δt ∫_in |u·n| (φ_in − φ) ds = Δt · 4 · (−1/2) = −2Δt   on [−2, 2]²

    (∫_in |u·n| = ∫₀² y dy at x = −2 plus the same at x = 2), the Cahn–Hilliard part
    conserving ∫φ exactly."""
    cfg = config.load(TT, ["physics.boundary='box_shear'", "mesh.h_membrane=0.2",
                           "interface.eps_phi=0.1", "time.dt=0.01"])
    msh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    st = initial_state(msh, ft, cfg)
    st.phi.x.array[:] = -0.5
    st.omega.x.array[:] = 0.0
    st.c.x.array[:] = -1.0
    st.u.interpolate(lambda x: np.vstack([x[1], 0 * x[0]]))
    total = fem.form(st.phi * ufl.dx)
    I0 = msh.comm.allreduce(fem.assemble_scalar(total), op=MPI.SUM)
    MembraneStep(st, cfg).advance(cfg.time.dt)
    I1 = msh.comm.allreduce(fem.assemble_scalar(total), op=MPI.SUM)
    assert I1 - I0 == pytest.approx(-2 * cfg.time.dt, rel=1e-8)


def _short(tmp, name, over):
    cfg = config.load(TT, ["time.t_end=0.2", "output.every=20"] + over)
    run(cfg, out=tmp / name, quiet=True)
    return read_csv(tmp / name / "diagnostics.csv")


@pytest.mark.mpi
def test_accumulated_lambda_reduces_membrane_stretching(shared_tmp):
    """In shear, λ accumulated over the steps (solver.lam_update = "accumulate") lowers
    the RMS surface divergence (P:∇u on the membrane) against λ switched off; measured
    0.55× at t ∈ [0.1, 0.2] here (0.111 against 0.201); the paper's non-accumulated
    update gives ~1.0× (docs/coupled.md)."""
    off = _short(shared_tmp, "off", ["physics.inextensibility=false"])
    on = _short(shared_tmp, "on", [])
    w = off["t"] >= 0.1
    ratio = on["surface_divergence"][w].mean() / off["surface_divergence"][w].mean()
    assert ratio < 0.75, ratio
    # and the global area stays as well held (it is the M_s penalty's job)
    assert np.abs(on["area"] / on["area"][0] - 1).max() < 2e-3


@pytest.mark.slow
def test_tank_treading_steady_angle(shared_tmp):
    """Single-component vesicle, reduced area 0.9, μ_in = μ_out (configs/tank_treading_2d.toml,
    coarse level, t = 3): θ settles between 0° and 45° (drift < 1°/t over the last third)
    while the membrane marker keeps turning clockwise relative to the long axis."""
    cfg = config.load(TT)
    run(cfg, out=shared_tmp / "tt", quiet=True)
    d = read_csv(shared_tmp / "tt" / "diagnostics.csv")
    s = analysis.tank_treading(d, t_from=2.0)
    assert 0 < s["theta_mean"] < 45
    assert abs(s["theta_drift"]) < 1.0
    assert -1.0 < s["material_rate"] < -0.1


def test_tank_treading_approach_fast(tmp_path):
    """CI version of the steady-angle test (t = 1.2 instead of 3): the tilt from θ = 0
    slows down as θ approaches its steady value (rate over [0.9, 1.2] below half the
    rate over [0.2, 0.5]), θ stays in (0°, 45°), the marker turns clockwise relative to
    the long axis, and the area is held to 0.2%."""
    cfg = config.load(TT, ["time.t_end=1.2", "output.every=25"])
    run(cfg, out=tmp_path / "tt", quiet=True, comm=MPI.COMM_SELF)
    d = read_csv(tmp_path / "tt" / "diagnostics.csv")
    t, th = d["t"], d["theta_deg"]
    early = analysis.steady_angle(t[t <= 0.5], th[t <= 0.5], 0.2).drift
    late = analysis.steady_angle(t, th, 0.9).drift
    assert early > 0 and 0 <= late < 0.5 * early, (early, late)
    assert 0 < th[-1] < 45
    assert analysis.material_rate(t, th, d["ld_angle_deg"], 0.6) < -0.1
    assert np.abs(d["area"] / d["area"][0] - 1).max() < 2e-3


@pytest.mark.mpi
def test_remeshed_run_independent_of_rank_count(shared_tmp):
    """Shear with re-meshing (mesh.adapt, every 40 steps, t = 0.14: 3 re-meshes; none at
    the last step) on all ranks and on one rank
    alone: the same meshes (checksums of the sorted nodes) and diagnostics to 1e-8
    relative, as on a fixed mesh. Why the meshes are the same: the gmsh remesher builds
    them on rank 0 from the membrane crossings snapped to a grid of h/4
    (adapt.SNAP_CELLS), which solver round-off in φ does not move (raw crossings, rounded
    to 1e-10, gave 3865 or 3879 vertices for φ perturbed by 1e-10; measured 2.3e-5 apart
    in the area). With the same meshes only solver round-off and summation order differ
    (measured 1.2e-9 worst, E_bend, over 3 re-meshes)."""
    cfg = config.load(TT, ["time.t_end=0.14", "output.every=20", "mesh.adapt=true",
                           "mesh.remesh_every=40"])
    a, b = run_on_all_ranks_and_one(cfg, shared_tmp)

    def checksums(name):
        log = (shared_tmp / name / "run.log").read_text()
        return [line.split("mesh checksum ")[1].strip() for line in log.splitlines()
                if "INFO remesh (" in line]

    assert len(checksums("one_rank")) == 3
    assert checksums("all_ranks") == checksums("one_rank")
    assert_same_columns(a, b, 1e-8)


@pytest.mark.mpi
def test_velocity_projected_after_remesh_with_periodic_walls(shared_tmp):
    """walls_periodic, re-meshed every 20 steps: the interpolated u is made divergence
    free by the new fluid step's projection (FluidStep.project, periodic MPC): its weak
    divergence ‖(∫q_i ∇·u)_i‖ ends below the transferred one and no larger than a
    projection step leaves it on the old mesh (measured 2.2e-4 → 5.4e-5 against 7.1e-5,
    and 6.6e-5 → 3.2e-5 against 5.3e-5)."""
    cfg = config.load(TT, ["time.t_end=0.05", "mesh.adapt=true", "mesh.remesh_every=20",
                           "output.every=10"])
    run(cfg, out=shared_tmp / "div", quiet=True)
    log = (shared_tmp / "div" / "run.log").read_text().splitlines()
    lines = [line for line in log if "remesh: |div u|_L2" in line]
    assert len(lines) == 2
    for line in lines:
        weak = line.split("(weak ")[1]
        old, moved, projected = (float(w.split()[-1].rstrip(")")) for w in weak.split(", "))
        assert projected < moved and projected <= old, line


def test_moving_vesicle_stays_in_the_fine_band(tmp_path):
    """Off-centre (y = 0.5, carried along x at ~0.5) and started at −40° (it turns
    through 0° toward its tank-treading tilt): with mesh.adapt the band check logged
    at every output and after every re-mesh never sees membrane cells (|φ| < 0.9)
    coarser than 1.5 h_membrane, except at a step that re-meshes at once (the monitor
    fired on it), and it has re-meshed at least once (measured: at t = 1.0, largest 1.57 h)."""
    assert_stays_in_band(TT, tmp_path / "move", ["vesicle.center=[0.0, 0.5]", "vesicle.angle_deg=-40",
                                                 "time.t_end=1.1", "output.every=50"],
                         n_outputs=23, min_remeshes=1)


@pytest.mark.slow
def test_tumbling_vesicle_stays_in_the_fine_band(tmp_path):
    """configs/tumbling_2d.toml (μ_in/μ_out = 30, from 45°, band 3ε, t = 10): θ turns
    through 0° and past −90° (measured 45° → −137.3°, fastest near −90°), where a
    tank-treading vesicle (μ_in = μ_out) settles at 26.7°; the band check holds at every
    output (measured at most 1.46 h) and after each re-mesh (2, at t = 7.0 and 8.8:
    1.16 h, 1.14 h); the area stays within 2e-3 (measured 1.3e-3)."""
    assert_stays_in_band(TUMBLE, tmp_path / "tumble", [], n_outputs=201, min_remeshes=2)
    d = read_csv(tmp_path / "tumble" / "diagnostics.csv")
    theta = analysis.unwrap_axis_deg(d["theta_deg"])
    assert np.all(np.diff(theta) < 0), "theta must keep turning clockwise"
    assert theta[-1] < -120, theta[-1]
    assert np.abs(d["area"] / d["area"][0] - 1).max() < 2e-3


def assert_stays_in_band(config_path, out, overrides, n_outputs, min_remeshes):
    """Run with mesh.adapt (1 rank) and check the band-check lines of run.log: every one
    ≤ 1.5 h_membrane unless it says "re-meshing now", then ≤ 1.5 after that re-mesh.
    Returns (sizes at the outputs, sizes after the re-meshes)."""
    cfg = config.load(config_path, ["mesh.adapt=true"] + list(overrides))
    run(cfg, out=out, quiet=True, comm=MPI.COMM_SELF)
    log = (out / "run.log").read_text().splitlines()

    def size(line):
        return float(line.split("up to ")[1].split(" h_membrane")[0])

    checks = [line for line in log if "band check at t" in line]
    after = [size(line) for line in log if "band check after re-meshing" in line]
    assert len(checks) == n_outputs, len(checks)
    for line in checks:
        assert size(line) <= 1.5 or line.endswith("re-meshing now"), line
    assert len(after) >= min_remeshes and max(after) <= 1.5, after
    assert sum("INFO remesh (" in line for line in log) == len(after)
    return [size(line) for line in checks], after
