"""Steps 3 and 4: fluid projection and inextensibility (femvesicle.fluid, forms.fluid,
forms.inextensibility, femvesicle.boundary). Numbers measured are in docs/fluid.md.

Meshes are structured dolfinx boxes tagged like meshes.box (WALL_TAGS), so the
periodic faces match node for node and convergence slopes are clean.
"""
import inspect
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh
from mpi4py import MPI
from petsc4py import PETSc

from femvesicle import config
from femvesicle.boundary import KINDS, BoundaryError, fluid_boundary
from femvesicle.fluid import FluidStep, InextensibilityStep
from femvesicle.forms.energy import zeta
from femvesicle.forms.inextensibility import inextensibility, surface_divergence
from femvesicle.meshes.box import WALL_TAGS
from femvesicle.solvers import SolverError
from femvesicle.state import State
from helpers import fluid_cfg, periodic_mismatch

COMM = MPI.COMM_WORLD
QUAD = {"quadrature_degree": 8}


# ---------------------------------------------------------------- helpers
def tagged_box(n, dim=2, L=1.0):
    """Structured [-L, L]^dim with facet tags WALL_TAGS."""
    if dim == 2:
        msh = mesh.create_rectangle(COMM, [[-L, -L], [L, L]], [n, n])
    else:
        msh = mesh.create_box(COMM, [[-L] * 3, [L] * 3], [n, n, n])
    fdim = dim - 1
    idx, vals = [], []
    for name, tag in WALL_TAGS.items():
        ax = "xyz".index(name[0])
        if ax >= dim:
            continue
        side = L if name[1] == "+" else -L
        f = mesh.locate_entities_boundary(msh, fdim, lambda x, ax=ax, s=side: np.isclose(x[ax], s))
        idx.append(f)
        vals.append(np.full(len(f), tag, dtype=np.int32))
    idx, vals = np.concatenate(idx), np.concatenate(vals)
    # a facet on two faces (none for facets) would appear twice: keep the first
    idx, first = np.unique(idx, return_index=True)
    return msh, mesh.meshtags(msh, fdim, idx, vals[first])


def fluid_only_state(msh, ft):
    """No vesicle: φ ≡ −1, c = g = ω_c = λ = 0."""
    st = State.on_mesh(msh, ft)
    st.phi.x.array[:] = -1.0
    return st


def cfg_for(dim=2, **physics):
    over = ["physics.flow='shear'", f"mesh.dim={dim}"] + [f"physics.{k}={v}" for k, v in physics.items()]
    return config.load(overrides=over)


def l2(expr):
    return math.sqrt(COMM.allreduce(fem.assemble_scalar(fem.form(expr * ufl.dx(metadata=QUAD))), op=MPI.SUM))


def l2_diff(u, w):
    return l2(ufl.inner(u - w, u - w))


def shear(dim, gamma=1.0):
    def f(x):
        out = np.zeros((dim, x.shape[1]))
        out[0] = gamma * x[dim - 1]
        return out
    return f


def fit_slope(xs, ys):
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


# ---------------------------------------------------------------- manufactured solution
def bump(s):
    """B(s) = ((1 + cos πs)/2)²: periodic on [−1, 1], B = B' = 0 at s = ±1."""
    return ((1 + ufl.cos(ufl.pi * s)) / 2) ** 2


