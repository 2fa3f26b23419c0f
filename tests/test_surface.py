"""femvesicle.surface: domains counted on the φ_h = 0 surface, on exact synthetic patterns.

Membranes: the unit sphere (circle) with φ = tanh(−d/(√2ε)), ε = 0.1, on coarse
structured boxes (h = 0.15 in 3D), so the diffuse band |φ| < 0.8 (0.31 thick) is wider
than the domains and channels tested here. c = tanh(s/(√2ε_c)), ε_c = 0.1, with s a
signed distance-like function of the pattern. Meshes have an even number of cells so
that the planes x, y, z = 0 are mesh planes (a ring thinner than h centred on z = 0 is
then sampled by the P1 c at its centre).
"""
import math
from types import SimpleNamespace

import numpy as np
import pytest
from dolfinx import fem
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import surface
from femvesicle.diagnostics import count_domains
from femvesicle.initial import symmetric_directions

EPS = 0.1
W = math.sqrt(2) * EPS


def _fields(msh, phi_fn, c_fn, degree=1):
    V = fem.FunctionSpace(msh, ("Lagrange", degree))
    phi, c = fem.Function(V), fem.Function(V)
    phi.interpolate(phi_fn)
    c.interpolate(c_fn)
    return SimpleNamespace(phi=phi, c=c, V=V, comm=msh.comm)


def _box(comm, n=20, L=1.5):
    return dmesh.create_box(comm, [np.array([-L] * 3), np.array([L] * 3)], [n] * 3)


def sphere_phi(x):
    return np.tanh(-(np.linalg.norm(x, axis=0) - 1) / W)


def _unit(x):
    return x / np.maximum(np.linalg.norm(x, axis=0), 1e-14)


def caps_c(n, a_lo):
    """n l_o caps (c < 0) of angular radius α on symmetric directions, l_d between:
    the sharp l_o fraction n (1 − cos α)/2 = a_lo."""
    dirs = symmetric_directions(n, 3)
    alpha = math.acos(1 - 2 * a_lo / n)
    return lambda x: np.tanh((np.arccos(np.clip(dirs @ _unit(x), -1, 1)).min(axis=0) - alpha) / W)


def ring_c(w, gaps=()):
    """l_d band |z| < w (arc length ≈ w on the unit sphere), cut by gaps: (azimuth, half-width rad)."""
    def f(x):
        s = w - np.abs(x[2])
        az = np.arctan2(x[1], x[0])
        for a0, g in gaps:
            d = np.abs((az - a0 + np.pi) % (2 * np.pi) - np.pi)
            s = np.minimum(s, d - g)
        return np.tanh(s / W)
    return f


@pytest.fixture(scope="module")
def box():
    return _box(MPI.COMM_WORLD)


def test_sphere_surface_area(box):
    st = _fields(box, sphere_phi, lambda x: np.ones(x.shape[1]))
    mem = surface.extract_membrane(st.phi, st.c)
    if MPI.COMM_WORLD.rank == 0:
        assert mem.measure() == pytest.approx(4 * math.pi, rel=2e-3)  # measured 0.10% at h = 0.15
        # closed manifold: every edge in exactly two triangles, χ = 2
        e = np.sort(mem.cells[:, [0, 1, 1, 2, 0, 2]].reshape(-1, 2), axis=1)
        _, cnt = np.unique(e, axis=0, return_counts=True)
        assert (cnt == 2).all()
        assert len(mem.points) - len(cnt) + len(mem.cells) == 2
    r = surface.surface_domains(st)
    assert (r.n_ld, r.n_lo) == (1, 0)
    assert (r.ld[0].chi, r.ld[0].n_boundaries, r.ld[0].is_ring) == (2, 0, False)


