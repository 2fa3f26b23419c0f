"""Initial states and geometric diagnostics against exact values."""
import math

import numpy as np
import pytest
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import config, geometry, initial
from femvesicle.diagnostics import inclination_deg, reduced_volume
from helpers import setup


def spheroid(a, b):
    """Exact volume and area of the prolate spheroid with semi-axes a >= b = c."""
    e = math.sqrt(1 - b**2 / a**2)
    return 4 / 3 * math.pi * a * b * b, 2 * math.pi * b * b * (1 + a / (b * e) * math.asin(e))


def ellipse_perimeter(a, b):
    """Ramanujan's second approximation (relative error < 1e-9 for b/a >= 0.5)."""
    h = ((a - b) / (a + b)) ** 2
    return math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))


@pytest.mark.mpi
def test_circle_length_2pi():
    # eps = 0.05 on a band with h_membrane = 0.0125 (h/eps = 1/4)
    _, _, r = setup(["vesicle.shape='circle'", "mesh.h_membrane=0.0125"])
    assert r["area"] == pytest.approx(2 * math.pi, rel=5e-3)


SPHERE = ["mesh.dim=3", "vesicle.shape='sphere'", "mesh.half_lengths=[1.35,1.35,1.35]",
          "mesh.h_bulk=0.4", "mesh.band_width=0.15"]


@pytest.mark.slow
def test_sphere_area_4pi():
    # eps = 0.05, band 0.15 with h_membrane = 0.035 (1.3M tets, ~4 min): measured 0.94%
    _, _, r = setup(SPHERE + ["mesh.h_membrane=0.035"])
    assert r["area"] == pytest.approx(4 * math.pi, rel=1e-2)


@pytest.mark.mpi
def test_sphere_area_converges_to_4pi():
    """Fast version: the P1 error of ∫ζ_φ is O((h/ε)²); halving h/ε must cut it ~4×."""
    err = []
    for h in (0.1, 0.07):
        _, _, r = setup(SPHERE + [f"mesh.h_membrane={h}"])
        err.append(r["area"] / (4 * math.pi) - 1)
    assert 0 < err[1] < err[0] < 0.06
    assert math.log(err[0] / err[1]) / math.log(0.1 / 0.07) > 1.5


def test_ellipse_area_and_perimeter():
    a, b = 1.0, 0.5
    _, _, r = setup([f"vesicle.axes=[{a},{b}]", "vesicle.angle_deg=20", "mesh.h_membrane=0.0125"])
    # The diffuse volume exceeds the sharp one by 2π·(√2ε)²π²/24 (0.8% here): within 1%.
    assert r["volume"] == pytest.approx(math.pi * a * b, rel=1e-2)
    assert r["area"] == pytest.approx(ellipse_perimeter(a, b), rel=1e-2)
    assert r["reduced_volume"] == pytest.approx(4 * math.pi * math.pi * a * b / ellipse_perimeter(a, b) ** 2, rel=2e-2)


ELLIPSOID = ["mesh.dim=3", "vesicle.axes=[1.0,0.7,0.7]", "mesh.half_lengths=[1.3,1.0,1.0]", "mesh.h_bulk=0.4"]


@pytest.mark.mpi
def test_ellipsoid_volume():
    # The diffuse volume exceeds the sharp one by ≈ (π²ε²/12)·∫(κ₁+κ₂)dA/... ∝ ε²: at eps = 0.03
    # it is below 1%; the volume integrand needs no gradient, so h = 2ε suffices.
    _, _, r = setup(ELLIPSOID + ["interface.eps_phi=0.03", "interface.eps_c=0.03",
                                 "mesh.h_membrane=0.06", "mesh.band_width=0.12"])
    assert r["volume"] == pytest.approx(spheroid(1.0, 0.7)[0], rel=1e-2)


@pytest.mark.slow
def test_ellipsoid_area():
    _, _, r = setup(ELLIPSOID + ["mesh.h_membrane=0.035", "mesh.band_width=0.15"])
    assert r["area"] == pytest.approx(spheroid(1.0, 0.7)[1], rel=1e-2)


@pytest.mark.parametrize("b, v_exact, v_paper", [(0.7, 0.96876, 0.95), (0.35, 0.79300, 0.80),
                                                 (0.25, 0.69140, 0.70), (0.565, 0.92543, 0.91)])
def test_paper_ellipsoid_reduced_volume_exact(b, v_exact, v_paper):
    """Exact reduced volume of the paper's spheroids; the paper's rounded values ("v ≈")
    differ from the exact ones by up to 0.019 (docs/choices.md)."""
    V, S = spheroid(1.0, b)
    assert reduced_volume(V, S, 3) == pytest.approx(v_exact, abs=1e-5)
    assert abs(v_exact - v_paper) < 0.02