class Manufactured:
    """u = (y, 0) + a(t) curl(B(x)B(y)), p = a(t) sin πx sin πy on [−1, 1]² (μ = 1).

    The perturbation vanishes with its gradient on the whole boundary and is periodic
    in x, so the same u_exact fits both boundary variants (walls at y = ±1 with
    u = (y, 0), or u = (y, 0) on the whole boundary). The body force
    f = ∂u/∂t + ∇·(u⊗u) − (1/Re)∇·D(u) + ∇p is given to FluidStep as its source."""

    def __init__(self, msh, Re, a=lambda t: 1.0, da=lambda t: 0.0):
        self.msh, self.Re, self.a_fn, self.da_fn = msh, Re, a, da
        x = ufl.SpatialCoordinate(msh)
        self.a, self.da = fem.Constant(msh, 0.0), fem.Constant(msh, 0.0)
        base = ufl.as_vector([x[1], 0 * x[1]])

        def pert(amp):
            psi = amp * bump(x[0]) * bump(x[1])
            return ufl.as_vector([psi.dx(1), -psi.dx(0)])

        self.u = base + pert(self.a)
        self.p = self.a * ufl.sin(ufl.pi * x[0]) * ufl.sin(ufl.pi * x[1])
        D = ufl.sym(ufl.grad(self.u))
        self.f = (pert(self.da) + ufl.div(ufl.outer(self.u, self.u)) - (1.0 / Re) * ufl.div(D)
                  + ufl.grad(self.p))
        self.set_time(0.0)

    def set_time(self, t):
        self.a.value, self.da.value = self.a_fn(t), self.da_fn(t)

    def initialize(self, st):
        st.u.interpolate(fem.Expression(self.u, st.Vu.element.interpolation_points()))
        st.p.interpolate(fem.Expression(self.p, st.V.element.interpolation_points()))


def steady_mms(n, kind, steps=40, dt=0.1, Re=1.0, pressure_update="rotational"):
    """Run the manufactured steady problem to its fixed point; (u error, p error, last change, state)."""
    msh, ft = tagged_box(n)
    st = fluid_only_state(msh, ft)
    mms = Manufactured(msh, Re)
    cfg = cfg_for(Re=Re)
    fl = FluidStep(st, fluid_cfg(cfg, kind, pressure_update), source=mms.f)
    st.u.interpolate(fem.Expression(mms.u, st.Vu.element.interpolation_points()))
    change = np.inf
    for _ in range(steps):
        old = st.u.x.array.copy()
        fl.advance(dt)
        change = math.sqrt(COMM.allreduce(float(np.sum((st.u.x.array - old) ** 2)), op=MPI.SUM))
    p_err = l2((st.p - mms.p) ** 2)  # both have zero mean
    out = l2_diff(st.u, mms.u), p_err, change, st
    fl.destroy()
    return out


def transient_mms(n, kind, dts, T=0.4, Re=1.0, pressure_update="incremental"):
    """u at T for each Δt (a(t) = cos 2t); returns (errors to the exact u, the final fields)."""
    msh, ft = tagged_box(n)
    errors, finals = [], []
    for dt in dts:
        st = fluid_only_state(msh, ft)
        mms = Manufactured(msh, Re, a=lambda t: math.cos(2 * t), da=lambda t: -2 * math.sin(2 * t))
        fl = FluidStep(st, fluid_cfg(cfg_for(Re=Re), kind, pressure_update), source=mms.f)
        mms.set_time(0.0)
        mms.initialize(st)
        steps = int(round(T / dt))
        for k in range(steps):
            mms.set_time((k + 1) * dt)  # backward Euler: the source at t^{n+1}
            fl.advance(dt)
        errors.append(l2_diff(st.u, mms.u))
        finals.append(st.u)
        fl.destroy()
    return errors, finals


# ---------------------------------------------------------------- boundary selection
def test_boundary_kinds_and_describe():
    msh, ft = tagged_box(4)
    st = fluid_only_state(msh, ft)
    with pytest.raises(BoundaryError, match="must be one of box_shear, walls_periodic"):
        fluid_boundary("periodic", st.V, st.Vu, ft, 1.0)
    for kind in KINDS:
        fb = fluid_boundary(kind, st.V, st.Vu, ft, 2.0)
        text = fb.describe()
        assert text.startswith(kind) and "2·y" in text
        assert (fb.mpc_u is not None) == (kind == "walls_periodic")
    # facet tags absent: faces found by geometry, same Dirichlet dofs
    a = fluid_boundary("box_shear", st.V, st.Vu, ft, 1.0).bcs_u[0].dof_indices()[1]
    b = fluid_boundary("box_shear", st.V, st.Vu, None, 1.0).bcs_u[0].dof_indices()[1]
    assert COMM.allreduce(a, op=MPI.SUM) == COMM.allreduce(b, op=MPI.SUM)