def test_twelve_caps_where_the_volumetric_count_fails(box):
    """V1's 12 l_o domains at a_lo = 0.64: the l_d channels between neighbouring caps
    are ≈ 0.17 wide (sharp), about h and half the band: the band counter joins caps
    through cells spanning a channel (measured: 6 l_o), the surface sees all 12."""
    st = _fields(box, sphere_phi, caps_c(12, 0.64))
    r = surface.surface_domains(st)
    assert (r.n_lo, r.n_ld) == (12, 1)
    net = r.ld[0]
    assert (net.chi, net.n_boundaries, net.is_ring) == (2 - 12, 12, False)
    assert net.area_fraction == pytest.approx(0.36, abs=0.01)
    assert all(d.area_fraction == pytest.approx(0.64 / 12, rel=0.05) for d in r.lo)
    assert count_domains(st, -1) < 12  # the old volumetric count on the same fields


def test_six_caps(box):
    st = _fields(box, sphere_phi, caps_c(6, 0.65))
    r = surface.surface_domains(st)
    assert (r.n_lo, r.n_ld, r.ld[0].chi) == (6, 1, -4)
    assert all((d.chi, d.n_boundaries) == (1, 1) for d in r.lo)


def test_thin_ring_counts_as_one_ring_about_z(box):
    """An l_d band |z| < 0.05: 0.1 wide, a third of the band and under h = 0.15."""
    st = _fields(box, sphere_phi, ring_c(0.05))
    r = surface.surface_domains(st)
    assert (r.n_ld, r.n_lo) == (1, 2)
    ring = r.ld[0]
    assert (ring.chi, ring.n_boundaries, ring.n_complement, ring.is_ring) == (0, 2, 2, True)
    assert abs(ring.ring_axis[2]) > 0.999
    cols = r.columns()
    assert set(cols) == set(surface.SURFACE_COLUMNS)
    assert cols["n_ld_rings"] == 1 and cols["ring_axis_vorticity_cos"] < 0.03
    assert cols["ld_planarity"] > 0.95


def test_ring_with_a_gap_is_one_domain_not_a_ring(box):
    st = _fields(box, sphere_phi, ring_c(0.15, gaps=[(0.0, 0.3)]))
    r = surface.surface_domains(st)
    assert (r.n_ld, r.n_lo) == (1, 1)
    assert (r.ld[0].chi, r.ld[0].n_boundaries, r.ld[0].is_ring) == (1, 1, False)
    assert r.columns()["n_ld_rings"] == 0


@pytest.mark.parametrize("degree", [1, 2])
def test_broken_ring_two_arcs(box, degree):
    """P2 fields are interpolated to P1 (their vertex values) first."""
    st = _fields(box, sphere_phi, ring_c(0.15, gaps=[(0.0, 0.3), (math.pi, 0.3)]), degree)
    r = surface.surface_domains(st)
    assert (r.n_ld, r.n_lo) == (2, 1)
    assert not any(d.is_ring for d in r.ld)
    assert r.ld[0].area_fraction == pytest.approx(r.ld[1].area_fraction, rel=0.05)
    assert r.columns()["ld_planarity"] > 0.9  # a broken ring still lies in a plane


def test_ring_with_a_small_lo_island_is_still_a_ring(box):
    """A hole below min_fraction in the band: three boundary loops, but two complement pieces."""
    def c(x):
        s = 0.2 - np.abs(x[2])
        s = np.minimum(s, np.linalg.norm(x - np.array([[1.0], [0.0], [0.0]]), axis=0) - 0.1)
        return np.tanh(s / W)
    st = _fields(box, sphere_phi, c)
    r = surface.surface_domains(st, min_fraction=0.01)
    ring = r.ld[0]
    assert (ring.n_boundaries, ring.n_complement, ring.is_ring) == (3, 2, True)
    assert r.n_lo == 2 and r.n_small == 1


