"""Step 2, the composition (diffuse-domain surface Cahn–Hilliard) on fixed membranes.

Physics checks (MODEL.md V1 and "Sharp-interface references"):
- ∫ζ_φ c is conserved to 1e-10 relative (2D circle, 3D sphere; serial and 2 ranks);
- from random c the line energy (the whole composition free energy at
  κ_B = σ_S = 1) does not increase, the number of l_d domains does not increase
  once the phases have separated, and c stays within [−1 − δ_c, 1 + δ_c];
- the diffuse-domain solution on a circle is the surface solution: it agrees with
  an independent 1D periodic Cahn–Hilliard solve in arc length, better as ε_φ → 0;
- κ_B < 1 on an ellipse: the soft l_d phase gathers at the high-curvature tips.

Meshes are built here with dolfinx (a uniform box refined in a band around the
membrane), φ = tanh(−d/(√2ε_φ)) from femvesicle.geometry.signed_distance.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import config
from femvesicle.composition import CompositionStep, run_fixed_membrane
from femvesicle.initial import set_omega
from femvesicle.diagnostics import count_domains
from femvesicle.forms import energy as E
from femvesicle.forms.composition import QUADRATURE_DEGREE, QUADRATURE_DEGREE_TIME
from femvesicle.geometry import signed_distance
from femvesicle.solvers import SolverError
from femvesicle.state import State, integrate

SQRT2 = math.sqrt(2.0)


# ---------------------------------------------------------------- set-up helpers
def make_cfg(dim=2, eps=0.05, eps_c=None, shape=None, axes=None, radius=1.0, L=1.5, h=None, band=4.0,
             **physics):
    phys = {"Cn": 0.12, "Pe_Gamma": 1.0, "kappa_B": 1.0, "sigma_S": 1.0, "fix_membrane": True}
    phys.update(physics)
    ves = {"shape": shape or ("circle" if dim == 2 else "sphere"), "radius": radius}
    if axes is not None:
        ves["axes"] = list(axes)
    return config.from_dict({
        "mesh": {"dim": dim, "half_lengths": [L] * dim, "h_membrane": h or eps / 2, "h_bulk": 0.25,
                 "band_width": band * eps},
        "vesicle": ves,
        "physics": phys,
        "interface": {"eps_phi": eps, "eps_c": eps_c or eps},
        "time": {"dt": 1e-3},
    })


def band_mesh(comm, cfg, h0: float):
    """Uniform simplices of size h0 on the box, refined (edge bisection) in the band
    |d| < mesh.band_width until the band cells have size mesh.h_membrane (h0/2^k)."""
    dim, L = cfg.mesh.dim, cfg.mesh.half_lengths[0]
    n = int(round(2 * L / h0))
    if dim == 2:
        msh = dmesh.create_rectangle(comm, [[-L, -L], [L, L]], [n, n])
    else:
        msh = dmesh.create_box(comm, [[-L] * 3, [L] * 3], [n] * 3)
    h = h0
    while h > cfg.mesh.h_membrane * 1.01:
        msh.topology.create_entities(1)
        # locate_entities marks an edge when all its vertices pass: widen by the edge
        # length so that every edge crossing the band is refined.
        edges = dmesh.locate_entities(
            msh, 1, lambda x, w=cfg.mesh.band_width + h * math.sqrt(dim):
            np.abs(signed_distance(x, cfg.vesicle, dim)) < w)
        msh = dmesh.refine(msh, edges, redistribute=False)
        h /= 2
    return msh


def hash01(x: np.ndarray, seed: int) -> np.ndarray:
    """Pseudo-random numbers in [0, 1) from the coordinates: the same field on any number of ranks."""
    s = np.sin(12.9898 * x[0] + 78.233 * x[1] + 37.719 * x[2] + 0.618 * seed) * 43758.5453
    return s - np.floor(s)


def fixed_state(cfg, h0=0.25, comm=MPI.COMM_WORLD, c0=None, a_ld=0.3, seed=0):
    """State with the equilibrium φ profile, c = c0(x) or random ±1 (+1 with probability a_ld)."""
    msh = band_mesh(comm, cfg, h0)
    st = State.on_mesh(msh)
    eps, dim = cfg.interface.eps_phi, cfg.mesh.dim
    st.phi.interpolate(lambda x: np.tanh(-signed_distance(x, cfg.vesicle, dim) / (SQRT2 * eps)))
    if c0 is None:
        st.c.interpolate(lambda x: np.where(hash01(x, seed) < a_ld, 1.0, -1.0))
    else:
        st.c.interpolate(c0)
    st.phi.x.scatter_forward()
    st.c.x.scatter_forward()
    return st


def zeta_mass(st, cfg) -> float:
    return integrate(st.comm, E.zeta(st.phi, cfg.interface.eps_phi) * st.c * ufl.dx)


def band_range(st, band=0.9):
    """(min, max) of c over the vertices with |φ| < band, all ranks."""
    sel = np.abs(st.phi.x.array) < band
    lo = st.c.x.array[sel].min(initial=np.inf)
    hi = st.c.x.array[sel].max(initial=-np.inf)
    return st.comm.allreduce(lo, op=MPI.MIN), st.comm.allreduce(hi, op=MPI.MAX)


def growing_dt(dt0, dt_max, rate=1.1):
    return lambda k: min(dt0 * rate**k, dt_max)


# ---------------------------------------------------------------- assembly
def test_matrix_matches_plain_ufl_form():
    """The assembled step equals the same step written here as one plain UFL form."""
    cfg = make_cfg(eps=0.1, kappa_B=0.6, sigma_S=0.8, Ca=2.0, Cs=3.0, Cn=0.3, Pe_Gamma=2.0)
    st = fixed_state(cfg, h0=0.25, comm=MPI.COMM_SELF)
    st.c.interpolate(lambda x: 0.3 * np.sin(3 * x[0]) + 0.2 * np.cos(2 * x[1]))
    st.u.interpolate(lambda x: np.stack([x[1], -x[0]]))
    set_omega(st, cfg)
    step = CompositionStep(st, cfg)
    dt = 0.01
    step.assemble(dt)

    p, eps, d = cfg.physics, cfg.interface.eps_phi, cfg.interface.delta_zeta
    W = step.W
    (c, w), (q, v) = ufl.TrialFunctions(W), ufl.TestFunctions(W)
    c0, phi, om, u = st.c, st.phi, st.omega, st.u
    z = E.ETA * ((1 - phi**2) ** 2 / 4 / eps + eps * ufl.dot(ufl.grad(phi), ufl.grad(phi)) / 2)
    m = (1 - c0**2) ** 2
    fp, fpp = c0**3 - c0, 3 * c0**2 - 1
    eta = 3 / (2 * SQRT2)
    dx = ufl.dx(metadata={"quadrature_degree": QUADRATURE_DEGREE})
    dx_t = ufl.dx(metadata={"quadrature_degree": QUADRATURE_DEGREE_TIME})
    a = z * c * q / dt * dx_t + ((z * m + d) * ufl.dot(ufl.grad(w), ufl.grad(q)) / p.Pe_Gamma
         + z * w * v - p.Cn * eta * (z * fpp * c * v / eps + eps * (z + d) * ufl.dot(ufl.grad(c), ufl.grad(v)))) * dx
    L = z * c0 * q / dt * dx_t + (z * c0 * ufl.dot(u, ufl.grad(q))
         + (p.kappa_B - 1) / 2 * om**2 / (2 * eps) / p.Ca * z / (z + E.ZETA_CUTOFF) * v
         + p.Cs * (p.sigma_S - 1) / 2 * z * v
         + p.Cn * eta * z * (fp - fpp * c0) * v / eps) * dx
    A = fem.petsc.assemble_matrix(fem.form(a))
    A.assemble()
    b = fem.petsc.assemble_vector(fem.form(L))
    A.axpy(-1.0, step.A)
    b.axpy(-1.0, step.b)
    assert A.norm() <= 1e-12 * step.A.norm()
    assert b.norm() <= 1e-12 * step.b.norm()


def test_failed_solve_leaves_state_unchanged():
    """A NaN step raises SolverError and writes nothing into the state."""
    cfg = make_cfg(eps=0.1)
    st = fixed_state(cfg, h0=0.25, comm=MPI.COMM_SELF)
    step = CompositionStep(st, cfg)
    c_before = st.c.x.array.copy()
    with pytest.raises(SolverError):
        step.advance(float("nan"))
    assert np.array_equal(st.c.x.array, c_before)
    assert np.isfinite(st.omega_c.x.array).all()


# ---------------------------------------------------------------- conservation
@pytest.mark.mpi
@pytest.mark.parametrize("solver", ["direct", "iterative", "mg"])
def test_conservation_circle(solver):
    """∫ζ_φ c is conserved to 1e-10 relative (random ±1 start, growing Δt), with each solver;
    the multigrid's c agrees with MUMPS's on the membrane."""
    cfg = make_cfg(eps=0.05).replace(solver={"composition": solver})
    st = fixed_state(cfg, h0=0.2, a_ld=0.3, seed=1)
    ref = State.on_mesh(st.mesh)  # the same start on the same mesh (partitions vary between meshes)
    ref.phi.x.array[:], ref.c.x.array[:] = st.phi.x.array, st.c.x.array
    m0 = zeta_mass(st, cfg)
    drift = []

    def check(s, step):
        drift.append(abs(step.mass() - m0) / abs(m0))

    stepper = run_fixed_membrane(st, cfg, 25, dt=growing_dt(1e-5, 1e-2, 1.3), callback=check)
    assert max(drift) < 1e-10, drift
    assert abs(zeta_mass(st, cfg) - m0) / abs(m0) < 1e-10
    if solver == "iterative":  # the factorization is reused over steps
        assert stepper.composition.system.lag.setups < 25
    if solver == "mg":
        run_fixed_membrane(ref, cfg.replace(solver={"composition": "direct"}), 25, dt=growing_dt(1e-5, 1e-2, 1.3))
        band = np.abs(ref.phi.x.array) < 0.9
        diff = MPI.COMM_WORLD.allreduce(np.abs(st.c.x.array - ref.c.x.array)[band].max(initial=0.0), op=MPI.MAX)
        assert diff < 1e-7, diff


@pytest.mark.mpi
@pytest.mark.parametrize("solver", ["direct", "mg"])
def test_conservation_sphere(solver):
    """Same on a small sphere (coarse 3D band mesh)."""
    cfg = make_cfg(dim=3, eps=0.1, radius=0.6, L=1.0, h=1 / 12, band=3.0).replace(solver={"composition": solver})
    st = fixed_state(cfg, h0=1 / 3, a_ld=0.3, seed=2)
    m0 = zeta_mass(st, cfg)
    drift = []
    run_fixed_membrane(st, cfg, 6, dt=growing_dt(1e-4, 1e-2, 2.0),
                       callback=lambda s, step: drift.append(abs(step.mass() - m0) / abs(m0)))
    assert max(drift) < 1e-10, drift


# ---------------------------------------------------------------- free energy, domains, bounds
#: Bounds on c on the membrane (|φ| < 0.9).  The random start is ±1 at vertices,
#: mesh-scale data that is far from any discrete equilibrium.  A fourth-order
#: equation has no maximum principle and neither has the consistent ζ-mass
#: matrix: the first implicit step overshoots by up to ~0.65 whatever Δt
#: (measured −1.53/+1.64 for Δt = 1e-6 … 1e-2 at ε = 0.05, h = ε/2; lumping the
#: ζ-mass removes it, −1.09/+1.13, but then the exactly conserved quantity is a
#: vertex-quadrature sum instead of ∫ζ_φ c, see docs/composition.md).  The
#: overshoot is smoothed out during the spinodal stage, a few τ with
#: τ = 1/σ_max = 4 ε_c³ Pe_Γ / (Cn η) the fastest linear growth time.  After it
#: the wells sit at ±(1 − O(ε_c/R)) inside ±1 (measured within ±0.995), so:
C_OVERSHOOT_TRANSIENT = 0.7
C_OVERSHOOT = 0.01
#: End of the transient in units of τ.
T_SEPARATED = 25.0


def spinodal_time(cfg) -> float:
    p, e = cfg.physics, cfg.interface.eps_c
    return 4 * e**3 * p.Pe_Gamma / (p.Cn * E.ETA)


def _coarsening_run(cfg, st, n_steps, dt):
    Eline = fem.form(E.line_density(st.phi, st.c, cfg.physics, cfg.interface.eps_phi, cfg.interface.eps_c) * ufl.dx)
    rows = []

    def record(s, step):
        lo, hi = band_range(s)
        rows.append({"t": s.t, "E": s.comm.allreduce(fem.assemble_scalar(Eline), op=MPI.SUM),
                     "n": count_domains(s, +1, band=0.9), "lo": lo, "hi": hi})

    record(st, None)
    run_fixed_membrane(st, cfg, n_steps, dt=dt, callback=record)
    return rows


def _check_coarsening(cfg, rows):
    E_ = np.array([r["E"] for r in rows])
    assert (np.diff(E_) <= 1e-10 * E_[0]).all(), f"line energy increased: {np.diff(E_).max():.3e}"
    t = np.array([r["t"] for r in rows])
    lo = np.array([r["lo"] for r in rows])
    hi = np.array([r["hi"] for r in rows])
    n = np.array([r["n"] for r in rows])
    assert lo.min() >= -1 - C_OVERSHOOT_TRANSIENT and hi.max() <= 1 + C_OVERSHOOT_TRANSIENT, (lo.min(), hi.max())
    late = t >= T_SEPARATED * spinodal_time(cfg)
    assert late.sum() >= 5, "run too short to leave the transient"
    assert lo[late].min() >= -1 - C_OVERSHOOT and hi[late].max() <= 1 + C_OVERSHOOT, (lo[late].min(), hi[late].max())
    assert (hi[late] > 0.9).all() and (lo[late] < -0.9).all(), "not separated after the transient"
    assert (np.diff(n[late]) <= 0).all(), f"domain count increased after separation: {n[late]}"
    assert n[-1] >= 1
    return n[late]


@pytest.mark.mpi
def test_coarsening_circle():
    """Random start on a circle: energy down, domains never more once separated, c bounded."""
    cfg = make_cfg(eps=0.05)
    st = fixed_state(cfg, h0=0.2, a_ld=0.3, seed=0)
    rows = _coarsening_run(cfg, st, 80, growing_dt(1e-5, 1e-2, 1.12))
    _check_coarsening(cfg, rows)


def test_coarsening_sphere_short():
    """Coarse sphere, the first steps from random c: energy down, the transient bound holds."""
    cfg = make_cfg(dim=3, eps=0.1, radius=0.6, L=1.0, h=1 / 12, band=3.0)
    st = fixed_state(cfg, h0=1 / 3, a_ld=0.3, seed=3)
    rows = _coarsening_run(cfg, st, 8, growing_dt(1e-3, 4e-2, 1.5))
    E_ = np.array([r["E"] for r in rows])
    assert (np.diff(E_) <= 1e-10 * E_[0]).all(), np.diff(E_)
    assert min(r["lo"] for r in rows) >= -1 - C_OVERSHOOT_TRANSIENT
    assert max(r["hi"] for r in rows) <= 1 + C_OVERSHOOT_TRANSIENT


@pytest.mark.slow
def test_coarsening_sphere():
    """The full check on the coarse sphere, to t ≈ 1.2 (about 38 τ)."""
    cfg = make_cfg(dim=3, eps=0.1, radius=0.6, L=1.0, h=1 / 12, band=3.0)
    st = fixed_state(cfg, h0=1 / 3, a_ld=0.3, seed=3)
    rows = _coarsening_run(cfg, st, 45, growing_dt(1e-3, 4e-2, 1.35))
    _check_coarsening(cfg, rows)


# ---------------------------------------------------------------- surface solution
def ch_1d(c0: np.ndarray, length: float, p, eps_c: float, dt: float, n_steps: int) -> np.ndarray:
    """Independent 1D periodic Cahn–Hilliard in arc length s, the same scheme as Step 2:

        (cⁿ⁺¹ − cⁿ)/Δt = (1/Pe_Γ) ∂_s( m(cⁿ) ∂_s ω_c ),
        ω_c = Cn η [ (f'(cⁿ) + f''(cⁿ)(cⁿ⁺¹ − cⁿ))/ε_c − ε_c ∂_ss cⁿ⁺¹ ],

    second-order finite differences (m at the midpoints), one sparse solve per step."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    N = c0.size
    ds = length / N
    I = sp.identity(N, format="csr")
    S = sp.diags([np.ones(N - 1)], [1], shape=(N, N)).tolil()
    S[N - 1, 0] = 1
    S = S.tocsr()  # shift: (S c)_i = c_{i+1}
    D = (S - I) / ds  # forward difference to the midpoints i + 1/2
    lap = -(D.T @ D)  # ∂_ss, periodic
    eta = E.ETA
    c = c0.copy()
    for _ in range(n_steps):
        m_mid = (1 - (0.5 * (c + S @ c)) ** 2) ** 2
        K = -(D.T @ sp.diags(m_mid) @ D) / p.Pe_Gamma  # ∂_s(m ∂_s ·)
        fp, fpp = c**3 - c, 3 * c**2 - 1
        A = sp.bmat([[I / dt, -K],
                     [-p.Cn * eta * (sp.diags(fpp) / eps_c - eps_c * lap), I]], format="csc")
        rhs = np.concatenate([c / dt, p.Cn * eta * (fp - fpp * c) / eps_c])
        c = spla.spsolve(A, rhs)[:N]
    return c


def surface_error(eps_phi: float, eps_c=0.1, R=1.0, t_end=0.5, dt=1e-2, h_ratio=2.0) -> float:
    """max over the circle of |c_FEM(R, θ) − c_1D(Rθ)| / max|c_1D(T) − c_1D(0)| at t_end."""
    cbar, amp, k = 0.3, 0.3, 2
    cfg = make_cfg(eps=eps_phi, eps_c=eps_c, radius=R, h=eps_phi / h_ratio, L=R + 0.5)
    st = fixed_state(cfg, h0=0.2, comm=MPI.COMM_SELF,
                     c0=lambda x: cbar + amp * np.cos(k * np.arctan2(x[1], x[0])))
    n = int(round(t_end / dt))
    run_fixed_membrane(st, cfg, n, dt=dt)

    N = 512
    s = np.arange(N) * 2 * np.pi * R / N
    c_init = cbar + amp * np.cos(k * s / R)
    c_ref = ch_1d(c_init, 2 * np.pi * R, cfg.physics, eps_c, dt, n)

    from dolfinx import geometry
    th = s / R
    pts = np.stack([R * np.cos(th), R * np.sin(th), np.zeros(N)], axis=1)
    tree = geometry.BoundingBoxTree(st.mesh, st.mesh.topology.dim)
    cand = geometry.compute_collisions(tree, pts)
    cells = geometry.compute_colliding_cells(st.mesh, cand, pts)
    cell = np.array([cells.links(i)[0] for i in range(N)], dtype=np.int32)
    c_fem = st.c.eval(pts, cell)[:, 0]
    return float(np.abs(c_fem - c_ref).max() / np.abs(c_ref - c_init).max())


def surface_tol(eps_phi: float) -> float:
    """Allowed relative difference: 0.25 ε_φ (ε_φ in units of R = 1).  The diffuse-domain
    metric error is O(ε_φ²) (∫ζ/r dr / ∫ζ r dr = R⁻²(1 + O(ε_φ²/R²)) for the symmetric
    profile); measured (h = ε_φ/2): 0.0186 at 0.1, 0.0073 at 0.05; (h = ε_φ/4): 0.0094,
    0.0024, 0.0012 at 0.1, 0.05, 0.025."""
    return 0.25 * eps_phi


def test_surface_solution_circle():
    """The diffuse-domain c on a circle is the surface Cahn–Hilliard solution in arc length;
    the difference shrinks as ε_φ decreases (ε_c = 0.1, Δt fixed; h = ε_φ/2)."""
    errs = {e: surface_error(e, dt=1e-2, h_ratio=2.0) for e in (0.1, 0.05)}
    assert errs[0.05] < 0.6 * errs[0.1], errs
    for e, err in errs.items():
        assert err < surface_tol(e), errs


@pytest.mark.slow
def test_surface_solution_circle_convergence():
    """h = ε_φ/4 and ε_φ = 0.1, 0.05, 0.025: the difference decreases monotonically."""
    errs = [surface_error(e, dt=1e-2, h_ratio=4.0) for e in (0.1, 0.05, 0.025)]
    assert errs[1] < 0.6 * errs[0] and errs[2] < 0.8 * errs[1], errs
    for e, err in zip((0.1, 0.05, 0.025), errs):
        assert err < surface_tol(e), errs


# ---------------------------------------------------------------- bending heterogeneity
def tip_minus_flank(st, cfg) -> float:
    """ζ_φ-weighted mean of c on the tips (|x| > 0.8 d₁) minus on the flanks (|x| < 0.3 d₁)."""
    x = ufl.SpatialCoordinate(st.mesh)
    z = E.zeta(st.phi, cfg.interface.eps_phi)
    d1 = cfg.vesicle.axes[0]
    tip = ufl.conditional(ufl.gt(abs(x[0]), 0.8 * d1), 1.0, 0.0)
    flank = ufl.conditional(ufl.lt(abs(x[0]), 0.3 * d1), 1.0, 0.0)

    def mean(ind):
        return integrate(st.comm, z * ind * st.c * ufl.dx) / integrate(st.comm, z * ind * ufl.dx)

    return mean(tip) - mean(flank)


@pytest.mark.parametrize("kappa_B", [0.5, 1.0])
def test_soft_phase_gathers_at_tips(kappa_B):
    """κ_B < 1 on a fixed ellipse (1, 0.5): the soft l_d phase (c = +1) moves to the
    high-curvature tips; at κ_B = 1 (control) the uniform start stays uniform.

    c starts at −0.7, outside the spinodal region (f''(−0.7) > 0), so what moves c
    is the bending term κ'ω²/(2ε_φ Ca) alone and not a spinodal pattern.  The mesh
    is uniform (right diagonals): there the projected ω is the curvature profile
    (max |ω| = 3.3 in the band, ≈ η H (1−φ²)/√2 with H = 4 at the tips), while on
    the band-refined meshes its nodal values are dominated by the inconsistency
    of the P1 discrete Laplacian (max |ω| ≈ 16–23, see docs/composition.md)."""
    cfg = make_cfg(eps=0.05, shape="ellipse", axes=(1.0, 0.5), kappa_B=kappa_B, Ca=1.0, L=1.5, h=0.025)
    st = fixed_state(cfg, h0=0.025, c0=lambda x: np.full(x.shape[1], -0.7))
    run_fixed_membrane(st, cfg, 20, dt=growing_dt(1e-4, 1e-2, 1.3))
    d = tip_minus_flank(st, cfg)
    if kappa_B < 1:
        assert d > 0.05, d
    else:
        assert abs(d) < 1e-8, d


def test_stabilized_well_is_energy_stable_at_large_dt():
    """interface.c_well = "stabilized" (f'(cⁿ) + (c − cⁿ), forms.composition.chemical_potential):
    from a spinodal start (c = 0.05 × noise) at Δt = 0.05, about 13 spinodal times τ, the line
    energy never increases in 30 steps and c stays within ±1.05. The paper's Taylor
    linearization puts f''(cⁿ) < 0 into the implicit part there: with the same start and Δt its
    energy grows by 10⁵–10⁶ and c reaches ±80 (measured −82.8/+80.8), which the first assertion
    checks so that this test keeps showing why the option exists."""
    out = {}
    for mode in ("taylor", "stabilized"):
        cfg = make_cfg(eps=0.05).replace(interface={"c_well": mode})
        st = fixed_state(cfg, h0=0.2, c0=lambda x: 0.05 * (hash01(x, 3) - 0.5))
        rows = _coarsening_run(cfg, st, 30, lambda k: 0.05)
        E_ = np.array([r["E"] for r in rows])
        out[mode] = (np.diff(E_).max() / E_[0], min(r["lo"] for r in rows), max(r["hi"] for r in rows))
    assert 0.05 / spinodal_time(make_cfg(eps=0.05)) > 10
    assert out["taylor"][0] > 1.0 and max(-out["taylor"][1], out["taylor"][2]) > 10
    growth, lo, hi = out["stabilized"]
    assert growth <= 1e-10, growth
    assert lo >= -1.05 and hi <= 1.05, (lo, hi)