def test_flow_none_means_walls_at_rest():
    msh, ft = tagged_box(4)
    st = fluid_only_state(msh, ft)
    cfg = config.load(overrides=["physics.flow='none'", "physics.gamma=3.0"])
    fl = FluidStep(st, fluid_cfg(cfg, "box_shear"))
    assert fl.boundary.gamma == 0.0
    fl.advance(1e-3)
    assert COMM.allreduce(float(np.abs(st.u.x.array).max()), op=MPI.MAX) < 1e-12


# ---------------------------------------------------------------- Couette
@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("dim,n", [(2, 8), (3, 3)])
def test_couette_is_a_fixed_point(kind, dim, n):
    """Paper parameters (Re = 3e-4, Δt = 1e-3): Couette stays Couette to solver tolerance."""
    msh, ft = tagged_box(n, dim)
    st = fluid_only_state(msh, ft)
    fl = FluidStep(st, fluid_cfg(cfg_for(dim), kind))
    st.u.interpolate(shear(dim))
    exact = fem.Function(st.Vu)
    exact.interpolate(shear(dim))
    for _ in range(3):
        fl.advance(1e-3)
    err = l2_diff(st.u, exact)
    pmax = COMM.allreduce(float(np.abs(st.p.x.array).max(initial=0.0)), op=MPI.MAX)
    assert err < 1e-9, err
    assert pmax < 1e-6, pmax
    if kind == "walls_periodic":
        for ax in range(dim - 1):
            assert periodic_mismatch(st.u, ax) < 1e-12
            assert periodic_mismatch(st.p, ax) < 1e-12
    fl.destroy()


def test_viscosity_contrast_path():
    """μ_in/μ_out = 4 with φ ≡ +1 (all "inside"): μ = 4 everywhere, Couette is still exact;
    exercises the per-step re-assembly of the ũ matrix, and Δt changes between steps."""
    msh, ft = tagged_box(6)
    st = fluid_only_state(msh, ft)
    st.phi.x.array[:] = 1.0
    fl = FluidStep(st, fluid_cfg(cfg_for(mu_ratio=4.0), "walls_periodic"))
    st.u.interpolate(shear(2))
    exact = fem.Function(st.Vu)
    exact.interpolate(shear(2))
    for dt in (1e-3, 5e-4, 2e-3):
        fl.advance(dt)
    assert l2_diff(st.u, exact) < 1e-9
    fl.destroy()


@pytest.mark.mpi
def test_couette_from_rest_walls_periodic():
    """From rest between the walls: the 1D transient decays geometrically to Couette."""
    msh, ft = tagged_box(8)
    st = fluid_only_state(msh, ft)
    fl = FluidStep(st, fluid_cfg(cfg_for(), "walls_periodic"))
    exact = fem.Function(st.Vu)
    exact.interpolate(shear(2))
    errs = []
    for _ in range(10):
        fl.advance(1e-3)
        errs.append(l2_diff(st.u, exact))
    assert all(b < a for a, b in zip(errs[:6], errs[1:7]))  # geometric decay (×~17 per step)
    assert errs[-1] < 1e-9, errs
    assert periodic_mismatch(st.u, 0) < 1e-12
    fl.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
