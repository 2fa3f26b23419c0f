"""Field transfer between meshes (femvesicle.transfer).

Exactness on refinements, convergence on unrelated meshes, points outside the
source (nudged and counted), conservation restored to round-off, the velocity made
discretely divergence free again, and the same result on 1 and 2 ranks.
"""
import math

import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh as dmesh
from mpi4py import MPI

from femvesicle import adapt, config, transfer
from femvesicle.initial import initial_state, set_phi
from femvesicle.meshes import box
from femvesicle.state import State

COMM = MPI.COMM_WORLD


def integral(expr, msh):
    return msh.comm.allreduce(fem.assemble_scalar(fem.form(expr * ufl.dx(domain=msh))), op=MPI.SUM)


def gathered(f):
    """(coords (N, 3), values (N, bs)) of the owned dofs of f on all ranks, sorted by
    coordinates: a partition-independent view for comparing fields."""
    V = f.function_space
    n = V.dofmap.index_map.size_local
    bs = V.dofmap.index_map_bs
    X = V.tabulate_dof_coordinates()[:n]
    vals = f.x.array[: n * bs].reshape(n, bs)
    X = np.vstack(V.mesh.comm.allgather(X))
    vals = np.vstack(V.mesh.comm.allgather(vals))
    order = np.lexsort(np.round(X, 10).T[::-1])
    return X[order], vals[order]


def smooth(x):
    return np.sin(1.3 * x[0]) * np.cos(0.7 * x[1]) + np.exp(0.3 * x[0] * x[1])


def smooth_vec(x):
    return np.vstack([np.sin(x[1]) * np.cos(0.5 * x[0]), np.exp(0.2 * x[0]) - x[1] ** 3 / 5])


def refined(msh, radius=1.2):
    """msh refined (Plaza, redistributed) on the edges inside a disc."""
    msh.topology.create_entities(1)
    edges = dmesh.locate_entities(msh, 1, lambda x: x[0] ** 2 + x[1] ** 2 < radius**2)
    return dmesh.refine(msh, edges, redistribute=True)


# ---------------------------------------------------------------- exactness on refinements
@pytest.mark.mpi
def test_p1_exact_on_refinement():
    coarse = dmesh.create_rectangle(COMM, [[-2, -2], [2, 2]], [12, 12])
    fine = refined(refined(coarse), 0.7)
    V, Vf = fem.FunctionSpace(coarse, ("Lagrange", 1)), fem.FunctionSpace(fine, ("Lagrange", 1))
    f = fem.Function(V)
    f.interpolate(smooth)
    g = transfer.transfer(f, Vf)
    # the same piecewise-linear function: its integrals agree to round-off
    for expr in (lambda u: u, lambda u: u**2, lambda u: ufl.inner(ufl.grad(u), ufl.grad(u))):
        a, b = integral(expr(f), coarse), integral(expr(g), fine)
        assert abs(a - b) <= 1e-13 * abs(a), (a, b)
    # nodal values coincide at the old nodes, and the new nodes carry the P1 interpolant
    from scipy.spatial import cKDTree

    Xc, vc = gathered(f)
    Xf, vf = gathered(g)
    d, idx = cKDTree(Xc).query(Xf)
    old = d < 1e-12
    assert old.sum() == len(Xc)
    assert np.abs(vf[old] - vc[idx[old]]).max() <= 1e-14
    # back onto the coarse mesh: f is reproduced exactly
    back = transfer.transfer(g, V)
    assert np.abs(back.x.array - f.x.array).max() <= 1e-14


@pytest.mark.mpi
def test_p2_vector_exact_on_refinement():
    coarse = dmesh.create_rectangle(COMM, [[-2, -2], [2, 2]], [10, 10])
    fine = refined(coarse)
    V = fem.VectorFunctionSpace(coarse, ("Lagrange", 2))
    Vf = fem.VectorFunctionSpace(fine, ("Lagrange", 2))
    u = fem.Function(V)
    u.interpolate(smooth_vec)
    w = transfer.transfer(u, Vf)
    for expr in (lambda v: ufl.inner(v, v), lambda v: ufl.inner(ufl.grad(v), ufl.grad(v)), ufl.div):
        a, b = integral(expr(u), coarse), integral(expr(w), fine)
        assert abs(a - b) <= 1e-12 * max(abs(a), 1.0), (a, b)
    # a quadratic field is P2 itself: reproduced at every new dof
    quad = lambda x: np.vstack([x[0] * x[1] + x[0] ** 2, 1 - x[1] ** 2 + 0.5 * x[0]])  # noqa: E731
    u.interpolate(quad)
    w = transfer.transfer(u, Vf)
    ref = fem.Function(Vf)
    ref.interpolate(quad)
    err = COMM.allreduce(np.abs(w.x.array - ref.x.array).max(), op=MPI.MAX)
    assert err <= 1e-13