@pytest.mark.slow
@pytest.mark.parametrize("b", [0.7, 0.35, 0.25, 0.565])
def test_paper_ellipsoid_reduced_volume_diffuse(b):
    """Diagnostics on the diffuse field against the exact reduced volume."""
    V, S = spheroid(1.0, b)
    # eps = 0.03 for the volume, h = 0.03 for the area: ~2M tets, slow
    _, _, r = setup(["mesh.dim=3", f"vesicle.axes=[1.0,{b},{b}]", "mesh.half_lengths=[1.3,1.0,1.0]",
                     "interface.eps_phi=0.03", "interface.eps_c=0.03", "mesh.h_membrane=0.025",
                     "mesh.h_bulk=0.4", "mesh.band_width=0.1"])
    assert r["reduced_volume"] == pytest.approx(reduced_volume(V, S, 3), rel=2e-2)


@pytest.mark.parametrize("angle", [-60, -30, 0, 15, 45, 60])
def test_theta_ellipse(angle):
    _, _, r = setup(["vesicle.axes=[1.0,0.6]", f"vesicle.angle_deg={angle}", "mesh.h_membrane=0.05",
                     "mesh.h_bulk=0.2"])
    assert r["theta_deg"] == pytest.approx(angle, abs=0.5)


@pytest.mark.mpi
@pytest.mark.parametrize("angle", [-60, 30])
def test_theta_ellipsoid(angle):
    # theta needs only volume moments: a coarse band suffices
    _, _, r = setup(["mesh.dim=3", "vesicle.axes=[1.0,0.6,0.6]", f"vesicle.angle_deg={angle}",
                     "mesh.h_membrane=0.1", "mesh.h_bulk=0.4", "mesh.band_width=0.15"])
    assert r["theta_deg"] == pytest.approx(angle, abs=0.5)


def test_theta_of_gyration_tensor_exact():
    for ang in (-89.0, -60.0, 0.0, 33.0, 60.0, 89.0):
        R = geometry.rotation(3, ang)
        G = R @ np.diag([1.0, 0.2, 0.1]) @ R.T
        assert inclination_deg(G, 3) == pytest.approx(ang, abs=1e-9)
    assert math.isnan(inclination_deg(np.eye(2), 2))


def test_signed_distance_ellipse_exact_points():
    v = config.load(overrides=["vesicle.axes=[1.0,0.5]"]).vesicle
    x = np.array([[2.0, 0.0, 0.0], [0.0, 1.5, 0.0], [0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 0.2, 0.0]]).T
    d = geometry.signed_distance(x, v, 2)
    # (0.5, 0): closest points (2/3, ±sqrt(5)/6) at distance sqrt(1/6)
    assert d == pytest.approx([1.0, 1.0, -0.5, -math.sqrt(1 / 6), -0.3], abs=1e-10)
    # prolate spheroid: a point on the long axis inside
    d3 = geometry.ellipsoid_distance(np.array([[0.0], [0.0], [0.0]]), np.array([1.0, 0.7, 0.7]))
    assert d3 == pytest.approx([-0.7], abs=1e-10)
    # generic points: distance attained at a point on the ellipse, with the normal condition
    rng = np.random.default_rng(1)
    y = rng.uniform(-1.5, 1.5, size=(2, 200))
    d = geometry.ellipsoid_distance(y, np.array([1.0, 0.5]))
    # compare with a dense polygon
    s = np.linspace(0, 2 * np.pi, 200001)
    P = np.stack([np.cos(s), 0.5 * np.sin(s)])
    dd = np.min(np.linalg.norm(y[:, :, None] - P[:, None, ::10], axis=0), axis=1)
    assert np.abs(np.abs(d) - dd).max() < 2e-4


# ---------------------------------------------------------------- composition
@pytest.mark.mpi
@pytest.mark.parametrize("caps, a_ld", [(1, 0.3), (2, 0.4), (1, 0.7)])
def test_caps_area_fraction_and_count(caps, a_ld):
    _, st, r = setup(["composition.init='caps'", f"composition.caps={caps}", f"composition.a_ld={a_ld}",
                      "mesh.h_membrane=0.04", "mesh.h_bulk=0.2"])
    assert r["a_ld"] == pytest.approx(a_ld, rel=1e-2)
    assert r["n_ld_domains"] == caps
    assert r["n_lo_domains"] == (1 if caps == 1 else 2)
    # the (single) cap sits at the +x tip
    if caps == 1:
        X = st.V.tabulate_dof_coordinates()
        on = (np.abs(st.phi.x.array) < 0.5)
        ld = on & (st.c.x.array > 0)
        xs = MPI.COMM_WORLD.allreduce(X[ld, 0].min() if ld.any() else np.inf, op=MPI.MIN)
        assert xs > 0 or a_ld > 0.5