def test_body_frame_tips_and_ring_orientation():
    """Spheroids tilted by θ = 30° in the shear plane x–z, in body coordinates (ℓ, n, y):
    prolate 1 × 0.565 × 0.565 with l_d caps at both tips, one cap, and rings in the three
    body planes; oblate 1 × 0.5 × 1 (short axis n) with an l_d ring along its rim."""
    comm = MPI.COMM_WORLD
    msh = dmesh.create_box(comm, [np.array([-1.3] * 3), np.array([1.3] * 3)], [26] * 3)
    th = math.radians(30.0)
    ell, nrm = np.array([math.cos(th), 0, math.sin(th)]), np.array([-math.sin(th), 0, math.cos(th)])

    def body(x):
        return ell @ x, nrm @ x, x[1]

    def spheroid(ax):
        def phi(x):
            b = body(x)
            rho = np.sqrt(sum((bi / ai) ** 2 for bi, ai in zip(b, ax)))
            return np.tanh(-(rho - 1) * min(ax) / W)
        return phi

    prolate, oblate = spheroid((1.0, 0.565, 0.565)), spheroid((1.0, 0.5, 1.0))
    pats = {"caps": (prolate, lambda b: np.abs(b[0]) - 0.55), "cap": (prolate, lambda b: b[0] - 0.3),
            "vertical": (prolate, lambda b: 0.1 - np.abs(b[2])), "lateral": (prolate, lambda b: 0.1 - np.abs(b[1])),
            "waist": (prolate, lambda b: 0.15 - np.abs(b[0])), "rim": (oblate, lambda b: 0.1 - np.abs(b[1]))}
    res = {k: surface.surface_domains(_fields(msh, phi, lambda x, s=s: np.tanh(s(body(x)) / W)))
           for k, (phi, s) in pats.items()}
    caps = res["caps"]
    assert caps.theta_deg == pytest.approx(30.0, abs=0.5)
    assert caps.n_ld == 2 and caps.n_lo == 1
    assert all(d.tip_cos > 0.99 for d in caps.ld)
    # exact: caps |x₁| > 0.55 hold 0.391 of the area, centroids at x₁ = ±0.759
    assert sorted(d.centroid_body[0] for d in caps.ld) == pytest.approx([-0.759, 0.759], abs=0.01)
    assert sum(d.area_fraction for d in caps.ld) == pytest.approx(0.391, abs=0.01)
    col = caps.columns()
    assert col["ld_tip_fraction"] > 0.97 and col["ld_planarity"] < 0.2
    assert col["ld_axis_deg"] == pytest.approx(30.0, abs=1.0)
    assert col["shape_prolateness"] > 0.95
    assert res["cap"].columns()["ld_tip_fraction"] > 0.97  # one cap fills its own end
    for name, (vort, long, orient) in {"vertical": (1, 0, "vertical"), "lateral": (0, 0, "lateral"),
                                       "waist": (0, 1, "waist"), "rim": (0, 0, "lateral")}.items():
        r = res[name]
        assert r.n_ld == 1 and r.ld[0].is_ring and r.ld[0].orientation == orient, name
        col = r.columns()
        assert col["ring_axis_vorticity_cos"] == pytest.approx(vort, abs=0.05), name
        assert col["ring_axis_long_cos"] == pytest.approx(long, abs=0.05), name
        assert col["ld_tip_fraction"] < 0.6 and col["ld_planarity"] > 0.9, name
    assert res["rim"].theta_deg == pytest.approx(30.0, abs=0.5)
    assert res["rim"].columns()["shape_prolateness"] < 0.1  # oblate (measured 0.05)


def test_2d_arcs():
    msh = dmesh.create_rectangle(MPI.COMM_WORLD, [np.array([-1.5, -1.5]), np.array([1.5, 1.5])], [40, 40])
    st = _fields(msh, lambda x: np.tanh(-(np.hypot(x[0], x[1]) - 1) / W),
                 lambda x: np.cos(3 * np.arctan2(x[1], x[0])))
    r = surface.surface_domains(st)
    assert (r.n_ld, r.n_lo) == (3, 3)
    assert all((d.chi, d.n_boundaries, d.is_ring) == (1, 2, False) for d in r.ld)
    assert sum(d.area for d in r.ld + r.lo) == pytest.approx(2 * math.pi, rel=2e-3)
    col = r.columns()
    assert col["n_ld_rings"] == 0 and math.isnan(col["ld_planarity"])


