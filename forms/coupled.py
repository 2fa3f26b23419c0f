"""The implicitly coupled membrane–flow–composition step (solver.coupling = "implicit", docs/implicit.md).

Backward Euler in (u, p, φ, ω, g, λ, c, ω_c, b̃)ⁿ⁺¹ on P2ᵈ × P1 × Pk⁷ (Taylor–Hood for
u, p; k = mesh.degree; with mesh.velocity_degree = 1 the equal-order P1ᵈ × P1, stabilized
below), solved as one nonlinear system per step by Newton's method
with the exact Jacobian (``ufl.derivative`` of ``coupled_residual``). Only the
advection ∇·(uⁿ⊗uⁿ), the penalty tension τ_pen, and (as in the paper's Step 2) the
mobility m(cⁿ), κ'(cⁿ), σ'(cⁿ) and the Taylor expansion of f'(c) about cⁿ (or its stabilized
form, interface.c_well) are from tⁿ; with interface.c_well = "implicit" f'(c) is taken at
the iterate (the log well, physics.c_potential = "log").
The momentum equation is multiplied by Re (viscous units: p̂ = Re p, λ̂ = Re λ):

    Re (u − uⁿ)/Δt + Re ∇·(uⁿ⊗uⁿ) = ∇·(μ(φ)D(u)) − ∇p̂ + ∇·(ζ(φ)P(φ)λ̂) − φ∇g − ζ(φ)c∇ω_c
    ∇·u = 0                    (P1–P1: ∇·u = ∇·(β h_K²/μ(φⁿ) ∇p̂), Brezzi–Pitkäranta)
    (φ − φⁿ)/Δt + ∇·(φu) = (1/Pe) ∇·(m(φ)∇g)
    ω = η (f'(φ)/ε − εΔφ)
    g = (b̃ + τ) ω + δE_bend/δφ − η ε ∇b̃·∇φ        (as Step 1, at φ = φⁿ⁺¹)
    b̃ = P_k(−ω_c c + Cs σ(c) + Cn ζ_c(c))         (L² projection to Pk)
    ξ ε_φ² ∇·(φ²∇λ̂) + ζ(φ) P(φ):∇u = 0
    (ζ(φ)c − ζ(φⁿ)cⁿ)/Δt + ∇·(ζ(φ)c u) = (1/Pe_Γ) ∇·(ζ(φ)m(cⁿ)∇ω_c)
    ζ(φ)ω_c = e_κσ'(cⁿ) + Cn η_c [ζ(φ)(f'(cⁿ) + f''(cⁿ)(c − cⁿ))/ε_c − ε_c ∇·(ζ(φ)∇c)]

and, with the area multiplier, τ = τⁿ_pen + τ_S with S(φⁿ⁺¹) = S₀ (one more scalar
unknown, a Schur step in each Newton iteration, femvesicle/coupled.py).

b̃ is an unknown, the projection of its expression at the iterate: it contains |∇c|²
(in ζ_c), whose gradient, which ∇b̃ needs, a P1 c does not have; Step 1 projects b̃ⁿ
the same way. (The weak form of the same term, the variation η∫(f'(φ)b̃r/ε +
εb̃∇φ·∇r) of ∫b̃ζ(φ), needs no projection but was less accurate on coarse meshes:
docs/implicit.md, "The composition in the system".) Why the composition is in the system: taken
from tⁿ (a composition step after the coupled one) it is unstable at large line tension
(Cn = 8: ω_c at a membrane node flipped sign and doubled every step at any Δt tried,
docs/implicit.md).

Two transports and two forces are one form each with its arguments exchanged:
T(u; ψ) = ∫∇·(φu)ψ (the φ transport; −T(v; g) = −∫φ∇g·v up to a pressure gradient the
paper's g∇φ) and K(u; q) = −∫ζ(φ)c u·∇q (the c transport, ∇·(ζcu) by parts; −K(v; ω_c)
= ∫ζc∇ω_c·v, the composition force). Testing the φ row with g, the c row with ω_c and
the momentum with Δt·u cancels them exactly, at the same iterate, whatever Δt (the
discrete energy law in docs/implicit.md). The P1–P1 stabilization keeps that law: testing
the continuity row with p̂ turns −∫p̂∇·u into +∫β h_K²/μ |∇p̂|² ≥ 0, one more dissipation
(docs/implicit.md, "The P1–P1 velocity"). The λ̂ row is the transpose of λ̂'s momentum
term minus C = ξε²∫φ²∇λ̂·∇w, so λ̂ only dissipates (∫ζPλ̂:∇u = λ̂ᵀCλ̂ ≥ 0). ∫φ is
conserved exactly (ψ = 1: ∫∇·(φu) = ∮φu·n = 0 on walls and periodic faces), ∫ζ(φ)c
at convergence (q_c = 1 in the c row; ζ(φ)c is not linear, so each Newton update keeps
it to first order).

Weak residual, tests (v, q, ψ, χ, r, w, q_c, v_c, s_b), v = 0 on Dirichlet walls, δ =
interface.delta_zeta as in forms/composition.py::

    ∫ Re (u − uⁿ)·v/Δt − Re (uⁿ⊗uⁿ):∇v + μ D(u):D(v) − p̂ ∇·v + λ̂ ζ P:∇v − ∇·(φv) g
        + ζ c ∇ω_c·v − q ∇·u  [− β h_K²/μ(φⁿ) ∇p̂·∇q, P1–P1]
    + ∫ (φ − φⁿ) ψ + Δt ∇·(φu) ψ + Δt/Pe m(φ) ∇g·∇ψ  [− box_shear inflow]
    + ∫ ω χ − η (f'(φ) χ/ε + ε ∇φ·∇χ)
    + ∫ g r − (b̃ + τ) ω r − bending_variation(φ; ω, c, r) + η ε ∇b̃·∇φ r
    + ∫ ζ P:∇u w − ξ ε² φ² ∇λ̂·∇w
    + ∫ (ζ c − ζⁿ cⁿ) q_c − Δt ζ c u·∇q_c + Δt/Pe_Γ (ζ m(cⁿ) + δ) ∇ω_c·∇q_c
    + ∫ ζ ω_c v_c − composition.chemical_potential(c; cⁿ, ω, ζ, v_c)
    + ∫ (b̃ − b_expression(c, ω_c)) s_b = 0
"""
from __future__ import annotations