# ---------------------------------------------------------------- unrelated meshes
def test_convergence_on_unrelated_meshes():
    """Source: right-diagonal N×N; destination: crossed (N·1.37)×(N·1.19), nodes
    nowhere near the source's.  The max error at the destination dofs is the source's
    interpolation error: O(h²) for P1, O(h³) for P2.  Measured rates 2.0 / 3.0."""
    errs = {1: [], 2: []}
    Ns = (16, 32, 64)  # N = 8 is pre-asymptotic (P1 rate 1.64 from 8 to 16)
    for N in Ns:
        src = dmesh.create_rectangle(COMM, [[-2, -2], [2, 2]], [N, N])
        dst = dmesh.create_rectangle(COMM, [[-2, -2], [2, 2]], [int(1.37 * N), int(1.19 * N)],
                                     diagonal=dmesh.DiagonalType.crossed)
        for deg in (1, 2):
            f = fem.Function(fem.FunctionSpace(src, ("Lagrange", deg)))
            f.interpolate(smooth)
            Vd = fem.FunctionSpace(dst, ("Lagrange", deg))
            g = transfer.transfer(f, Vd)
            ref = fem.Function(Vd)
            ref.interpolate(smooth)
            errs[deg].append(COMM.allreduce(np.abs(g.x.array - ref.x.array).max(), op=MPI.MAX))
    for deg, e in errs.items():
        rates = [math.log2(e[i] / e[i + 1]) for i in range(len(e) - 1)]
        print(f"P{deg} max errors {e}, rates {rates}")
        assert min(rates) >= deg + 1 - 0.25, (deg, e, rates)


@pytest.mark.mpi
def test_points_outside_are_nudged_and_counted():
    msh = dmesh.create_rectangle(COMM, [[-2, -2], [2, 2]], [9, 9])
    V = fem.FunctionSpace(msh, ("Lagrange", 1))
    f = fem.Function(V)
    f.interpolate(lambda x: 1 + 2 * x[0] - 3 * x[1])  # linear: extrapolation is exact
    # every rank asks for its own points: one far inside, two just outside the box
    pts = np.array([[0.1 + 0.1 * COMM.rank, 0.2, 0], [2 + 1e-12, 0.3, 0], [-2 - 1e-9, -2 - 1e-9, 0]])
    loc = transfer.PointLocator(msh, pts)
    vals = loc.eval([f])[:, 0]
    assert loc.stats["n_points"] == 3 * COMM.size
    assert loc.stats["n_nudged"] == 2 * COMM.size
    assert loc.stats["max_nudge"] <= 2e-9
    assert np.allclose(vals, 1 + 2 * pts[:, 0] - 3 * pts[:, 1], rtol=0, atol=1e-12)


# ---------------------------------------------------------------- the State
def _cfg(h=0.05, **extra):
    ov = ["mesh.dim=2", f"mesh.h_membrane={h}", "mesh.h_bulk=0.4", "composition.a_ld=0.3"]
    return config.load(overrides=ov + [f"{k}={v}" for k, v in extra.items()])


def _state(comm, cfg):
    msh, _, ft = box.mesh_from_config(comm, cfg)
    return initial_state(msh, ft, cfg)


@pytest.mark.mpi
def test_transfer_state_restores_conservation():
    """gmsh band mesh → adaptive mesh (not nested).  ∫φ and ∫ζ_φ c are restored to
    round-off.  The area ∫ζ_φ is not restored: its change must stay below the source
    mesh's own area discretization error |S_h − S| (S the ellipse perimeter).  Measured
    (h = 0.05, 0.025, 0.0125; ε = 0.05): transfer change 3.6e-3, 6.6e-4, 1.6e-4,
    area error 1.2e-2, 3.1e-3, 7.7e-4 — both O(h²), the change ≈ 0.2–0.3 × the error."""
    from scipy.integrate import quad

    cfg = _cfg()
    st = _state(COMM, cfg)
    st.t, st.step = 0.7, 42
    m2, ft2, _ = adapt.adapted_mesh_from_config(COMM, cfg)
    new = transfer.transfer_state(st, m2, ft2, cfg)
    tr = new.extras["transfer"]
    b, i, a = tr["before"], tr["interpolated"], tr["after"]
    for k in ("int_phi", "int_zeta_c"):
        assert abs(a[k] - b[k]) <= 1e-10 * abs(b[k]), (k, b[k], i[k], a[k])
    assert abs(i["int_zeta_c"] - b["int_zeta_c"]) > 1e-8 * abs(b["int_zeta_c"])  # there was work to do
    P = quad(lambda t: math.hypot(math.sin(t), 0.7 * math.cos(t)), 0, 2 * math.pi)[0]
    area_err = abs(b["area"] - P) / P
    assert abs(a["area"] - b["area"]) / b["area"] <= 0.5 * area_err, (a["area"], b["area"], P)
    assert (new.t, new.step, new.S0) == (0.7, 42, st.S0)
    assert new.mesh is m2 and new.facet_tags is ft2
    assert new.all_finite()
    assert tr["nudged_P1"]["n_nudged"] == 0  # the boxes coincide


