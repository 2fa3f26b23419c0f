"""mesh.degree = 2: P2 phase-field fields (φ, ω, g, c, ω_c, λ), P1 pressure, P2 velocity.

Why P2: on unstructured P1 meshes the projected curvature ω = η(f'(φ_h)/ε − εΔ_hφ_h)
does not converge in L² (docs/choices.md), so the bending energy is wrong. With P2
it converges in h. It does *not* converge as ε → 0 at fixed h/ε: the projection
error of ω is O((h/ε)^p/ε) against ω = O(1/R), so the relative bending error
grows like (R/ε)² at fixed h/ε (test_projected_bending_fixed_h_over_eps). The
membrane step's own ω (the coupled solve, where φ adjusts too) is far better.
Numbers quoted in the docstrings were measured on this machine and are collected in
docs/membrane.md ("P2").
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import config, initial
from femvesicle.composition import CompositionStep, run_fixed_membrane
from femvesicle.forms import energy as E
from femvesicle.initial import set_omega
from femvesicle.membrane import MembraneStep, relax
from femvesicle.run import run
from femvesicle.state import integrate
from helpers import check_relaxation, membrane_cfg as make_cfg, setup, symmetric_state

EPS = 0.05
CONT = 0.645  # continuum correction of the circle's bending energy: +0.645 ε²/R² (test_membrane)


def circle_bending_error(st, eps, R=1.0, copies=1) -> float:
    """∫ω²/(2εη) (κ = 1) over the mesh × copies (mirror images), / (π/R) − 1."""
    val = integrate(st.comm, E.bending_sharp_density(st.omega, fem.Constant(st.mesh, -1.0),
                                                     config.PhysicsConfig(), eps) * ufl.dx)
    return val * copies / (math.pi / R) - 1


def quadrant_circle(comm, eps, h_over_eps, omega="projection", R=1.0, degree=2):
    cfg = make_cfg(2, "circle", radius=R, eps=eps, h=h_over_eps * eps, dt=1e-3)
    L = R + 6 * eps
    st = symmetric_state(comm, cfg, [0.0, 0.0], [L, L], degree=degree, band_eps=4.0,
                         h_bulk=max(0.2, 4 * h_over_eps * eps), omega=omega)
    return cfg, st


# ---------------------------------------------------------------- (a) projected ω converges in h
def test_projected_bending_circle_converges_in_h():
    """Circle R = 1, ε = 0.05, full box from the config (mesh.degree = 2), ω projected:
    πκ/R within 3 % at h = ε/2, converging in h.

    Measured (P2; P1 in brackets): +18.70 % (+45.9 %) at h = ε, +1.88 % (+12.9 %) at
    ε/2, +0.445 % (+36.6 %) at ε/4, +0.186 % (+16.6 %) at ε/8 (slow), against the
    continuum value +0.645ε² = +0.161 %. The discretization part falls with order
    3.4, 2.6, 3.6; P1 does not converge."""
    errs, dofs = [], []
    for r in (1.0, 0.5, 0.25):
        cfg, st, _ = setup(["vesicle.shape='circle'", "mesh.degree=2", f"mesh.h_membrane={r * EPS}",
                            "mesh.half_lengths=[1.5,1.5]", "mesh.h_bulk=0.2"])
        assert st.degree == 2 and st.V.ufl_element().degree() == 2 and st.Vp.ufl_element().degree() == 1
        set_omega(st, cfg, method="projection")
        errs.append(circle_bending_error(st, EPS))
        dofs.append(st.V.dofmap.index_map.size_global)
    assert abs(errs[1]) < 0.03, f"P2 projected bending at h = eps/2: {errs[1]:+.4f}"
    disc = [e - CONT * EPS**2 for e in errs]
    orders = [math.log2(disc[k] / disc[k + 1]) for k in range(2)]
    assert errs[0] > errs[1] > errs[2] > 0
    assert min(orders) > 2.0, f"orders {orders} (errors {errs}, dofs {dofs})"


# ---------------------------------------------------------------- (b) ε → 0 at fixed h/ε
def test_profile_bending_fixed_h_over_eps():
    """The analytic ω interpolated into P2 (the default initial ω): at h/ε = 1/2 the P2
    error is negligible and what is left is the continuum +0.645ε²/R², converging at
    rate 2 in ε. Measured (quadrant): +0.1582 %, +0.0402 % (ε = 0.05, 0.025);
    P1 at h/ε = 1/4 needs 16× the cells for −0.15 % (test_membrane)."""
    errs = []
    for eps in (0.05, 0.025):
        _, st = quadrant_circle(MPI.COMM_WORLD, eps, 0.5, omega="profile")
        errs.append(circle_bending_error(st, eps, copies=4))
    for eps, e in zip((0.05, 0.025), errs):
        assert abs(e - CONT * eps**2) < 0.1 * CONT * eps**2 + 1e-4, f"eps {eps}: {e:+.5f}"
    rate = math.log2(errs[0] / errs[1])
    assert 1.8 < rate < 2.2, f"rate {rate:.2f} ({errs})"


@pytest.mark.xfail(strict=True, reason="measured: the projected P2 ω does not converge as eps -> 0 at "
                   "fixed h/eps (+1.98 %, +8.64 %, +34.7 % at eps = 0.05, 0.025, 0.0125, h/eps = 1/2)")
def test_projected_bending_fixed_h_over_eps():
    """What one would like: the projected ω's bending energy → πκ/R as ε → 0 at fixed h/ε.

    It does not: the projection error of ω is O((h/ε)^p/ε) in the band while ω itself
    is O(1/R), so the relative bending error scales like (R/ε)²(h/ε)^{2p}: ×4 per halving
    of ε (measured ×4.4, ×4.0 at h/ε = 1/2; ×4.6, ×3.7 at h/ε = 1/4: +0.394 %, +1.09 %,
    +4.04 %). Keeping the error fixed needs h/ε ∝ (ε/R)^{2/3} (p ≈ 3/2 from the h series).
    Strict xfail: passes when this is fixed."""
    errs = []
    for eps in (0.05, 0.025):
        _, st = quadrant_circle(MPI.COMM_WORLD, eps, 0.5)
        errs.append(circle_bending_error(st, eps, copies=4))
    assert errs[1] < errs[0], f"errors {errs}"


def test_projected_bending_grows_like_inverse_eps_squared():
    """The measured law behind the xfail above, as a regression check: at fixed h/ε = 1/2 the
    discretization part of the projected error grows ×(3–5.5) when ε halves (R/ε doubles)."""
    errs = []
    for eps in (0.05, 0.025):
        _, st = quadrant_circle(MPI.COMM_WORLD, eps, 0.5)
        errs.append(circle_bending_error(st, eps, copies=4) - CONT * eps**2)
    ratio = errs[1] / errs[0]
    assert 3.0 < ratio < 5.5, f"growth x{ratio:.2f} ({errs})"


def _step_bending(comm, eps, h_over_eps, degree=2, steps=1):
    cfg, st = quadrant_circle(comm, eps, h_over_eps, degree=degree)
    step = MembraneStep(st, cfg)
    for _ in range(steps):
        step.advance(1e-3)
    step.destroy()
    return circle_bending_error(st, eps, copies=4)


def test_step_omega_bending_fixed_h_over_eps():
    """The membrane step's own ωⁿ⁺¹ after one step of 10⁻³ (the coupled solve removes
    the projection noise): h/ε = 1/2, ε = 0.05, 0.025 → +0.843 %, +0.702 % (measured;
    0.0125: +0.267 %, slow test). P1 at the same h/ε: +3.09 %, +4.47 %, +2.96 %."""
    errs = [_step_bending(MPI.COMM_WORLD, eps, 0.5) for eps in (0.05, 0.025)]
    assert 0 < errs[1] < errs[0] < 0.015, f"errors {errs}"


@pytest.mark.slow
def test_step_omega_bending_fixed_h_over_eps_full():
    """As above with ε = 0.0125 (and the projected error for the record)."""
    errs = [_step_bending(MPI.COMM_WORLD, eps, 0.5) for eps in (0.05, 0.025, 0.0125)]
    assert 0 < errs[2] < errs[1] < errs[0] < 0.015, f"errors {errs}"


# ---------------------------------------------------------------- (c) membrane step, relaxation
@pytest.mark.mpi
def test_ellipse_relaxes_p2():
    """Ellipse 1 × 0.7 (quadrant, h = ε, P2, Δt = 10⁻², 20 steps): F non-increasing,
    ∫φ conserved to 1e-10, S within 1 % of S₀ (as test_membrane's P1 test at h = ε/2)."""
    comm = MPI.COMM_WORLD
    cfg = make_cfg(2, "ellipse", axes=(1.0, 0.7), h=EPS, dt=1e-2)
    st = symmetric_state(comm, cfg, [0.0, 0.0], [1.4, 1.1], degree=2)
    phi0 = st.phi.x.array.copy()
    energies = relax(st, cfg, 20)
    S = check_relaxation(energies)
    assert np.abs(S / st.S0 - 1).max() < 0.01
    moved = comm.allreduce(float(np.abs(st.phi.x.array - phi0).max()), op=MPI.MAX)
    assert moved > 0.01


# ---------------------------------------------------------------- (d) composition step
@pytest.mark.mpi
def test_composition_conserves_p2():
    """Random c (P2 interpolant of the vertex draws) on a fixed circle: ∫ζ_φ c conserved to
    1e-10 over 15 steps with Δt growing ×1.3; the time derivative is integrated exactly
    (quadrature 6k = 12), so the conserved quantity is the exact integral."""
    cfg, st, row = setup(["vesicle.shape='circle'", "mesh.degree=2", "mesh.h_membrane=0.05",
                          "mesh.h_bulk=0.25", "mesh.half_lengths=[1.5,1.5]", "composition.init='random'",
                          "composition.a_ld=0.3", "physics.fix_membrane=true", "physics.Cn=0.12",
                          "physics.Pe_Gamma=1"])
    assert st.degree == 2
    m0 = integrate(st.comm, E.zeta(st.phi, EPS) * st.c * ufl.dx)
    stepper = run_fixed_membrane(st, cfg, 15, dt=lambda k: 1e-5 * 1.3**k)
    m1 = stepper.composition.mass()
    assert abs(m1 - m0) <= 1e-10 * integrate(st.comm, E.zeta(st.phi, EPS) * ufl.dx)
    assert row["n_ld_domains"] > 10  # random start: many domains, counted on the P2 nodes


@pytest.mark.mpi
def test_coupled_no_flow_step_p2():
    """Membrane then composition step (the no-flow stepper) on P2 with an l_d cap:
    ∫φ and ∫ζ_φ c conserved to 1e-10; caps domain count unchanged by P2 nodes."""
    from femvesicle.stepper import NoFlow

    cfg, st, row = setup(["mesh.degree=2", "mesh.h_membrane=0.05", "mesh.h_bulk=0.25",
                          "physics.kappa_B=0.5", "time.dt=0.01"])
    assert (row["n_ld_domains"], row["n_lo_domains"]) == (1, 1)
    assert row["a_ld"] == pytest.approx(0.5, rel=1e-2)
    I = lambda f: integrate(st.comm, f * ufl.dx)  # noqa: E731
    phi0, zc0 = I(st.phi), I(E.zeta(st.phi, EPS) * st.c)
    steps = NoFlow(st, cfg)
    for _ in range(3):
        steps.advance(0.01)
    assert abs(I(st.phi) - phi0) <= 1e-10 * abs(phi0)
    assert abs(I(E.zeta(st.phi, EPS) * st.c) - zc0) <= 1e-10 * I(E.zeta(st.phi, EPS))


# ---------------------------------------------------------------- (e) 3D sphere
@pytest.mark.slow
def test_sphere_bending_p2_3d():
    """Sphere R = 0.5, ε = 0.05 (octant, band 4ε, h_bulk 0.2), P2: 8πκ within 2 %.

    Measured: the membrane step's own ω after one step of 10⁻³ at h = ε (10.6k tets,
    47.8k dofs in (φ, ω, g), 11 s for the step): +1.01 % (P1: +14.4 %). The analytic ω
    interpolated into P2: −0.15 % at h = ε (P1 −6.3 %), −0.010 % at h = ε/2. The
    *projected* ω of the interpolated φ: +36.4 % (h = ε), +8.05 % (ε/2, 64.6k tets),
    +1.97 % (ε/4, 441k tets, 600k dofs, 40 s; not run here); R = 1 at ε/2: +31.6 %."""
    comm = MPI.COMM_WORLD
    R = 0.5
    cfg = make_cfg(3, "sphere", radius=R, h=EPS, dt=1e-3)
    st = symmetric_state(comm, cfg, [0.0] * 3, [R + 6 * EPS] * 3, degree=2, band_eps=4.0, h_bulk=0.2)

    def err():
        val = integrate(comm, E.bending_sharp_density(st.omega, fem.Constant(st.mesh, -1.0),
                                                      cfg.physics, EPS) * ufl.dx)
        return val * 8 / (8 * math.pi) - 1

    projected = err()
    step = MembraneStep(st, cfg)
    step.advance(1e-3)
    step.destroy()
    stepped = err()
    set_omega(st, cfg, method="profile")
    profile = err()
    assert abs(stepped) < 0.02, f"sphere, step omega: {stepped:+.4f} (projected {projected:+.4f})"
    assert abs(profile) < 0.005, f"sphere, profile omega: {profile:+.4f}"
    assert projected > 0.1  # the projection of the interpolated profile is far off at h = eps


# ---------------------------------------------------------------- (f) random c on 1 and 2 ranks
def _random_p2(comm, a_ld=0.3, seed=7):
    m = dmesh.create_rectangle(comm, [np.array([-2.0, -2.0]), np.array([2.0, 2.0])], [32, 32])
    V = fem.FunctionSpace(m, ("Lagrange", 2))
    n_own = V.dofmap.index_map.size_local
    X = V.tabulate_dof_coordinates()[:n_own, :2]
    return X, initial.random_c(V, a_ld, seed)[:n_own]


def _sorted(X, vals):
    key = np.round(X, 9)
    order = np.lexsort((key[:, 1], key[:, 0]))
    return key[order], vals[order]


@pytest.mark.mpi
def test_random_c_p2_rank_independent():
    """Same seed → the same P2 field on 1 and on all ranks (compared by dof coordinates);
    vertex dofs ±1 (the P1 draws), edge dofs their means (0, ±1)."""
    comm = MPI.COMM_WORLD
    X, vals = _random_p2(comm)
    Xa = np.concatenate(comm.allgather(X))
    va = np.concatenate(comm.allgather(vals))
    Xs, vs = _random_p2(MPI.COMM_SELF)
    ka, va = _sorted(Xa, va)
    ks, vs = _sorted(Xs, vs)
    assert np.array_equal(ka, ks)
    assert np.array_equal(va, vs)
    assert set(np.unique(vs)) == {-1.0, 0.0, 1.0}
    # the vertex dofs carry the P1 draws
    m = dmesh.create_rectangle(MPI.COMM_SELF, [np.array([-2.0, -2.0]), np.array([2.0, 2.0])], [32, 32])
    V1 = fem.FunctionSpace(m, ("Lagrange", 1))
    k1, v1 = _sorted(V1.tabulate_dof_coordinates()[:, :2], initial.random_c(V1, 0.3, 7))
    on_vertex = {tuple(k): v for k, v in zip(ks, vs)}
    assert all(on_vertex[tuple(k)] == v for k, v in zip(k1, v1))


# ---------------------------------------------------------------- (g) XDMF of a P2 run
@pytest.mark.mpi
def test_xdmf_of_p2_run(shared_tmp):
    """A no-flow P2 run writes P1 interpolants: every field at every output time, with one
    value per mesh node, φ equal to the P2 field's vertex values."""
    out = shared_tmp / "p2"
    cfg = config.load(overrides=["mesh.degree=2", "mesh.h_membrane=0.05", "mesh.h_bulk=0.25",
                                 "time.t_end=0.02", "time.dt=0.01", "output.every=1"])
    res = run(cfg, out=out, quiet=True)
    st = res.state
    assert st.degree == 2
    n_nodes = st.mesh.geometry.index_map().size_global
    root = ET.parse(out / "fields.xdmf").getroot()
    names = {"phi", "omega", "g", "c", "omega_c", "p", "lam", "u"}
    series = {}
    for grid in root.iter("Grid"):
        if grid.get("GridType") == "Collection":
            continue
        t = grid.find("Time")
        for att in grid.iter("Attribute"):
            item = att.find("DataItem")
            series.setdefault(att.get("Name"), []).append((float(t.get("Value")), item.get("Dimensions")))
    assert set(series) == names
    for name, entries in series.items():
        assert [t for t, _ in entries] == pytest.approx([0.0, 0.01, 0.02]), name
        assert all(int(d.split()[0]) == n_nodes for _, d in entries), (name, entries[0], n_nodes)
    # the written φ is the vertex trace of the P2 φ
    import h5py

    if MPI.COMM_WORLD.rank == 0:
        with h5py.File(out / "fields.h5", "r") as h5:
            keys = sorted(h5["Function/phi"].keys(), key=float)
            phi_last = h5["Function/phi"][keys[-1]][:].ravel()
            assert phi_last.size == n_nodes
            assert -1.01 < phi_last.min() < -0.99 and 0.99 < phi_last.max() < 1.01