def test_couette_recovers_from_a_perturbation(kind):
    """A divergence-free bump on Couette decays back to Couette.

    With the rotational pressure update the decay is geometric (×~0.6 per step) to
    solver tolerance; with the paper's incremental update the velocity error stalls at
    ~1e-5 where the pressure error relaxes by only νk²Δt/(1 + νk²Δt) ≈ 0.99 per step
    (the slow test runs it to the end)."""
    msh, ft = tagged_box(8)
    st = fluid_only_state(msh, ft)
    fl = FluidStep(st, fluid_cfg(cfg_for(), kind, "rotational"))
    mms = Manufactured(msh, Re=3e-4)
    mms.a.value = 0.5
    st.u.interpolate(fem.Expression(mms.u, st.Vu.element.interpolation_points()))
    exact = fem.Function(st.Vu)
    exact.interpolate(shear(2))
    for _ in range(45):
        fl.advance(1e-3)
    assert l2_diff(st.u, exact) < 1e-8
    fl.destroy()


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_couette_perturbation_incremental_slow(kind):
    """The paper's incremental update also returns to Couette, at the rate of its
    pressure lag: a pressure mode k relaxes by ρ_k = νk²Δt/(1 + νk²Δt) per step
    (ν = 1/Re for the gradient part of ũ), between the lowest mode of the box and the
    highest of the mesh. Measured: ~0.998 per step after 1000 steps (error 1.3e-8 and
    2.0e-8 after 1500 steps, from 4e-6 after 100)."""
    msh, ft = tagged_box(8)
    st = fluid_only_state(msh, ft)
    cfg = cfg_for()
    fl = FluidStep(st, fluid_cfg(cfg, kind))
    mms = Manufactured(msh, Re=3e-4)
    mms.a.value = 0.5
    st.u.interpolate(fem.Expression(mms.u, st.Vu.element.interpolation_points()))
    exact = fem.Function(st.Vu)
    exact.interpolate(shear(2))
    errs = []
    for k in range(1500):
        fl.advance(1e-3)
        if k % 100 == 99:
            errs.append(l2_diff(st.u, exact))
    rate = (errs[-1] / errs[-6]) ** (1 / 500)
    print(f"incremental {kind}: error every 100 steps {errs}, rate per step {rate:.4f}")
    nu_dt = cfg.time.dt / cfg.physics.Re
    k2_min, k2_max = (math.pi / 2) ** 2, 2 * (math.pi / (2 / 8)) ** 2
    rho = lambda k2: nu_dt * k2 / (1 + nu_dt * k2)  # noqa: E731
    assert rho(k2_min) < rate < rho(k2_max)
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < errs[0] / 100
    fl.destroy()


# ---------------------------------------------------------------- convergence
@pytest.mark.parametrize("kind", KINDS)
def test_spatial_convergence_fast(kind):
    """Taylor–Hood fixed point: L² velocity error O(h³) (measured 3.05), pressure O(h²)."""
    ns = (8, 16)
    res = [steady_mms(n, kind) for n in ns]
    eu = [r[0] for r in res]
    ep = [r[1] for r in res]
    assert max(r[2] for r in res) < 1e-4  # at the fixed point
    su, sp = fit_slope([2 / n for n in ns], eu), fit_slope([2 / n for n in ns], ep)
    print(f"{kind}: u errors {eu} slope {su:.2f}; p errors {ep} slope {sp:.2f}")
    assert su > 2.8
    assert sp > 1.8
    if kind == "walls_periodic":
        st = res[-1][3]
        assert periodic_mismatch(st.u, 0) < 1e-12
        assert periodic_mismatch(st.p, 0) < 1e-12


@pytest.mark.slow
@pytest.mark.parametrize("pressure_update", ["rotational", "incremental"])
@pytest.mark.parametrize("kind", KINDS)
def test_spatial_convergence_study(kind, pressure_update):
    ns = (8, 16, 32, 64)
    steps = 40 if pressure_update == "rotational" else 400
    res = [steady_mms(n, kind, steps=steps, pressure_update=pressure_update) for n in ns]
    eu, ep = [r[0] for r in res], [r[1] for r in res]
    hs = [2 / n for n in ns]
    su, sp = fit_slope(hs, eu), fit_slope(hs, ep)
    print(f"{kind} {pressure_update}: u {eu} slope {su:.2f}; p {ep} slope {sp:.2f}; "
          f"last change {[r[2] for r in res]}")
    assert su > 2.8
    if pressure_update == "rotational":
        assert sp > 1.8
    # incremental: 400 steps do not reach the fixed point's pressure on 32², 64² (the
    # pressure lag grows with the mesh's highest mode): p errors 3.8e-3, 3.2e-3 there
    # against 3.2e-3, 8.1e-4 at the fixed point; u is already at its O(h³) error.