@pytest.mark.mpi
def test_divergence_free_projection_converges():
    """u = (y, 0) + 0.1 ∇χ with ∇χ = 0 on ∂Ω: the projection keeps the boundary values,
    makes the weak divergence vanish (∫q∇·u = 0 for all P1 q) and converges to (y, 0)
    at O(h²) in L² (measured 0.188, 0.050, 0.0127)."""
    pi = math.pi

    def field(x):
        gx = -pi * (np.cos(pi * x[0] / 2) + 1) * np.sin(pi * x[0] / 2) * (np.cos(pi * x[1] / 2) + 1) ** 2
        gy = -pi * (np.cos(pi * x[1] / 2) + 1) * np.sin(pi * x[1] / 2) * (np.cos(pi * x[0] / 2) + 1) ** 2
        return np.vstack([x[1] + 0.1 * gx, 0.1 * gy])

    errs = []
    for N in (16, 32):
        msh = dmesh.create_rectangle(COMM, [[-2, -2], [2, 2]], [N, N])
        Vu = fem.VectorFunctionSpace(msh, ("Lagrange", 2))
        u = fem.Function(Vu)
        u.interpolate(field)
        r = transfer.divergence_free_projection(u)
        assert r["before"]["div_weak"] > 0.1
        assert r["after"]["div_weak_all"] <= 1e-12 * r["after"]["u_L2"], r
        x = ufl.SpatialCoordinate(msh)
        e = u - ufl.as_vector([x[1], 0])
        errs.append(math.sqrt(integral(ufl.inner(e, e), msh)))
    assert errs[1] <= errs[0] / 3.5, errs


@pytest.mark.mpi
def test_transfer_state_velocity_divergence_free():
    """A discretely divergence-free u on the band mesh (shear (y, 0) plus a perturbation
    vanishing on the walls, projected) is transferred to the adaptive mesh: the weak
    divergence of the transferred field is interpolation error, the projection brings it
    to round-off (the boundary flux is 0: the wall trace (y, 0) is transferred exactly)
    and changes ‖u‖ by far less than the perturbation."""
    cfg = _cfg()
    st = _state(COMM, cfg)
    st.u.interpolate(lambda x: np.vstack([x[1], 0 * x[0]]) + 0.3 * (4 - x[0] ** 2) * (4 - x[1] ** 2) / 16
                     * np.vstack([np.sin(2 * x[0]) * np.cos(x[1]), np.cos(x[0]) * np.sin(3 * x[1])]))
    transfer.divergence_free_projection(st.u)
    m2, ft2, _ = adapt.adapted_mesh_from_config(COMM, cfg)
    new = transfer.transfer_state(st, m2, ft2, cfg)
    d = new.extras["transfer"]["divergence"]
    print("divergence", d)
    assert d["old"]["div_weak_all"] <= 1e-12 * d["old"]["u_L2"]
    assert abs(d["before"]["flux"]) <= 1e-12 and abs(d["after"]["flux"]) <= 1e-12
    assert d["before"]["div_weak_all"] > 1e3 * d["after"]["div_weak_all"]
    assert d["after"]["div_weak_all"] <= 1e-12 * d["after"]["u_L2"]
    assert abs(d["after"]["u_L2"] - d["old"]["u_L2"]) <= 1e-3 * d["old"]["u_L2"]


# ---------------------------------------------------------------- 1 rank vs 2 ranks
@pytest.mark.mpi
def test_same_result_on_any_number_of_ranks():
    """The same transfer on COMM_WORLD and on COMM_SELF (every rank redoes it serially):
    conserved quantities to 1e-12 relative, every transferred field equal at the same
    coordinates.  Under mpirun -n 2 this compares 1 and 2 ranks."""
    cfg = _cfg()
    out = {}
    for name, comm in (("self", MPI.COMM_SELF), ("world", COMM)):
        st = _state(comm, cfg)
        st.u.interpolate(lambda x: np.vstack([x[1], 0.1 * np.sin(x[0])]))
        m2, ft2, info = adapt.adapted_mesh_from_config(comm, cfg)
        new = transfer.transfer_state(st, m2, ft2, cfg, project_velocity=False)
        out[name] = (new.extras["transfer"], info, gathered(new.phi), gathered(new.c), gathered(new.u))
    (ts, infos, *fs), (tw, infow, *fw) = out["self"], out["world"]
    assert infos["cells"] == infow["cells"] and infos["vertices"] == infow["vertices"]
    for stage in ("before", "interpolated", "after"):
        for k, v in ts[stage].items():
            assert abs(v - tw[stage][k]) <= 1e-12 * abs(v), (stage, k, v, tw[stage][k])
    for (Xs, vs), (Xw, vw) in zip(fs, fw):
        assert Xs.shape == Xw.shape
        assert np.abs(Xs - Xw).max() <= 1e-12
        assert np.abs(vs - vw).max() <= 1e-12, np.abs(vs - vw).max()


