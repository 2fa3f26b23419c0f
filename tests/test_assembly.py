"""Each step's assembled system equals the same equations written here as plain UFL
(the paper's Steps 1 and 3, MODEL.md), and with walls_periodic the MPC-reduced
system is KᵀAK of the plain one (dolfinx_mpc's compare_mpc_lhs / compare_mpc_rhs).

The forms here are written out by hand on purpose: forms/ derives its terms from
the laws in forms/energy.py, and these tests check that derivation against the
equations as the paper writes them.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx_mpc.utils.test import compare_mpc_lhs, compare_mpc_rhs
from petsc4py import PETSc

import dolfinx.fem.petsc  # noqa: F401
from femvesicle.composition import CompositionStep
from femvesicle.fluid import FluidStep
from femvesicle.forms.composition import composition_forms
from femvesicle.membrane import MembraneStep
from helpers import setup

ETA = 3 / (2 * math.sqrt(2))
COARSE = ["mesh.h_membrane=0.2", "mesh.h_bulk=0.4", "interface.eps_phi=0.1", "interface.eps_c=0.1",
          "physics.kappa_B=0.6", "physics.sigma_S=0.8", "physics.Ca=2.0", "composition.a_ld=0.4",
          "physics.flow='shear'"]


def state(boundary):
    cfg, st, _ = setup(COARSE + [f"physics.boundary='{boundary}'"])
    st.omega.interpolate(lambda x: np.cos(x[0]) * np.exp(-x[1] ** 2))
    st.omega_c.interpolate(lambda x: 0.3 * np.sin(2 * x[1]))
    st.u.interpolate(lambda x: np.stack([x[1] + 0.1 * np.sin(x[0]), 0.2 * np.cos(x[1])]))
    st.lam.interpolate(lambda x: 0.5 * np.sin(x[0] + x[1]))
    st.g.interpolate(lambda x: x[0] * x[1])
    return cfg, st


def plain_membrane(W, st, cfg, b_n, tau, dt, inflow):
    """Step 1 exactly as MODEL.md writes it (φ row times Δt, Δ integrated by parts)."""
    p, eps = cfg.physics, cfg.interface.eps_phi
    (phi, om, g), (v, q, r) = ufl.TrialFunctions(W), ufl.TestFunctions(W)
    phi_n, c_n, u_n = st.phi, st.c, st.u
    grad, inner, dx = ufl.grad, ufl.inner, ufl.dx
    m = (1 - phi_n**2) ** 2
    f1, f2 = phi_n**3 - phi_n, 3 * phi_n**2 - 1
    k = (1 + c_n) / 2 * p.kappa_B + (1 - c_n) / 2
    b = b_n + tau
    a = (phi * v + dt / p.Pe * m * inner(grad(g), grad(v))
         + om * q - ETA * (f2 * phi * q / eps + eps * inner(grad(phi), grad(q)))
         + g * r - b * om * r - (k * ETA * f2 / eps**2 * om * r + ETA * inner(grad(k * om), grad(r))) / p.Ca) * dx
    L = (phi_n * v - dt * ufl.div(phi_n * u_n) * v + ETA * (f1 - f2 * phi_n) * q / eps
         - ETA * eps * inner(grad(b_n), grad(phi_n)) * r) * dx
    if inflow:
        n = ufl.FacetNormal(W.mesh)
        L -= dt * ufl.min_value(ufl.dot(u_n, n), 0.0) * (-1.0 - phi_n) * v * ufl.ds
    return a, L


def plain_tentative_velocity(Vu, st, cfg, phi_P, dt):
    """The tentative velocity of MODEL.md Step 3 with F = g∇φ − ζc∇ω_c and ∇·(ζPλ) by parts."""
    p, eps = cfg.physics, cfg.interface.eps_phi
    u, v = ufl.TrialFunction(Vu), ufl.TestFunction(Vu)
    inner, grad, dx = ufl.inner, ufl.grad, ufl.dx
    phi = st.phi
    zeta = ETA * ((1 - phi**2) ** 2 / 4 / eps + eps * inner(grad(phi), grad(phi)) / 2)
    mu = (1 + phi) / 2 * p.mu_ratio + (1 - phi) / 2
    gP = grad(phi_P)
    n = -gP / ufl.sqrt(inner(gP, gP) + 1e-6)
    P = ufl.Identity(2) - ufl.outer(n, n)
    F = st.g * grad(phi) - zeta * st.c * grad(st.omega_c)
    a = inner(u, v) / dt * dx + mu * inner(ufl.sym(grad(u)), ufl.sym(grad(v))) / p.Re * dx
    L = (inner(st.u, v) / dt + inner(ufl.outer(st.u, st.u), grad(v)) - inner(grad(st.p), v)
         + inner(F, v) / p.Re - zeta * st.lam * inner(P, grad(v))) * dx
    return a, L


def assembled(a, L, bcs=()):
    A = fem.petsc.assemble_matrix(fem.form(a), bcs=list(bcs))
    A.assemble()
    b = fem.petsc.assemble_vector(fem.form(L))
    if bcs:
        fem.petsc.apply_lifting(b, [fem.form(a)], [list(bcs)])
    b.ghostUpdate(addv=PETSc.InsertMode.ADD, mode=PETSc.ScatterMode.REVERSE)
    if bcs:
        fem.petsc.set_bc(b, list(bcs))
    return A, b


def relative_difference(A, B):
    D = A.copy()
    D.axpy(-1.0, B)
    return D.norm() / B.norm()


def membrane_system(boundary):
    cfg, st = state(boundary)
    step = MembraneStep(st, cfg)
    dt = 2e-3
    step.dt.value = dt
    step.tau.value = 0.7
    step._b()
    step.system.assemble_matrix()
    step.system.assemble_rhs()
    a, L = plain_membrane(step.W, st, cfg, step._b.out, step.tau, dt, inflow=boundary == "box_shear")
    return step, assembled(a, L)


@pytest.mark.mpi
def test_membrane_matrix_matches_plain_ufl():
    step, (A, b) = membrane_system("box_shear")
    assert relative_difference(step.system.A, A) < 1e-12
    b.axpy(-1.0, step.system.b)
    assert b.norm() < 1e-12 * step.system.b.norm()
    step.destroy()


@pytest.mark.mpi
def test_membrane_periodic_system_is_the_reduced_plain_one():
    step, (A, b) = membrane_system("walls_periodic")
    mpc = step.space.mpc
    assert step.space.num_slaves > 0
    compare_mpc_lhs(A, step.system.A, mpc)
    compare_mpc_rhs(b, step.system.b, mpc)
    step.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("boundary", ["box_shear", "walls_periodic"])
def test_tentative_velocity_matches_plain_ufl(boundary):
    """The ũ system (Dirichlet walls; MPC-reduced with walls_periodic)."""
    cfg, st = state(boundary)
    cfg = cfg.replace(physics={"mu_ratio": 3.0})
    fl = FluidStep(st, cfg)
    dt = 1e-3
    fl.dt.value = dt
    fl.velocity.assemble_matrix()
    fl.velocity.assemble_rhs()
    a, L = plain_tentative_velocity(st.Vu, st, cfg, fl.phi_P, dt)
    A, b = assembled(a, L, fl.boundary.bcs_u)
    if boundary == "box_shear":
        assert relative_difference(fl.velocity.A, A) < 1e-12
        b.axpy(-1.0, fl.velocity.b)
        assert b.norm() < 1e-12 * fl.velocity.b.norm()
    else:
        compare_mpc_lhs(A, fl.velocity.A, fl.boundary.mpc_u)
        compare_mpc_rhs(b, fl.velocity.b, fl.boundary.mpc_u)
    fl.destroy()


@pytest.mark.mpi
def test_composition_periodic_system_is_the_reduced_plain_one():
    """(The plain composition form itself is checked in test_composition.py.)"""
    cfg, st = state("walls_periodic")
    step = CompositionStep(st, cfg)
    step.assemble(1e-3)
    a, L = composition_forms(step.W, st.c, st.phi, step.phi_n, st.omega, st.u, cfg.physics,
                             cfg.interface.eps_phi, cfg.interface.eps_c, step.dt, step.delta)
    A, b = assembled(a, L)
    compare_mpc_lhs(A, step.A, step.space.mpc)
    compare_mpc_rhs(b, step.b, step.space.mpc)
    step.destroy()