def test_temporal_convergence_fast():
    """First order in Δt: ‖u_Δt − u_Δt/2‖ halves with Δt (self-convergence cancels the
    spatial error; measured slope 1.00 on 16², Re = 1, T = 0.4)."""
    dts = (0.1, 0.05, 0.025)
    errors, finals = transient_mms(16, "walls_periodic", dts)
    diffs = [l2_diff(a, b) for a, b in zip(finals, finals[1:])]
    s = fit_slope(dts[:-1], diffs)
    print(f"errors to exact {errors}; successive differences {diffs}; slope {s:.2f}")
    assert 0.85 < s < 1.25
    assert errors[-1] < errors[0]


@pytest.mark.slow
@pytest.mark.parametrize("pressure_update", ["incremental", "rotational"])
@pytest.mark.parametrize("kind", KINDS)
def test_temporal_convergence_study(kind, pressure_update):
    dts = (0.1, 0.05, 0.025, 0.0125, 0.00625)
    errors, finals = transient_mms(32, kind, dts, pressure_update=pressure_update)
    diffs = [l2_diff(a, b) for a, b in zip(finals, finals[1:])]
    s = fit_slope(dts[:-1], diffs)
    print(f"{kind} {pressure_update}: errors {errors}; differences {diffs}; slope {s:.2f}")
    assert 0.85 < s < 1.25


# ---------------------------------------------------------------- inextensibility
def circle_in_shear(kind, n=50, eps=0.05, R=0.5, **physics):
    msh, ft = tagged_box(n)
    over = dict(physics)
    cfg = config.load(overrides=["physics.flow='shear'", f"interface.eps_phi={eps}"]
                      + [f"physics.{k}={v}" for k, v in over.items()])
    st = State.on_mesh(msh, ft)
    st.phi.interpolate(lambda x: np.tanh(-(np.sqrt(x[0] ** 2 + x[1] ** 2) - R) / (math.sqrt(2) * eps)))
    st.u.interpolate(shear(2))
    return cfg, st


@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
def test_inextensibility_solves_weak_form(kind):
    """Shear stretches a circle (P:∇u = −n_x n_y ≠ 0): λ solves the weak form (with the
    source's mean removed), has zero mean, and is a tension where the membrane is stretched."""
    cfg, st = circle_in_shear(kind)
    fl = FluidStep(st, fluid_cfg(cfg, kind))
    inext = InextensibilityStep(st, cfg, boundary=fl.boundary)
    inext.advance()
    assert abs(COMM.allreduce(fem.assemble_scalar(fem.form(st.lam * ufl.dx)), op=MPI.SUM)) < 1e-10
    # residual of the same (MPC-reduced) system, assembled independently
    space = fl.boundary.constrained(st.V)
    a, L = inextensibility(st.V, st.phi, st.u, cfg.physics.xi, cfg.interface.eps_phi)
    A = space.matrix(fem.form(a))
    b = space.rhs(fem.form(L), space.new_vector())
    ones = space.rhs(fem.form(ufl.TestFunction(st.V) * ufl.dx), space.new_vector())
    b.axpy(-b.sum() / ones.sum(), ones)
    lam = space.new_vector()
    with lam.localForm() as loc:
        loc.array[: len(st.lam.x.array)] = st.lam.x.array
    r = b.duplicate()
    A.mult(lam, r)
    r.axpy(-1.0, b)
    if space.mpc is not None:  # slave rows of A are identity rows: not equations
        mask = space.is_slave_owned()
        arr = r.getArray()
        arr[mask] = 0.0
        r.setArray(arr)
    rel = r.norm() / b.norm()
    assert rel < 1e-8, rel
    z = zeta(st.phi, cfg.interface.eps_phi)
    s = surface_divergence(st.u, st.phi)
    corr = COMM.allreduce(fem.assemble_scalar(fem.form(z * st.lam * s * ufl.dx)), op=MPI.SUM)
    assert corr > 0  # λ > 0 (tension) where P:∇u > 0 (stretching)
    for obj in (A, b, ones, lam, r):
        obj.destroy()
    inext.destroy()
    fl.destroy()