@pytest.mark.mpi
@pytest.mark.parametrize("n, a_lo", [(6, 0.65), (12, 0.64)])
def test_symmetric_domains_3d_count(n, a_lo):
    _, _, r = setup(["mesh.dim=3", "vesicle.shape='sphere'", "mesh.half_lengths=[1.5,1.5,1.5]",
                     "mesh.h_membrane=0.1", "mesh.h_bulk=0.4", "mesh.band_width=0.15",
                     "composition.init='domains'", f"composition.n_domains={n}",
                     f"composition.a_ld={1 - a_lo}"])
    assert r["a_ld"] == pytest.approx(1 - a_lo, rel=1e-2)
    assert r["n_lo_domains"] == n
    assert r["n_ld_domains"] == 1  # l_d surrounds the separated l_o domains


@pytest.mark.mpi
def test_symmetric_domains_2d_count():
    _, _, r = setup(["vesicle.shape='circle'", "mesh.h_membrane=0.04", "mesh.h_bulk=0.2",
                     "composition.init='domains'", "composition.n_domains=6", "composition.a_ld=0.5"])
    assert (r["n_lo_domains"], r["n_ld_domains"]) == (6, 6)


def test_icosahedron_directions():
    d = initial.symmetric_directions(12, 3)
    G = d @ d.T
    np.fill_diagonal(G, -2)
    # each vertex has 5 nearest neighbours at the icosahedron's angle arccos(1/√5)
    assert np.allclose(np.sort(G, axis=1)[:, -5:], 1 / math.sqrt(5))


@pytest.mark.mpi
def test_random_c_rank_independent_and_fraction():
    """Same seed → the same field on 1 and on all ranks; its fraction is a_ld within sampling error."""
    comm = MPI.COMM_WORLD
    a_ld, seed = 0.3, 7
    def field(c):
        m = dmesh.create_rectangle(c, [np.array([-2.0, -2.0]), np.array([2.0, 2.0])], [64, 64])
        from dolfinx import fem
        V = fem.FunctionSpace(m, ("Lagrange", 1))
        n_own = V.dofmap.index_map.size_local
        idx = initial.dof_input_indices(V)[:n_own]
        return idx, initial.random_c(V, a_ld, seed)[:n_own]
    idx, vals = field(comm)
    all_idx = np.concatenate(comm.allgather(idx))
    all_vals = np.concatenate(comm.allgather(vals))
    order = np.argsort(all_idx)
    sidx, svals = field(MPI.COMM_SELF)
    so = np.argsort(sidx)
    assert np.array_equal(all_idx[order], sidx[so])
    assert np.array_equal(all_vals[order], svals[so])
    n = svals.size
    frac = np.mean(svals > 0)
    assert abs(frac - a_ld) < 4 * math.sqrt(a_ld * (1 - a_ld) / n)
    assert set(np.unique(svals)) == {-1.0, 1.0}
    # a different seed gives a different field
    m = dmesh.create_rectangle(MPI.COMM_SELF, [np.array([-2.0, -2.0]), np.array([2.0, 2.0])], [64, 64])
    from dolfinx import fem
    V = fem.FunctionSpace(m, ("Lagrange", 1))
    assert not np.array_equal(initial.random_c(V, a_ld, seed + 1), initial.random_c(V, a_ld, seed))


@pytest.mark.mpi
def test_random_c_membrane_fraction():
    _, _, r = setup(["vesicle.shape='circle'", "composition.init='random'", "composition.a_ld=0.7",
                     "mesh.h_membrane=0.025", "composition.seed=3"])
    # ~2000 membrane vertices weighted by ζ: a few percent sampling error
    assert r["a_ld"] == pytest.approx(0.7, abs=0.05)


@pytest.mark.mpi
@pytest.mark.parametrize("R", [1.0, 0.5])
def test_initial_bending_energy_circle(R):
    """E_bend_sharp at t = 0 (ω of the analytic profile) is πκ/R: the normalization 1/η holds."""
    cfg, st, r = setup(["vesicle.shape='circle'", f"vesicle.radius={R}", "mesh.h_membrane=0.0125"])
    assert r["E_bend_sharp"] == pytest.approx(math.pi / R, rel=5e-3)
    # and ω's analytic profile agrees with the (noisier) projection in the mean
    from femvesicle.initial import set_omega
    from femvesicle.state import integrate
    import ufl
    before = integrate(st.comm, st.omega * ufl.dx)
    set_omega(st, cfg, method="projection")
    assert integrate(st.comm, st.omega * ufl.dx) == pytest.approx(before, rel=2e-2)