import ufl

from femvesicle.forms import energy as E
from femvesicle.forms.composition import chemical_potential, quadrature_degrees
from femvesicle.forms.fluid import D, P
from femvesicle.forms.membrane import b_expression, bending_variation, inflow_correction

#: The unknowns, in the order of the mixed space (and of the fieldsplit names).
FIELDS = ("u", "p", "phi", "omega", "g", "lam", "c", "omega_c", "b")

#: β of the Brezzi–Pitkäranta term β h_K²/μ(φⁿ) ∫∇p̂·∇q (P1–P1 velocity only), h_K the cell
#: diameter. Small, because p̂ carries the layer ∇(φg) of the force −φ∇g and the term acts on
#: it: at 0.001 θ(t) is within 0.12° of Taylor–Hood's, at 0.1–0.4 up to 0.5° off
#: (docs/implicit.md, "The P1–P1 velocity"). Editable here.
PRESSURE_STABILIZATION = 0.001


def mixed_element(mesh, degree: int = 1, velocity_degree: int = 2) -> ufl.MixedElement:
    """Pmᵈ × P1 × Pk⁷ for (u, p, φ, ω, g, λ, c, ω_c, b̃), k = degree, m = velocity_degree
    (2: Taylor–Hood; 1: equal order, stabilized in ``coupled_residual``)."""
    cell = mesh.ufl_cell()
    Pk = ufl.FiniteElement("Lagrange", cell, degree)
    return ufl.MixedElement([ufl.VectorElement("Lagrange", cell, velocity_degree),
                             ufl.FiniteElement("Lagrange", cell, 1), Pk, Pk, Pk, Pk, Pk, Pk, Pk])


def pressure_stabilization(p, q, phi, mu_ratio, mesh, beta: float | None = None):
    """β h_K²/μ(φ) ∇p̂·∇q: the Brezzi–Pitkäranta term of the equal-order P1–P1 pair (φ = φⁿ
    in the step: with a constant μ ratio the φ-derivative of 1/μ(φ) is a literal FFCx 0.5
    cannot compile, and the weight needs no Newton update). It
    enters the continuity row with a minus sign (∇·u = ∇·(β h_K²/μ ∇p̂)), so the p̂ block is
    negative semidefinite and, tested with p̂, it is a dissipation. It is consistent only to
    O(h²) (the exact p̂ does not satisfy it); the momentum rows are untouched."""
    h = ufl.CellDiameter(mesh)
    beta = PRESSURE_STABILIZATION if beta is None else beta
    return beta * h**2 / E.mu(phi, mu_ratio) * ufl.inner(ufl.grad(p), ufl.grad(q))


def transport(phi, u, psi):
    """T(u; ψ) = ∇·(φu) ψ: the φ transport by u, and (as −T(v; g)) the force on the fluid."""
    return ufl.div(phi * u) * psi


def surface_transport(z, c, u, q):
    """K(u; q) = −ζ c u·∇q: the c transport ∇·(ζcu) by parts (ζ ≈ 0 on ∂Ω), and (as
    −K(v; ω_c) = ζc∇ω_c·v) the composition force on the fluid."""
    return -z * c * ufl.inner(u, ufl.grad(q))


def _as_constants(phys, mesh, names):
    """phys with the parameters ``names`` as fem.Constant. Why: at σ_S = 1 (κ_B = 1) the
    c-derivative of σ(c) (κ(c)) is v/2 − v/2, which UFL does not fold to zero and FFCx 0.5
    cannot compile ("'LiteralFloat' object has no attribute 'args'"); with σ_S and κ_B
    Constants the terms stay symbolic (and are zero at run time)."""
    from types import SimpleNamespace

    from dolfinx import fem

    return SimpleNamespace(**{**vars(phys), **{n: fem.Constant(mesh, float(getattr(phys, n))) for n in names}})