def surface_divergence_after_one_step(xi, use_lambda):
    cfg, st = circle_in_shear("box_shear", xi=xi)
    fl = FluidStep(st, fluid_cfg(cfg, "box_shear"))
    inext = InextensibilityStep(st, cfg, boundary=fl.boundary)
    if use_lambda:
        inext.advance()
    st.u.interpolate(shear(2))
    fl.advance(cfg.time.dt)
    z = zeta(st.phi, cfg.interface.eps_phi)
    s = surface_divergence(st.u, st.phi)
    out = COMM.allreduce(fem.assemble_scalar(fem.form(z * s**2 * ufl.dx)), op=MPI.SUM)
    inext.destroy()
    fl.destroy()
    return out


def test_lambda_force_reduces_surface_divergence():
    """One projection step with λ from Step 4 lowers ∫ζ(P:∇u)² (paper Re = 3e-4, Δt = 1e-3).

    With ξ = 1 the reduction is only ~6% (0.3864 → 0.3645); with ξ = 0.03 ~88%; at ξ = 0.01
    the lagged λ overshoots (×4.6). docs/fluid.md."""
    s0 = surface_divergence_after_one_step(1.0, use_lambda=False)
    s1 = surface_divergence_after_one_step(1.0, use_lambda=True)
    s2 = surface_divergence_after_one_step(0.03, use_lambda=True)
    print(f"∫ζ(P:∇u)² without λ {s0:.4f}, with λ (ξ=1) {s1:.4f}, (ξ=0.03) {s2:.4f}")
    assert s1 < 0.97 * s0
    assert s2 < 0.25 * s0


@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
def test_p2_phase_fields(kind):
    """State with P2 phase fields (λ on P2, p on P1 ``Vp``): Couette stays exact, λ is
    solved on its own (periodic) space with zero mean."""
    if "degree" not in inspect.signature(State.on_mesh).parameters:
        pytest.skip("State has no P2 phase fields in this version")
    msh, ft = tagged_box(12)
    cfg = config.load(overrides=["physics.flow='shear'", "interface.eps_phi=0.1"])
    st = State.on_mesh(msh, ft, degree=2)
    assert st.V is not st.Vp
    st.phi.interpolate(lambda x: np.tanh(-(np.sqrt(x[0] ** 2 + x[1] ** 2) - 0.5) / (math.sqrt(2) * 0.1)))
    st.u.interpolate(shear(2))
    exact = fem.Function(st.Vu)
    exact.interpolate(shear(2))
    fl = FluidStep(st, fluid_cfg(cfg, kind, "rotational"))
    inext = InextensibilityStep(st, cfg, boundary=fl.boundary)
    fl.advance(1e-3)
    assert l2_diff(st.u, exact) < 1e-9
    inext.advance()
    assert abs(COMM.allreduce(fem.assemble_scalar(fem.form(st.lam * ufl.dx)), op=MPI.SUM)) < 1e-10
    assert COMM.allreduce(float(np.abs(st.lam.x.array).max()), op=MPI.MAX) > 1.0
    if kind == "walls_periodic":
        assert periodic_mismatch(st.lam, 0) < 1e-12
        assert periodic_mismatch(st.p, 0) < 1e-12
    inext.destroy()
    fl.destroy()


# ---------------------------------------------------------------- robustness
def test_failed_solve_leaves_state_untouched():
    msh, ft = tagged_box(6)
    st = fluid_only_state(msh, ft)
    opts = PETSc.Options()
    opts["velocity_ksp_max_it"] = 1
    try:
        fl = FluidStep(st, fluid_cfg(cfg_for(), "box_shear"))
    finally:
        opts.delValue("velocity_ksp_max_it")
    st.u.interpolate(shear(2))
    before = st.u.x.array.copy()
    st.u.x.array[0:2] += 0.3  # something the velocity solve must change
    before = st.u.x.array.copy()
    with pytest.raises(SolverError, match="velocity_"):
        fl.advance(1e-3)
    assert np.array_equal(st.u.x.array, before)
    assert st.all_finite()
    fl.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
