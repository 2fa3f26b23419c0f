"""Step 1 (membrane): steady states, energy decay, conservation, bending normalization, orders.

Meshes are gmsh boxes refined in a band around the membrane, built here. Most
use the vesicle's mirror symmetry: a quadrant [0, L]² (2D) or an octant
[0, L]³ (3D) with the no-flux natural conditions, which are exactly the mirror
conditions for φ, ω and g, cuts the cost by 4 or 8 without changing the
problem. Numbers quoted in comments were measured on this machine and are
collected in docs/membrane.md.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle import geometry
from femvesicle.forms import energy as E
from femvesicle.membrane import MembraneEnergy, MembraneStep, relax
from femvesicle.initial import set_reference_area
from femvesicle.state import State, solve_mass
from helpers import band_mesh, check_relaxation, membrane_cfg as make_cfg

EPS = 0.05
SQ2 = math.sqrt(2.0)


# ---------------------------------------------------------------- set-up helpers
def vesicle_state(comm, cfg, lo, hi, band_eps=6.0, h_bulk=0.2):
    """State on a band mesh of [lo, hi]: φ = tanh(−d/(√2ε)), c = −1 (l_o), u = 0, ω(φ) projected."""
    dim, eps = cfg.mesh.dim, cfg.interface.eps_phi
    msh = band_mesh(comm, lo, hi, cfg.mesh.h_membrane, max(h_bulk, cfg.mesh.h_membrane),
                    band_eps * eps, geometry.gmsh_distance_expr(cfg.vesicle, dim))
    st = State.on_mesh(msh)
    st.phi.interpolate(lambda x: np.tanh(-geometry.signed_distance(x, cfg.vesicle, dim) / (SQ2 * eps)))
    st.c.x.array[:] = -1.0
    solve_mass(E.omega_rhs(st.phi, ufl.TestFunction(st.V), eps), st.V, st.omega)
    set_reference_area(st, cfg)
    return st


def max_abs(comm, a):
    return comm.allreduce(float(np.abs(a).max()) if a.size else 0.0, op=MPI.MAX)


def l2(comm, f):
    return math.sqrt(comm.allreduce(fem.assemble_scalar(fem.form(f * f * ufl.dx)), op=MPI.SUM))


# ---------------------------------------------------------------- steady states
def test_circle_steady_2d(comm):
    """A circle with uniform c is an equilibrium: after 50 steps φ barely moves.

    What moves is the discrete profile: the interpolated tanh is not the
    discrete equilibrium, and it relaxes within the first steps by an amount
    set by the P1 error of the profile, max|φ_h − φ| ~ (h/ε)²/8·max|∂²φ/∂s²| with
    s = r/(√2ε): 0.77·(h/ε)²/8 ≈ 0.024 at h/ε = 1/2. The tolerance is that
    estimate. Measured: 0.0055 after 10 steps, 0.0076 after 50; the 1 × 0.7
    ellipse moves by 0.06 in 50 steps of 10⁻².
    """
    cfg = make_cfg(2, "circle", radius=0.8)
    st = vesicle_state(comm, cfg, [0.0, 0.0], [1.3, 1.3])
    phi0 = st.phi.x.array.copy()
    relax(st, cfg, 50)
    drift = max_abs(comm, st.phi.x.array - phi0)
    tol = 0.77 * (cfg.mesh.h_membrane / EPS) ** 2 / 8
    assert drift < tol, f"circle drifted by {drift:.3e} (tolerance {tol:.3e})"


def test_sphere_steady_3d(comm):
    """As the circle, on an octant at h = ε (the P1 estimate: 0.77/8 ≈ 0.096).

    10 steps, not 50: each 3D step costs ~1 s here, and the drift is the
    profile settling in the first steps (2D: 0.0055 after 10, 0.0076 after
    50). Measured: 0.051."""
    cfg = make_cfg(3, "sphere", radius=0.7, h=EPS)
    st = vesicle_state(comm, cfg, [0.0] * 3, [1.0] * 3, band_eps=4.0, h_bulk=0.25)
    phi0 = st.phi.x.array.copy()
    relax(st, cfg, 10)
    drift = max_abs(comm, st.phi.x.array - phi0)
    tol = 0.77 * (cfg.mesh.h_membrane / EPS) ** 2 / 8
    assert drift < tol, f"sphere drifted by {drift:.3e} (tolerance {tol:.3e})"


# ---------------------------------------------------------------- relaxation without flow
@pytest.mark.mpi
def test_ellipse_relaxes_2d(comm):
    """Ellipse 1 × 0.7, u ≡ 0: F non-increasing, ∫φ conserved to 1e-10, S within 1 % of S₀."""
    cfg = make_cfg(2, "ellipse", axes=(1.0, 0.7), h=EPS / 2, dt=1e-2)
    st = vesicle_state(comm, cfg, [0.0, 0.0], [1.4, 1.1])
    phi0 = st.phi.x.array.copy()
    energies = relax(st, cfg, 50)
    S = check_relaxation(energies)
    assert np.abs(S / st.S0 - 1).max() < 0.01
    assert max_abs(comm, st.phi.x.array - phi0) > 0.05  # it did move (rounder)


@pytest.mark.mpi
def test_area_penalty_equilibrium_2d(comm):
    """The explicit area penalty settles where it balances the surface tension.

    With uniform σ, Cs·S + (M_s/2)(S − S₀)²/S₀ is stationary at
    S/S₀ − 1 = −Cs/M_s (= −1.35 % for the defaults) as long as the shape can
    still lose area (the 1 × 0.7 ellipse can lose 2.7 % before it is a circle);
    bending adds dF_B/dS/M_s ≈ 0.005 %. Run at Δt = 10, the largest measured
    stable step: 30 steps reach the plateau. This is why "S within 1 % of S₀"
    holds only for short runs with these defaults.
    """
    cfg = make_cfg(2, "ellipse", axes=(1.0, 0.7), h=0.04, dt=10.0)
    st = vesicle_state(comm, cfg, [0.0, 0.0], [1.4, 1.1])
    energies = relax(st, cfg, 30)
    check_relaxation(energies)
    p = cfg.physics
    s_end = energies[-1]["S"] / st.S0 - 1
    assert abs(s_end + p.Cs / p.M_s) < 0.02 * p.Cs / p.M_s, f"S/S0 - 1 = {s_end:.5f}"


def test_ellipsoid_relaxes_3d(comm):
    """Ellipsoid 1 × 0.7 × 0.7 (octant, h = ε): the same checks over 5 steps of Δt = 0.1 (3D cost)."""
    cfg = make_cfg(3, "ellipsoid", axes=(1.0, 0.7, 0.7), h=EPS, dt=0.1)
    st = vesicle_state(comm, cfg, [0.0] * 3, [1.3, 1.0, 1.0], band_eps=4.0, h_bulk=0.25)
    energies = relax(st, cfg, 5)
    S = check_relaxation(energies)
    assert np.abs(S / st.S0 - 1).max() < 0.01


# ---------------------------------------------------------------- heterogeneous bending
def _cap_run(comm, kappa_B, n_steps=20, dt=1.0):
    """Half ellipse (y ≥ 0) with an l_d cap c = tanh((x − 0.6)/(√2 ε_c)) at the +x tip."""
    cfg = make_cfg(2, "ellipse", axes=(1.0, 0.7), h=0.04, dt=dt, physics={"kappa_B": kappa_B})
    st = vesicle_state(comm, cfg, [-1.4, 0.0], [1.4, 1.1])
    st.c.interpolate(lambda x: np.tanh((x[0] - 0.6) / (SQ2 * cfg.interface.eps_c)))
    en = relax(st, cfg, n_steps)
    # ∫H²/2 dS (sharp units, κ left out) over each half: which tip is more curved
    om, x = MembraneEnergy(st, cfg), ufl.SpatialCoordinate(st.mesh)
    om()
    dens = om.omega ** 2 / (2 * EPS * E.ETA)
    Bp, Bm = (comm.allreduce(fem.assemble_scalar(fem.form(ufl.conditional(sgn * x[0] > 0, dens, 0) * ufl.dx)),
                             op=MPI.SUM) for sgn in (1, -1))
    return en, (Bp - Bm) / (Bp + Bm)


def test_soft_cap_takes_the_curvature_2d(comm):
    """κ_B = 0.5 on an l_d cap at the +x tip: F still decreases, and the soft tip ends more
    curved than the stiff one, relative to the same run with κ_B = 1.

    The membrane step holds c fixed, so the cap cannot migrate; what Step 1
    can show is the shape side of it: with κ lower on the cap, F = ∫κH²/2 +
    … is lowered by putting curvature under the cap, so the +x half keeps
    more of ∫H² than the −x half as the ellipse rounds. The κ_B = 1 run with
    the same c (same line tension) is the reference; it removes the mesh's
    asymmetry and the line-tension effect. Migration of the cap toward the
    tip needs the composition step (tests of Step 2).
    """
    en_soft, A_soft = _cap_run(comm, 0.5)
    check_relaxation(en_soft)
    _, A_ref = _cap_run(comm, 1.0)
    assert A_soft > A_ref + 0.01, f"curvature asymmetry soft {A_soft:.4f} vs reference {A_ref:.4f}"


# ---------------------------------------------------------------- bending normalization
def _omega_exact(dim, R, eps):
    """ω of φ = tanh(−(r − R)/(√2ε)): ω = η(f'/ε − εΔφ) = −ηε (d − 1)/r ∂φ/∂r (the 1D part cancels).

    Cut to |r − R| < 6ε: the tanh extended to r = 0 has a cusp there (ω ~ 1/r),
    and what is cut is below 1e-9 of the integral."""
    def om(x):
        r = np.maximum(np.sqrt((x[:dim] ** 2).sum(axis=0)), 1e-9)
        s = -(r - R) / (SQ2 * eps)
        return np.where(np.abs(s) < 6 / SQ2, E.ETA * eps * (dim - 1) / r / (SQ2 * eps) / np.cosh(s) ** 2, 0.0)
    return om


def bending_sharp(comm, dim, R, eps, h_over_eps, band_eps=4.0):
    """Σ over mirror images of ∫ bending_energy_sharp of the exact ω on a band mesh, / exact − 1."""
    h = h_over_eps * eps
    L = R + (band_eps + 2) * eps
    dist = "Abs(Sqrt(x^2+y^2%s)-%r)" % ("+z^2" if dim == 3 else "", R)
    msh = band_mesh(comm, [0.0] * dim, [L] * dim, h, max(0.2, 4 * h), band_eps * eps, dist)
    V = fem.FunctionSpace(msh, ("Lagrange", 1))
    w = fem.Function(V)
    w.interpolate(_omega_exact(dim, R, eps))
    p = make_cfg(dim, "circle" if dim == 2 else "sphere", radius=R, eps=eps, h=h).physics
    c = fem.Constant(msh, -1.0)  # κ(−1) = 1
    val = comm.allreduce(fem.assemble_scalar(fem.form(E.bending_sharp_density(w, c, p, eps) * ufl.dx)),
                         op=MPI.SUM) * 2 ** dim
    exact = math.pi / R if dim == 2 else 8 * math.pi
    return val / exact - 1


def test_bending_sharp_sphere_3d(comm):
    """∫κω²/(2εη) of a sphere is 8πκ within 2 % at ε = 0.05 (octant, R = 0.5, band h = 0.025).

    The exact ω of the tanh profile is interpolated, so this pins the constant
    η and the profile (bending_energy_sharp), not the discrete Laplacian: the
    L² projection of η(f'/ε − εΔφ) of an interpolated profile carries an O(1)
    error of the P1 Laplacian (docs/membrane.md) until the step relaxes it.
    For a sphere the ε-correction vanishes (r² dr cancels 1/r²); what is left
    is the P1 error: measured −1.77 % at h/ε = 1/2 (−6.3 % at h/ε = 1).
    """
    err = bending_sharp(comm, 3, 0.5, EPS, 0.5)
    assert abs(err) < 0.02, f"sphere bending / 8πκ − 1 = {err:.4f}"


def test_bending_sharp_circle_2d(comm):
    """Circle R = 1: ∫κω²/(2εη) → πκ/R as ε → 0, at fixed h/ε = 1/4.

    The error is c·(h/ε)² (P1, the same for every ε at fixed h/ε) plus the
    continuum correction +2⟨s²⟩ε²/R² = 0.645 ε²/R² (the 1/r weight across the
    profile, ⟨s²⟩ = ∫s²sech⁴/∫sech⁴ = (π² − 6)/12). So the ε-part converges at
    rate 2, seen in the differences of successive errors; the P1 part is
    order 2 in h/ε. Measured at h/ε = 1/4: −0.148 %, −0.270 %, −0.298 %.
    """
    eps = (0.05, 0.025, 0.0125)
    errs = [bending_sharp(comm, 2, 1.0, e, 0.25) for e in eps]
    assert max(abs(e) for e in errs) < 0.005, f"circle bending / (πκ/R) − 1 = {errs}"
    d1, d2 = errs[0] - errs[1], errs[1] - errs[2]
    rate = math.log2(d1 / d2)
    assert 1.6 < rate < 2.6, f"rate in eps {rate:.2f} ({errs})"
    predicted = 0.645 * (eps[0] ** 2 - eps[2] ** 2)
    assert abs((errs[0] - errs[2]) / predicted - 1) < 0.2
    coarse = bending_sharp(comm, 2, 1.0, 0.025, 0.5)
    order = math.log2(abs(coarse) / abs(errs[1]))
    assert 1.7 < order < 2.6, f"order in h/eps {order:.2f}"


# ---------------------------------------------------------------- orders of the scheme
def relaxed_circle_S(comm, h_over_eps, R=0.8, steps=3):
    """S/(2πR) − 1 after a few steps, when the discrete profile has relaxed (quadrant mesh).

    ∫ζ of the 1D equilibrium profile is exactly 1 per unit length and has no
    first moment, so the continuum S is 2πR up to O(e^{−R/ε}): what is left is
    the spatial error of the scheme's discrete equilibrium."""
    cfg = make_cfg(2, "circle", radius=R, h=h_over_eps * EPS)
    st = vesicle_state(comm, cfg, [0.0, 0.0], [R + 0.5, R + 0.5])
    en = relax(st, cfg, steps)
    return en[-1]["S"] * 4 / (2 * math.pi * R) - 1


def time_errors(comm, dts, T, h=0.04):
    """‖φ_Δt(T) − φ_{Δt/2}(T)‖ for successive Δt on one ellipse mesh (quadrant)."""
    cfg = make_cfg(2, "ellipse", axes=(1.0, 0.7), h=h)
    st = vesicle_state(comm, cfg, [0.0, 0.0], [1.4, 1.1])
    phi0 = st.phi.x.array.copy()
    finals = []
    for dt in dts:
        st.phi.x.array[:] = phi0
        step = MembraneStep(st, cfg)
        for _ in range(round(T / dt)):
            step.advance(dt)
        finals.append(st.phi.x.array.copy())
        step.destroy()
    diff = fem.Function(st.V)
    out = []
    for a, b in zip(finals[:-1], finals[1:]):
        diff.x.array[:] = a - b
        out.append(l2(comm, diff))
    return out


def test_orders_fast(comm):
    """P1 and first-order Euler: S error falls ~4× per halving of h; φ(T) differences ~2× per halving of Δt."""
    e = [relaxed_circle_S(comm, r) for r in (0.5, 0.25)]
    p_space = math.log2(abs(e[0]) / abs(e[1]))
    assert 1.7 < p_space < 2.7, f"spatial order {p_space:.2f} ({e})"
    d = time_errors(comm, [0.1, 0.05, 0.025], T=0.4)
    p_time = math.log2(d[0] / d[1])
    assert 0.8 < p_time < 1.3, f"temporal order {p_time:.2f} ({d})"


@pytest.mark.slow
def test_orders_full(comm):
    """The same with four levels each; slopes by least squares."""
    ratios = [0.5, 0.25, 0.125, 0.0625]
    e = np.abs([relaxed_circle_S(comm, r) for r in ratios])
    p_space = -np.polyfit(np.log(ratios), np.log(e), 1)[0] * -1
    assert 1.8 < p_space < 2.5, f"spatial order {p_space:.2f} ({e})"
    dts = [0.2, 0.1, 0.05, 0.025, 0.0125]
    d = time_errors(comm, dts, T=0.8)
    p_time = np.polyfit(np.log(dts[:-1]), np.log(d), 1)[0]
    assert 0.9 < p_time < 1.2, f"temporal order {p_time:.2f} ({d})"


@pytest.mark.slow
def test_bending_sharp_sphere_relaxed_3d(comm):
    """The solver's own ω: a sphere relaxed by 3 steps of 10⁻³ (octant, R = 0.5, h = ε/2)
    reports 8πκ within 5 % (the projection noise of the initial ω is gone; what is left
    is the tension-driven adjustment of the profile, docs/membrane.md)."""
    cfg = make_cfg(3, "sphere", radius=0.5, h=EPS / 2)
    st = vesicle_state(comm, cfg, [0.0] * 3, [0.5 + 6 * EPS] * 3, band_eps=4.0, h_bulk=0.2)
    en = relax(st, cfg, 3)
    err = en[-1]["bending_sharp"] * 8 / (8 * math.pi) - 1
    assert abs(err) < 0.05, f"relaxed sphere bending / 8πκ − 1 = {err:.4f}"


def test_time_step_warnings(comm, caplog):
    """Δt above the measured bound warns at construction; the paper's wide profile at
    Δt = 10⁻² (measured to explode) is flagged by the area-feedback check in its first step."""
    cfg = make_cfg(2, "ellipse", axes=(1.0, 0.7), h=0.04, dt=30.0)
    st = vesicle_state(comm, cfg, [0.0, 0.0], [1.4, 1.1])
    with caplog.at_level(logging.WARNING, logger="femvesicle"):
        MembraneStep(st, cfg).destroy()
    assert "exceeds" in caplog.text
    caplog.clear()
    st.phi.interpolate(lambda x: np.tanh(-geometry.signed_distance(x, cfg.vesicle, 2) / (2 * SQ2 * EPS)))
    set_reference_area(st, cfg)
    with caplog.at_level(logging.WARNING, logger="femvesicle"):
        relax(st, cfg.replace(time={"dt": 1e-2}), 1)
    assert "explicit area tension" in caplog.text
