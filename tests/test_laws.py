"""One definition per law: editing κ(c) or σ(c) in forms/energy.py changes the steps.

The laws are replaced here by nonlinear ones (monkeypatching ``energy.kappa`` and
``energy.sigma``, what a user does by editing them). The composition step's
chemical potential, the membrane step's bending term and the diagnostics must
follow: their assembled derivative terms equal central finite differences of the
energy written with the same laws, and the no-flow free energy still decreases.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI

from femvesicle import config, geometry
from femvesicle.composition import CompositionStep
from femvesicle.forms import energy as E
from femvesicle.forms.composition import QUADRATURE_DEGREE
from femvesicle.forms.membrane import bending_variation
from femvesicle.initial import phi_profile, set_omega, set_reference_area
from femvesicle.membrane import MembraneEnergy
from femvesicle.state import State
from femvesicle.stepper import NoFlow

COMM = MPI.COMM_WORLD


def kappa_geometric(c, kappa_B):
    """κ = κ_B^((1+c)/2): 1 at c = −1, κ_B at c = +1, positive for every c (c is a harmonic
    extension off the membrane and leaves [−1, 1] there; a law that turns negative there,
    such as a quadratic, makes the bending term indefinite and the run explode)."""
    return ufl.exp((1 + c) / 2 * math.log(kappa_B))


def sigma_smooth(c, sigma_S):
    """σ = 1 + (σ_S − 1)(1 + tanh c)/2-like, positive and bounded for every c."""
    return 1 + (sigma_S - 1) * (1 + ufl.tanh(c)) / 2


@pytest.fixture
def nonlinear_laws(monkeypatch):
    monkeypatch.setattr(E, "kappa", kappa_geometric)
    monkeypatch.setattr(E, "sigma", sigma_smooth)


def ellipse_state(cfg, n=40, c_amplitude=1.0):
    msh = mesh.create_rectangle(COMM, [[-1.5, -1.5], [1.5, 1.5]], [n, n])
    st = State.on_mesh(msh)
    eps = cfg.interface.eps_phi
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, cfg.vesicle, 2), eps))
    st.c.interpolate(lambda x: c_amplitude * np.tanh((x[0] - 0.2) / (math.sqrt(2) * cfg.interface.eps_c)))
    set_omega(st, cfg, method="projection")
    set_reference_area(st, cfg)
    return st


def make_cfg(**physics):
    phys = {"kappa_B": 0.4, "sigma_S": 0.6, "Ca": 2.0, "Cs": 3.0, "Cn": 0.3, "M_s": 100.0, **physics}
    return config.from_dict({"mesh": {"h_membrane": 0.1, "h_bulk": 0.25},
                             "vesicle": {"shape": "ellipse", "axes": [1.0, 0.6]},
                             "interface": {"eps_phi": 0.1, "eps_c": 0.1, "delta_zeta": 1e-14},
                             "physics": phys, "time": {"dt": 1e-3}})


def assemble(form) -> float:
    return COMM.allreduce(fem.assemble_scalar(fem.form(form)), op=MPI.SUM)


def directions(V, k=3, seed=1):
    """Smooth test directions in V (interpolated trigonometric fields)."""
    out = []
    for j in range(k):
        v = fem.Function(V)
        v.interpolate(lambda x, j=j: np.sin((j + 1) * x[0] + 0.3) * np.cos((2 - j) * x[1] + 0.1 * j))
        out.append(v)
    return out


def central_difference(F, h=1e-4):
    """(F(h) − F(−h))/(2h) for F quartic in h at most: error O(h²)·F''' ~ 1e-8 relative."""
    return (F(h) - F(-h)) / (2 * h)


def test_composition_chemical_potential_is_the_c_derivative(nonlinear_laws):
    """The ω_c row of the assembled composition system at (c = cⁿ, ω_c = 0) is minus the first
    variation δE/δc of the bending, surface and line energies at fixed φ, ω (the linearization
    about cⁿ is exact there), with the κ'' and σ'' terms of the edited laws in the matrix. The
    bending part's variation is weighted by energy.membrane_weight(ζ_φ) (1 on the membrane, 0
    off it): it is the derivative along w·v, and differs from the unweighted one by 0.7-0.9 %
    here, at ε = 0.1 (the outer profile |φ| ≳ 0.98 of these smooth directions)."""
    check_chemical_potential(make_cfg(), weight_effect=0.015)


def test_saturated_laws_chemical_potential_is_the_c_derivative():
    """The same with the paper's linear laws read through saturate(c, 0.1) and c spanning
    [−1.8, 1.8], so that the directions cross c = ±1, where the saturation starts, and reach
    where it has flattened κ and σ (their c-derivative there is sech²((|c| − 1)/δ) of the
    linear one)."""
    cfg = make_cfg(c_saturation=0.1)
    st = check_chemical_potential(cfg, c_amplitude=1.8)
    c = st.c.x.array
    assert (c > 1.5).any() and (c < -1.5).any() and (np.abs(c) < 1).any()


def test_saturate_is_c_on_its_range_and_bounded_outside():
    """saturate(c, δ): c on [−1, 1], within 1 + δ outside, value and slope continuous at ±1 (the
    slope 1 on both sides), odd; the UFL expression and the numeric one agree. Through it κ stays
    positive where the linear law is negative (κ_B = 0.25: κ = 0 at c = 5/3)."""
    delta = 0.1
    c = np.linspace(-4.0, 4.0, 801)
    s = E.saturate(c, delta)
    inside = np.abs(c) <= 1
    assert np.array_equal(s[inside], c[inside])
    assert np.abs(s).max() <= 1 + delta and np.abs(s).max() > 1 + 0.99 * delta
    assert np.allclose(E.saturate(-c, delta), -s, atol=1e-15)
    for edge in (-1.0, 1.0):
        for side in (-1e-7, 1e-7):
            assert E.d(E.saturate, np.array(edge + side), delta) == pytest.approx(1.0, abs=1e-6)
            assert E.saturate(np.array(edge + side), delta) == pytest.approx(edge + side, abs=1e-12)
    assert E.saturate(c, 0.0) is c  # δ = 0: the paper's laws
    msh = mesh.create_interval(COMM, 40, [-4.0, 4.0])
    V = fem.FunctionSpace(msh, ("Lagrange", 1))
    ch = fem.Function(V)
    ch.interpolate(lambda x: x[0])
    assert assemble(E.saturate(ch, delta) ** 2 * ufl.dx) == pytest.approx(
        assemble(ufl.conditional(ufl.lt(abs(ch), 1), ch, 0) ** 2 * ufl.dx)
        + 2 * np.trapz(E.saturate(np.linspace(1, 4, 30001), delta) ** 2, np.linspace(1, 4, 30001)), rel=1e-4)
    # far out, where an iterate of a diverging Newton step can put c, the derivatives stay finite
    # (UFL's tanh' is 2cosh(y)/(cosh(2y) + 1): NaN once cosh overflows, unless y is capped)
    far = fem.Function(V)
    far.interpolate(lambda x: 125 * x[0])
    for order in (1, 2):
        assert np.isfinite(assemble(E.d(lambda s: E.saturate(s, delta), far, order=order) * ufl.dx))
    phys = make_cfg(kappa_B=0.25, sigma_S=0.25, c_saturation=delta).physics
    assert E.kappa(3.0, 0.25) < 0 and E.sigma(3.0, 0.25) < 0
    assert E.kappa_of(np.array(3.0), phys) >= E.kappa(1 + delta, 0.25) > 0
    assert E.sigma_of(np.array(3.0), phys) > 0


def check_chemical_potential(cfg, c_amplitude=1.0, weight_effect=None):
    st = ellipse_state(cfg, c_amplitude=c_amplitude)
    step = CompositionStep(st, cfg)
    step.assemble(1e-3)
    p, i = cfg.physics, cfg.interface
    dx = ufl.dx(metadata={"quadrature_degree": QUADRATURE_DEGREE})  # the step's rule: FD is then exact

    c_dofs, omega_c_dofs = step.system._maps
    x = step.system.w
    x.x.array[:] = 0.0
    x.x.array[c_dofs] = st.c.x.array  # (c, ω_c) = (cⁿ, 0)
    r = step.A.createVecRight()
    step.A.mult(x.vector, r)
    r.axpy(-1.0, step.b)
    n_own = st.V.dofmap.index_map.size_local
    c0, c_h = st.c.x.array.copy(), fem.Function(st.V)

    w = E.membrane_weight(E.zeta(st.phi, i.eps_phi))
    for v in directions(st.V):
        def energy(h, v=v, bending_weight=w):
            c_h.x.array[:] = c0 + h * v.x.array
            c_w = st.c + h * bending_weight * v  # the bending energy's c moved along w·v
            return assemble((E.bending_density(st.omega, c_w, p, i.eps_phi)
                             + E.surface_density(st.phi, c_h, p, i.eps_phi)
                             + E.line_density(st.phi, c_h, p, i.eps_phi, i.eps_c)) * dx)
        assembled = -COMM.allreduce(float(r.array_r[omega_c_dofs[:n_own]] @ v.x.array[:n_own]), op=MPI.SUM)
        assert assembled == pytest.approx(central_difference(energy), rel=1e-6)
        # the weight's size: the bending part alone, weighted against unweighted
        if weight_effect is not None:
            bending = [assemble(E.d(lambda s: E.bending_density(st.omega, s, p, i.eps_phi), st.c) * bw * v * dx)
                       for bw in (w, 1.0)]
            assert bending[0] == pytest.approx(bending[1], rel=weight_effect)
    r.destroy()
    step.destroy()
    return st


def test_bending_term_of_g_is_the_chain_rule_through_omega(nonlinear_laws):
    """The bending part of the g row is ∫X·(∂ω_rhs/∂φ)[r] with X = ∂e_bend/∂ω: X matches the
    finite difference of the bending energy in ω, and the row that of ∫ω_rhs(φ + h r, X) in φ."""
    cfg = make_cfg()
    st = ellipse_state(cfg)
    p, eps = cfg.physics, cfg.interface.eps_phi
    dx = ufl.dx(metadata={"quadrature_degree": 8})
    X = E.d(lambda w: E.bending_density(w, st.c, p, eps), st.omega)  # a function of ω, c only
    phi0, om0 = st.phi.x.array.copy(), st.omega.x.array.copy()
    for s in directions(st.V):
        def bend(h, s=s):
            st.omega.x.array[:] = om0 + h * s.x.array
            return assemble(E.bending_density(st.omega, st.c, p, eps) * dx)
        fd = central_difference(bend)
        st.omega.x.array[:] = om0
        assert assemble(X * s * dx) == pytest.approx(fd, rel=1e-6)
    for r in directions(st.V):
        def weak_omega(h, r=r):
            st.phi.x.array[:] = phi0 + h * r.x.array
            return assemble(E.omega_rhs(st.phi, X, eps) * dx)
        fd = central_difference(weak_omega)
        st.phi.x.array[:] = phi0
        assert assemble(bending_variation(st.phi, st.omega, st.c, r, p, eps) * dx) == pytest.approx(fd, rel=1e-6)


def relax_no_flow(cfg, steps=15, dt=2e-3):
    """F (MembraneEnergy, the laws in force) after each of ``steps`` membrane + composition steps."""
    st = ellipse_state(cfg)
    stepper = NoFlow(st, cfg)
    energy = MembraneEnergy(st, cfg, space=stepper.membrane.scalar_space)
    F = [energy()["total"]]
    for _ in range(steps):
        stepper.advance(dt)
        F.append(energy()["total"])
    return np.array(F), st.c.x.array.copy()


def test_no_flow_energy_decreases_with_nonlinear_laws(monkeypatch):
    """Membrane + composition steps without flow: F with the edited κ, σ is non-increasing at
    every step, and the composition evolves differently from the linear laws' (the edit acts)."""
    cfg = make_cfg()
    _, c_linear = relax_no_flow(cfg)
    monkeypatch.setattr(E, "kappa", kappa_geometric)
    monkeypatch.setattr(E, "sigma", sigma_smooth)
    F, c_nonlinear = relax_no_flow(cfg)
    assert np.diff(F).max() <= 1e-12 * abs(F[0]), f"F increased: {np.diff(F).max():.3e}"
    assert F[-1] < F[0]
    change = COMM.allreduce(float(np.abs(c_nonlinear - c_linear).max()), op=MPI.MAX)
    assert change > 1e-4, change


@pytest.mark.parametrize("theta", [0.3, 0.5, 0.7])
def test_log_well_has_the_double_wells_minima_and_line_tension(theta):
    """f_log (physics.c_potential = "log"): minima f = f' = 0 at c = ±1 (the phases keep the
    paper's κ(±1), σ(±1)), even, positive between, and ∫₋₁¹ √(2f) dc = 2√2/3 as for the double
    well, so that η = 3/(2√2) still normalizes ζ_c and Cn is the same line tension. Its
    singular bound 1/c* is where θ artanh(x) = x puts the minima of the unscaled well."""
    cs, _, _ = E.log_well_constants(theta)
    assert theta * math.atanh(cs) == pytest.approx(cs, rel=1e-12)
    fl = lambda s: E.f_log(s, theta)  # noqa: E731
    for edge in (-1.0, 1.0):
        assert fl(edge) == pytest.approx(0.0, abs=1e-12)
        assert E.d(fl, edge) == pytest.approx(0.0, abs=1e-10)
    c = np.linspace(-0.999, 0.999, 2001)
    assert (fl(c) > 0).all() and np.allclose(fl(-c), fl(c), atol=1e-14)
    x, w = np.polynomial.legendre.leggauss(400)
    assert float(np.sum(w * np.sqrt(2 * np.maximum(fl(x), 0)))) == pytest.approx(2 * math.sqrt(2) / 3, rel=1e-10)
    # the quartic's own value, the reference of the normalization
    assert float(np.sum(w * np.sqrt(2 * E.f(x)))) == pytest.approx(2 * math.sqrt(2) / 3, rel=1e-12)
    with pytest.raises(ValueError, match="theta"):
        E.log_well_constants(1.0)


def test_log_well_continuation_is_twice_differentiable_and_stiff():
    """Past |c* c| = 1 − LOG_CUT the well is its Taylor polynomial: f, f' and f'' continuous
    there (one-sided values agree to the step), f'' of the order A c*² θ/(2 LOG_CUT) beyond
    it, so that f' grows steeply past the bound 1/c*; the UFL expression and the numeric one
    agree, and stay finite far out, where a Newton iterate can put c."""
    theta = 0.5
    cs, A, _ = E.log_well_constants(theta)
    fl = lambda s: E.f_log(s, theta)  # noqa: E731
    fp = lambda s: E.d(fl, s)  # noqa: E731
    b = (1 - E.LOG_CUT) / cs
    stiff = A * cs**2 * theta / (2 * E.LOG_CUT)
    step = 1e-9
    for sign in (-1.0, 1.0):
        lo, hi = sign * (b - step), sign * (b + step)
        # a jump would show as a difference far above the one the slope makes over 2·step
        assert abs(fl(hi) - fl(lo)) <= 1.01 * abs(fp(sign * b)) * 2 * step
        assert abs(fp(hi) - fp(lo)) <= 1.01 * stiff * 2 * step
        h = 1e-7  # f'' continuous: one-sided difference quotients of f' agree
        assert (fp(hi + h) - fp(hi)) / h == pytest.approx((fp(lo) - fp(lo - h)) / h, rel=1e-3)
    assert (fp(b + 0.01) - fp(b)) / 0.01 == pytest.approx(stiff, rel=1e-3)
    assert fp(1 / cs) > 1.0 and fp(1 / cs + 0.05) > 0.05 * stiff
    msh = mesh.create_interval(COMM, 2400, [-1.2, 1.2])
    V = fem.FunctionSpace(msh, ("Lagrange", 1))
    ch = fem.Function(V)
    ch.interpolate(lambda x: x[0])
    xs = np.linspace(-1.2, 1.2, 240001)
    dx = ufl.dx(metadata={"quadrature_degree": 6})
    assert assemble(E.f_log(ch, theta) * dx) == pytest.approx(np.trapz(fl(xs), xs), rel=1e-6)
    assert assemble(E.d(fl, ch) ** 2 * dx) == pytest.approx(np.trapz(fp(xs) ** 2, xs), rel=1e-5)
    far = fem.Function(V)
    far.interpolate(lambda x: 100 * x[0])
    for order in (0, 1, 2):
        assert np.isfinite(assemble((E.f_log(far, theta) if order == 0 else E.d(fl, far, order=order)) * ufl.dx))


def test_log_well_is_read_by_the_line_energy_and_zeta_c():
    """physics.c_potential selects the well of ζ_c: the line energy and the perimeter read
    f_log with "log" and the double well by default, and they differ where c is between the
    phases."""
    quartic = make_cfg()
    # the laws read only the physics: the log well's step (c_well = "implicit", the coupled
    # step) is not needed to evaluate them
    log = dataclasses.replace(quartic, physics=dataclasses.replace(quartic.physics, c_potential="log"))
    st = ellipse_state(quartic)
    i = quartic.interface
    lines = [assemble(E.line_density(st.phi, st.c, cfg.physics, i.eps_phi, i.eps_c) * ufl.dx) for cfg in (quartic, log)]
    per = assemble(E.perimeter_density(st.phi, st.c, i.eps_phi, i.eps_c, log.physics) * ufl.dx)
    by_hand = assemble(E.zeta(st.phi, i.eps_phi) * E.ETA * (E.f_log(st.c, 0.5) / i.eps_c + i.eps_c
                       * ufl.inner(ufl.grad(st.c), ufl.grad(st.c)) / 2) * ufl.dx)
    assert per == pytest.approx(by_hand, rel=1e-12)
    assert lines[1] == pytest.approx(log.physics.Cn * by_hand, rel=1e-12)
    assert abs(lines[1] - lines[0]) > 1e-3 * lines[0]