def test_direct_velocity_solver_matches_iterative(kind):
    """solver.fluid = "direct" (MUMPS, reused) gives the iterative solution to solver tolerance,
    also after a Δt change forces a refactorization."""
    res = {}
    for solver in ("iterative", "direct"):
        msh, ft = tagged_box(8)
        st = fluid_only_state(msh, ft)
        cfg = cfg_for().replace(solver={"fluid": solver})
        fl = FluidStep(st, fluid_cfg(cfg, kind))
        st.u.interpolate(lambda x: np.stack([x[1] + 0.1 * np.sin(np.pi * x[1]) * np.cos(np.pi * x[0]),
                                             np.zeros_like(x[0])]))
        for dt in (1e-3, 1e-3, 5e-4):
            fl.advance(dt)
        res[solver] = st.u.x.array.copy()
        fl.destroy()
    scale = np.abs(res["iterative"]).max()
    assert COMM.allreduce(np.abs(res["direct"] - res["iterative"]).max(), op=MPI.MAX) < 1e-8 * scale


# ---------------------------------------------------------------- matrix and preconditioner reuse
@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
def test_constant_matrices_assembled_once(kind):
    """μ_in = μ_out: the ũ, p̃ and update matrices are assembled once and left untouched
    (PETSc rebuilds a PC whenever its Mat's state changes), so the ũ preconditioner is
    built once; a Δt change re-assembles the ũ matrix and rebuilds it, once."""
    msh, ft = tagged_box(6)
    st = fluid_only_state(msh, ft)
    fl = FluidStep(st, fluid_cfg(cfg_for(), kind))
    st.u.interpolate(shear(2))
    states = [A.stateGet() for A in (fl.velocity.A, fl.pressure.A, fl.update.A)]
    for _ in range(4):
        fl.advance(1e-3)
    assert [A.stateGet() for A in (fl.velocity.A, fl.pressure.A, fl.update.A)] == states
    assert (fl.velocity.assemblies, fl.pressure.assemblies, fl.update.assemblies) == (1, 1, 1)
    assert fl.velocity.lag.setups == 1
    for _ in range(3):
        fl.advance(5e-4)
    assert fl.velocity.assemblies == 2 and fl.velocity.lag.setups == 2
    assert [A.stateGet() for A in (fl.pressure.A, fl.update.A)] == states[1:]
    fl.destroy()


def moving_disc(st, step, eps=0.1, R=0.5):
    """φ of a disc that moves by 0.02 per step: μ(φ) changes, the ũ matrix with it."""
    c = 0.02 * step
    st.phi.interpolate(lambda x: np.tanh((R - np.sqrt((x[0] - c) ** 2 + x[1] ** 2)) / (math.sqrt(2) * eps)))


@pytest.mark.mpi
@pytest.mark.parametrize("kind", KINDS)
def test_viscosity_contrast_lagged_preconditioner_matches_direct(kind):
    """μ_in/μ_out = 5 and a moving φ: the ũ matrix is re-assembled every step; the iterative
    solve keeps its preconditioner up to velocity_pc_lag steps (here 3), the direct one
    refactors every step, and both give the same velocity to solver tolerance."""
    opts = PETSc.Options()
    res, fls = {}, {}
    msh, ft = tagged_box(16)  # one mesh: under MPI a second one may be partitioned differently
    for solver in ("iterative", "direct"):
        st = fluid_only_state(msh, ft)
        moving_disc(st, 0)
        opts["velocity_pc_lag"] = 3
        try:
            fl = FluidStep(st, fluid_cfg(cfg_for(mu_ratio=5.0).replace(solver={"fluid": solver}), kind))
        finally:
            opts.delValue("velocity_pc_lag")
        st.u.interpolate(shear(2))
        for n in range(7):
            moving_disc(st, n + 1)
            fl.advance(1e-3)
        res[solver], fls[solver] = st.u.x.array.copy(), fl
    it, di = fls["iterative"], fls["direct"]
    assert it.velocity.assemblies == di.velocity.assemblies == 8  # construction + every step
    assert it.velocity.lag.setups == 3  # steps 1, 4, 7
    assert di.velocity.lag.setups == 7  # a factorization is never reused for a changed matrix
    scale = COMM.allreduce(np.abs(res["direct"]).max(), op=MPI.MAX)
    diff = COMM.allreduce(np.abs(res["direct"] - res["iterative"]).max(), op=MPI.MAX)
    assert diff < 1e-8 * scale, diff / scale
    for fl in fls.values():
        fl.destroy()