def test_phi_on_new_mesh_matches_analytic_profile():
    """Transferring the initial φ against interpolating the analytic profile on the new
    mesh. "nodal" (φ interpolated) is within the source's P1 interpolation error:
    ‖φ − I_h φ‖∞ ≤ R²/2 |D²φ|∞ (Waldron; R the circumradius, e/√3 for near-equilateral
    cells, e ≤ 1.5 h in the gmsh band), |D²φ| ≤ |φ''| + |φ'| κ_max = 0.385/ε² +
    κ_max/(√2 ε), κ_max = 1/0.7² for the ellipse; at h = ε = 0.05: bound 0.17, measured
    0.045. "profile" (ψ = atanh φ interpolated, nearly linear across the membrane) is at
    least 4x closer (measured 0.0074, 6x; at h = ε/2 0.0021 against 0.017, 8x)."""
    cfg = _cfg()
    st = _state(COMM, cfg)
    m2, ft2, _ = adapt.adapted_mesh_from_config(COMM, cfg)
    ref = State.on_mesh(m2, ft2)
    set_phi(ref, cfg)
    err = {}
    for mode in transfer.PHI_TRANSFERS:
        new = transfer.transfer_state(st, m2, ft2, cfg, restore=False, phi_transfer=mode)
        err[mode] = COMM.allreduce(np.abs(new.phi.x.array - ref.phi.x.array).max(), op=MPI.MAX)
    h, eps = cfg.mesh.h_membrane, cfg.interface.eps_phi
    d2 = 0.385 / eps**2 + (1 / 0.7**2) / (math.sqrt(2) * eps)
    bound = (1.5 * h) ** 2 / 3 / 2 * d2
    print("max |phi_transfer - phi_analytic|", err, "bound", bound)
    assert err["nodal"] <= bound
    assert err["profile"] <= err["nodal"] / 4


def test_profile_split_inverts_and_keeps_overshoot():
    """φ = tanh ψ + r exactly, r = 0 for |φ| ≤ PROFILE_CLIP, and an overshoot |φ| > 1
    (Cahn–Hilliard profiles overshoot by ~1e-3) is kept in r."""
    phi = np.array([-1.002, -1.0, -0.999999, -0.5, 0.0, 0.3, 0.9999999, 1.0, 1.0015])
    psi, r = transfer.profile_split(phi)
    assert np.all(np.isfinite(psi))
    assert np.abs(np.tanh(psi) + r - phi).max() <= 1e-15
    inside = np.abs(phi) <= transfer.PROFILE_CLIP
    assert np.all(r[inside] == 0)
    assert r[-1] == pytest.approx(1.0015 - transfer.PROFILE_CLIP) and r[0] == pytest.approx(-1.002 + transfer.PROFILE_CLIP)


@pytest.mark.mpi
def test_divergence_free_projection_iterative_3d():
    """3D default: FGMRES with the block-triangular Schur preconditioner (rtol 1e-12 on
    the residual): the weak divergence drops from O(1) to ≤ 1e-10 ‖u‖ (measured 1e-11)
    and agrees with the direct solve to the same tolerance."""
    msh = dmesh.create_box(COMM, [[-1.5] * 3, [1.5] * 3], [5, 5, 5])
    Vu = fem.VectorFunctionSpace(msh, ("Lagrange", 2))

    def field(x):
        b = (2.25 - x[0] ** 2) * (2.25 - x[1] ** 2) * (2.25 - x[2] ** 2) / 10
        return np.vstack([x[2] + b * np.sin(2 * x[0]), b * np.cos(x[0]) * np.sin(3 * x[1]), b * np.sin(x[2])])

    out = {}
    for solver in ("iterative", "direct"):
        u = fem.Function(Vu)
        u.interpolate(field)
        r = transfer.divergence_free_projection(u, solver=solver)
        assert r["before"]["div_weak_all"] > 0.1
        assert r["after"]["div_weak_all"] <= 1e-10 * r["after"]["u_L2"], r
        out[solver] = u.x.array.copy()
    diff = COMM.allreduce(np.abs(out["iterative"] - out["direct"]).max(), op=MPI.MAX)
    assert diff <= 1e-9, diff