def coupled_residual(W, w, s, tau, dt, phys, eps, eps_c, delta, qdeg: int | None = None, u_inflow=None,
                     degree: int = 1, c_well: str = "taylor"):
    """The residual F(w; tests) of the fully implicit coupled step on W (``mixed_element``):
    backward Euler in (u, p, φ, ω, g, λ, c, ω_c, b̃), with the iterate's φ and c everywhere
    except the Step 2 laws noted in the module docstring (m(cⁿ), e_κσ'(cⁿ), f'(c) about cⁿ).

    Args:
        w: the unknown (a Function on W; its split gives u, p̂, φ, ω, g, λ̂, c, ω_c, b̃).
        s: the State (φⁿ, cⁿ, uⁿ are read from it).
        tau: the tension τ (a Constant: the penalty's and the area multiplier's).
        dt: Δt (fem.Constant).
        phys: PhysicsConfig (Re, Pe, Pe_Gamma, Ca, Cs, Cn, κ_B, σ_S, mu_ratio, xi).
        eps, eps_c: ε_φ, ε_c.
        delta: the ζ regularization of the composition's elliptic terms (fem.Constant).
        qdeg: quadrature degree (None: UFL's estimate).
        u_inflow: the wall velocity on in/outflow faces (box_shear), or None.
        degree: k, for the c time derivative's quadrature (6k: ∫ζc exact,
            forms.composition.quadrature_degrees).
        c_well: the linearization of f'(c) about cⁿ (forms.composition.chemical_potential).
    """
    u, p, phi, om, g, lam, c, om_c, b = ufl.split(w)
    v, q, psi, chi, r, wl, qc, vc, sb = ufl.TestFunctions(W)
    mesh = W.mesh
    phys = _as_constants(phys, mesh, ("kappa_B", "sigma_S"))  # c is an unknown here
    dx = ufl.dx(domain=mesh, metadata={} if qdeg is None else {"quadrature_degree": qdeg})
    dx_t = ufl.dx(domain=mesh, metadata={"quadrature_degree": quadrature_degrees(degree)[0]})
    inner, grad, div = ufl.inner, ufl.grad, ufl.div
    Re, eta = phys.Re, E.ETA
    z, Pn = E.zeta(phi, eps), P(phi)
    # membrane rows (the φ row times Δt)
    F = ((phi - s.phi) * psi + dt * transport(phi, u, psi) + dt / phys.Pe * E.mobility(phi) * inner(grad(g), grad(psi))
         + om * chi - E.omega_rhs(phi, chi, eps, eta)
         + g * r - (b + tau) * om * r - bending_variation(phi, om, c, r, phys, eps, eta)
         + eta * eps * inner(grad(b), grad(phi)) * r
         + (b - b_expression(c, om_c, phys, eps_c)) * sb) * dx
    if u_inflow is not None:
        F -= inflow_correction(u_inflow, s.phi, psi, dt)
    # momentum (× Re), continuity, local inextensibility
    F += (Re / dt * inner(u - s.u, v) - Re * inner(ufl.outer(s.u, s.u), grad(v))
          + E.mu(phi, phys.mu_ratio) * inner(D(u), D(v)) - p * div(v)
          + lam * z * inner(Pn, grad(v)) - transport(phi, v, g) - surface_transport(z, c, v, om_c)
          - q * div(u)
          + z * inner(Pn, grad(u)) * wl - phys.xi * eps**2 * phi**2 * inner(grad(lam), grad(wl))) * dx
    if W.sub(0).ufl_element().degree() == 1:  # equal order: not inf-sup stable without it
        F -= pressure_stabilization(p, q, s.phi, phys.mu_ratio, mesh) * dx
    # composition (the c row times Δt), as Step 2 (forms/composition.py) at the iterate
    a_mu, L_mu = chemical_potential(c, s.c, om, z, vc, phys, eps, eps_c, delta, c_well=c_well)
    F += (z * c - E.zeta(s.phi, eps) * s.c) * qc * dx_t
    F += (dt * surface_transport(z, c, u, qc)
          + dt / phys.Pe_Gamma * (z * E.mobility(s.c) + delta) * inner(grad(om_c), grad(qc))
          + z * om_c * vc - a_mu - L_mu) * dx
    return F


def area_column(W, w):
    """−∂F/∂τ = ∫ ω r: the g-row column of the area tension τ at the iterate w (the
    response x₁ to it, J x₁ = −∂F/∂τ, is the change of w per unit δτ)."""
    r = ufl.TestFunctions(W)[FIELDS.index("g")]
    return ufl.split(w)[FIELDS.index("omega")] * r * ufl.dx(domain=W.mesh)


def area_functional(dphi, phi_k, eps, mesh):
    """ℓ(δφ) = ∫ ω_S δφ = δS[δφ] at φᵏ: the linearized area is S(φᵏ) + ℓ(δφ)."""
    return E.omega_rhs(phi_k, dphi, eps) * ufl.dx(domain=mesh)