def test_lagged_preconditioner_failure_rebuilds():
    """A solve that fails with a stale preconditioner is repeated once with a fresh one
    (a failure then is an error); here max_it is so low that both fail."""
    msh, ft = tagged_box(8)
    st = fluid_only_state(msh, ft)
    moving_disc(st, 0)
    fl = FluidStep(st, fluid_cfg(cfg_for(mu_ratio=5.0), "box_shear"))
    st.u.interpolate(shear(2))
    fl.advance(1e-3)
    fl.velocity.ksp.setTolerances(max_it=1)
    moving_disc(st, 1)
    with pytest.raises(SolverError, match="velocity_"):
        fl.advance(1e-3)
    assert fl.velocity.lag.setups == 2  # the lagged try, then a rebuild
    fl.destroy()


@pytest.mark.mpi
def test_componentwise_mass_product():
    """solvers.componentwise: the P2 vector mass matrix (walls and periodic slaves
    included) is I ⊗ M_s and its product is replaced, bit for bit here; a matrix with
    cross-component entries (the ũ matrix) is returned as it is."""
    from femvesicle.solvers import componentwise

    msh, ft = tagged_box(6)
    st = fluid_only_state(msh, ft)
    fl = FluidStep(st, fluid_cfg(cfg_for(), "walls_periodic"))
    assert fl.update.op is not fl.update.A and fl.update.op.getType() == "python"
    x, y = fl.update.A.createVecs()
    z = y.duplicate()
    x.setRandom()
    fl.update.A.mult(x, y)
    fl.update.op.mult(x, z)
    z.axpy(-1.0, y)
    assert z.norm() <= 1e-15 * y.norm()
    assert componentwise(fl.velocity.A, 2) is fl.velocity.A
    for v in (x, y, z):
        v.destroy()
    fl.destroy()


def test_failed_factorization_redone_from_a_fresh_analysis(caplog):
    """A factorization that fails to build (DIVERGED_PCSETUP_FAILED) is redone once from a
    fresh symbolic analysis (the PC reset), with MUMPS's workspace doubled when INFOG(1)
    says it was too small; failing again it is an error naming the KSP. Here the second
    field has no rows at all (structurally singular), so both builds fail."""
    import logging

    from femvesicle.boundary import ConstrainedSpace
    from femvesicle.solvers import DIRECT, LinearSystem

    msh = mesh.create_unit_square(MPI.COMM_WORLD, 4, 4)
    P1 = ufl.FiniteElement("Lagrange", msh.ufl_cell(), 1)
    W = fem.FunctionSpace(msh, ufl.MixedElement([P1, P1]))
    (u, _), (v, _) = ufl.TrialFunctions(W), ufl.TestFunctions(W)
    a, L = fem.form(u * v * ufl.dx), fem.form(v * ufl.dx)
    sys = LinearSystem(a, L, ConstrainedSpace(W), "singular_test_", dict(DIRECT, mat_mumps_icntl_24=0),
                       constant=True)
    sys.assemble_rhs()
    with caplog.at_level(logging.INFO, logger="femvesicle"), pytest.raises(SolverError, match="singular_test_"):
        sys.solve("singular test")
    assert "redoing its analysis" in caplog.text and "MUMPS INFOG(1) = " in caplog.text
    assert sys.lag.setups == 2  # the first build and the one after the reset
    sys.destroy()