@pytest.mark.mpi
def test_all_ranks_agree_with_one_rank():
    """The same fields on COMM_WORLD and on COMM_SELF give the same domains and columns."""
    out = []
    for comm in (MPI.COMM_WORLD, MPI.COMM_SELF):
        st = _fields(_box(comm, n=18), sphere_phi, ring_c(0.15, gaps=[(0.0, 0.3), (math.pi, 0.3)]))
        out.append(surface.surface_domains(st))
    a, b = out
    assert (a.n_ld, a.n_lo, a.n_small) == (b.n_ld, b.n_lo, b.n_small) == (2, 1, 0)
    for da, db in zip(a.ld + a.lo, b.ld + b.lo):
        assert (da.chi, da.n_boundaries, da.is_ring) == (db.chi, db.n_boundaries, db.is_ring)
        assert da.area == pytest.approx(db.area, rel=1e-12)
        assert np.allclose(da.centroid, db.centroid, atol=1e-12)
    ca, cb = a.columns(), b.columns()
    for k in surface.SURFACE_COLUMNS:
        assert ca[k] == pytest.approx(cb[k], rel=1e-9, abs=1e-12, nan_ok=True), k


def _two_disks(gap, r=0.6):
    """φ > 0 inside either of two disks of radius r centred on the x axis with ``gap``
    between them (gap < 0: they overlap into one dumbbell-like region)."""
    xc = r + gap / 2

    def phi(x):
        d = np.minimum(np.hypot(x[0] - xc, x[1]), np.hypot(x[0] + xc, x[1])) - r
        return np.tanh(-d / W)
    return phi


@pytest.mark.parametrize("gap, n", [(0.3, 2), (0.05, 2), (-0.2, 1)])
def test_separate_membranes_are_counted(gap, n):
    """A fission: two vesicles 0.3 and 0.05 apart (the second a quarter of ε, half a cell)
    have two membranes; overlapping disks (a neck) have one. c: l_d on the right vesicle,
    l_o on the left, so the domain count does not tell them apart."""
    msh = dmesh.create_rectangle(MPI.COMM_WORLD, [np.array([-2.0, -1.5]), np.array([2.0, 1.5])], [80, 60])
    st = _fields(msh, _two_disks(gap), lambda x: np.tanh(x[0] / W))
    r = surface.surface_domains(st)
    assert r.n_membranes == n
    assert r.columns()["n_membranes"] == n
    assert (r.n_ld, r.n_lo) == (1, 1) if n == 2 else True


def test_a_droplet_below_the_area_floor_is_not_a_membrane(box):
    """One sphere plus a speck of φ > 0 whose surface is under MIN_FRACTION of the total:
    one membrane (a stray cut cell is not a fission)."""
    def phi(x):  # a speck of radius 0.01 about the mesh vertex (1.35, 1.35, 1.35)
        speck = np.linalg.norm(x - np.array([[1.35], [1.35], [1.35]]), axis=0) - 0.01
        return np.maximum(sphere_phi(x), np.tanh(-speck / W))
    st = _fields(box, phi, lambda x: np.ones(x.shape[1]))
    assert surface.surface_domains(st).n_membranes == 1
    assert surface.surface_domains(st, min_fraction=0.0).n_membranes == 2  # the speck is there


@pytest.mark.mpi
def test_ghost_values_are_taken_from_their_owners():
    """Corrupted ghost entries of φ and c (as a field interpolated without a scatter can have,
    in the last bits) give the same domains: extract_membrane takes ghosts from their owners."""
    msh = _box(MPI.COMM_WORLD, n=18)
    clean = surface.surface_domains(_fields(msh, sphere_phi, ring_c(0.15, gaps=[(0.0, 0.3), (math.pi, 0.3)])))
    st = _fields(msh, sphere_phi, ring_c(0.15, gaps=[(0.0, 0.3), (math.pi, 0.3)]))
    for f in (st.phi, st.c):
        n_own = f.function_space.dofmap.index_map.size_local
        f.x.array[n_own:] = -f.x.array[n_own:]  # every ghost on the wrong side
    bad = surface.surface_domains(st)
    if MPI.COMM_WORLD.rank == 0:
        assert (bad.n_ld, bad.n_lo) == (clean.n_ld, clean.n_lo) == (2, 1)
        for da, db in zip(clean.ld + clean.lo, bad.ld + bad.lo):
            assert (da.chi, da.n_boundaries) == (db.chi, db.n_boundaries)
            assert da.area == pytest.approx(db.area, rel=1e-12)
