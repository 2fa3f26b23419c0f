"""A mesh that follows the membrane (femvesicle.adapt).

The band criterion is the one of tests/test_meshes.py: cells whose midpoint is within
band_width of the membrane have edges ≤ 1.5 h_membrane (2D; gmsh's own band meshes
meet the same bound).  The structured base cells are right triangles (legs a, a, √2a)
or Kuhn tetrahedra, refined by Plaza bisection, so the band's longest edge is √2 a =
1.24 h (2D) with a mean edge of 0.99 h (measured).  Those tests pin ``remesher="refine"``;
the gmsh remesher (the default, ``mesh.remesher``) has its own tests at the end.
"""
import dataclasses
import numpy as np
import pytest
from dolfinx import mesh as dmesh
from mpi4py import MPI

from femvesicle import adapt, config, geometry
from femvesicle.initial import initial_state, phi_profile
from femvesicle.meshes import box

COMM = MPI.COMM_WORLD


def _cfg(dim=2, h=0.05, **extra):
    if dim == 2:
        ov = ["mesh.dim=2", f"mesh.h_membrane={h}", "mesh.h_bulk=0.4", "composition.a_ld=0.3"]
    else:
        ov = ["mesh.dim=3", "mesh.half_lengths=[1.5,1.5,1.5]", f"mesh.h_membrane={h}", "mesh.h_bulk=0.4",
              "mesh.band_width=0.2", "composition.a_ld=0.3"]
    return config.load(overrides=ov + [f"{k}={v}" for k, v in extra.items()])


def _distance(vesicle, dim):
    return lambda x: geometry.signed_distance(x, vesicle, dim)


# ---------------------------------------------------------------- the mesh
@pytest.mark.mpi
def test_wall_tags():
    cfg = _cfg()
    msh, ft, _ = adapt.adapted_mesh_from_config(COMM, cfg)
    tdim = msh.topology.dim
    ext = dmesh.exterior_facet_indices(msh.topology)
    assert np.array_equal(np.sort(ft.indices), np.sort(ext))
    mid = dmesh.compute_midpoints(msh, tdim - 1, ft.indices)
    L = cfg.mesh.half_lengths
    for name, tag in list(box.WALL_TAGS.items())[: 2 * tdim]:
        axis, sign = "xyz".index(name[0]), (1 if name[1] == "+" else -1)
        sel = ft.values == tag
        assert np.allclose(mid[sel, axis], sign * L[axis], atol=1e-12)
        assert COMM.allreduce(int(sel.sum()), op=MPI.SUM) > 0


@pytest.mark.mpi
def test_band_resolution_initial_2d():
    cfg = _cfg(h=0.025, **{"mesh.h_bulk": 0.25})
    msh, _, info = adapt.adapted_mesh_from_config(COMM, cfg)
    r = box.band_cell_size(msh, _distance(cfg.vesicle, 2), cfg.mesh.band_width)
    h = cfg.mesh.h_membrane
    assert r["band_max"] <= 1.5 * h, r
    assert 0.9 * h <= r["band_mean"] <= 1.1 * h, r
    assert info["levels"] == info["base_levels"] == 3


@pytest.mark.mpi
def test_remesh_follows_translated_rotated_vesicle():
    """Move the vesicle (shift (0.25, −0.15), rotate 30°) on the initial band mesh: the
    monitor fires; the new mesh's band around the *moved* membrane is at h_membrane,
    the monitor is quiet again, ∫φ and ∫ζ_φ c are kept."""
    cfg = _cfg()
    msh, _, ft = box.mesh_from_config(COMM, cfg)
    st = initial_state(msh, ft, cfg)
    assert not adapt.needs_remesh(st, cfg)
    moved = dataclasses.replace(cfg.vesicle, center=(0.25, -0.15), angle_deg=30.0)
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, moved, 2), cfg.interface.eps_phi))
    mon = adapt.BandMonitor(cfg)
    assert mon.check(st)["fires"], mon.last
    new = adapt.remesh(st, cfg, remesher="refine")
    h = cfg.mesh.h_membrane
    r = box.band_cell_size(new.mesh, _distance(moved, 2), cfg.mesh.band_width)
    assert r["band_max"] <= 1.5 * h, r
    assert 0.9 * h <= r["band_mean"] <= 1.1 * h, r
    assert not mon.check(new)["fires"], mon.last
    assert mon.last["max_cell_size_over_h"] <= 1.0 + 1e-12
    rep = new.extras["remesh"]
    assert rep["rel_change_after"]["int_phi"] <= 1e-10
    assert rep["rel_change_after"]["int_zeta_c"] <= 1e-10
    # the new mesh's band moved: the old band around the initial membrane is coarse now
    old_band = box.band_cell_size(new.mesh, _distance(cfg.vesicle, 2), cfg.mesh.band_width)
    assert old_band["band_max"] > 3 * h


def test_remesh_3d_small():
    """A small 3D remesh from the gmsh band mesh (sphere r = 0.8 moved by (0.3, 0, −0.2);
    h = 0.15, ε = 0.075, band 0.3): the monitor fires, the new band has mean edge ≈ h,
    the monitor is quiet after, conservation restored.  (A sphere: the exact ellipsoid
    distance costs seconds per evaluation in 3D.)"""
    cfg = _cfg(dim=3, h=0.15, **{"interface.eps_phi": 0.075, "mesh.band_width": 0.3, "mesh.h_bulk": 0.6,
                                 "vesicle.shape": "'sphere'", "vesicle.radius": 0.8,
                                 "composition.init": "'uniform'"})
    msh, _, ft = box.mesh_from_config(COMM, cfg)
    st = initial_state(msh, ft, cfg)
    assert not adapt.needs_remesh(st, cfg)
    moved = dataclasses.replace(cfg.vesicle, center=(0.3, 0.0, -0.2))
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, moved, 3), cfg.interface.eps_phi))
    assert adapt.needs_remesh(st, cfg)
    new = adapt.remesh(st, cfg, remesher="refine")
    h = cfg.mesh.h_membrane
    r = box.band_cell_size(new.mesh, _distance(moved, 3), cfg.mesh.band_width)
    # 3D: Kuhn tetrahedra (edges a, √2a, √3a) and their Plaza children: longest √3a =
    # 1.37 h at mean edge h; test_meshes.py allows 1.8 h for gmsh's 3D band.
    assert r["band_max"] <= 1.5 * h, r
    assert 0.85 * h <= r["band_mean"] <= 1.1 * h, r
    assert not adapt.needs_remesh(new, cfg)
    rep = new.extras["remesh"]
    assert rep["rel_change_after"]["int_phi"] <= 1e-10
    assert rep["rel_change_after"]["int_zeta_c"] <= 1e-10


# ---------------------------------------------------------------- cost
@pytest.mark.mpi
def test_dofs_against_uniform_2d():
    """Adaptive vs uniform at the same h_membrane (default 2D config: h = 0.025,
    h_bulk = 0.25, band 0.3, ellipse 1 × 0.7 in [−2, 2]²).  Uniform: the same structured
    cells everywhere (exact count) and gmsh's uniform mesh.  Measured: adaptive 9514
    vertices, structured uniform 34225 (3.6×), gmsh uniform 29.9k (3.1×), gmsh band
    8414.  The band (area ≈ 3.3 of 16) caps any band mesh at ~4.8× here."""
    cfg = _cfg(h=0.025, **{"mesh.h_bulk": 0.25})
    msh, _, info = adapt.adapted_mesh_from_config(COMM, cfg)
    uni = adapt.uniform_dofs(cfg, remesher="refine")
    umsh, _, _ = box.build_box_mesh(COMM, 2, cfg.mesh.half_lengths, cfg.mesh.h_membrane, cfg.mesh.h_bulk,
                                    cfg.mesh.band_width, refine="uniform")
    n_gmsh = umsh.topology.index_map(0).size_global
    ratio, ratio_gmsh = uni["P1"] / info["vertices"], n_gmsh / info["vertices"]
    if COMM.rank == 0:
        print(f"2D: adaptive {info['vertices']} P1 dofs, structured uniform {uni['P1']} ({ratio:.2f}x), "
              f"gmsh uniform {n_gmsh} ({ratio_gmsh:.2f}x)")
    assert ratio >= 3.0 and ratio_gmsh >= 2.5, (ratio, ratio_gmsh)


def test_dofs_against_uniform_3d():
    """Small 3D: [−1.5, 1.5]³, h = 0.1, h_bulk = 0.4, band 0.2, ellipsoid 1 × 0.7 × 0.7.
    Measured: adaptive 25.0k vertices vs structured uniform 68.9k (2.75×); the band is
    thin here (2 cells each side), so the graded transition costs relatively more."""
    cfg = _cfg(dim=3, h=0.1)
    msh, _, info = adapt.adapted_mesh_from_config(COMM, cfg)
    uni = adapt.uniform_dofs(cfg, remesher="refine")
    ratio = uni["P1"] / info["vertices"]
    print(f"3D: adaptive {info['vertices']} P1 dofs, structured uniform {uni['P1']} ({ratio:.2f}x), "
          f"P2 velocity {uni['P2_vector']} uniform")
    assert ratio >= 2.5, ratio
    r = box.band_cell_size(msh, _distance(cfg.vesicle, 3), cfg.mesh.band_width)
    assert r["band_max"] <= 1.5 * cfg.mesh.h_membrane, r


# ---------------------------------------------------------------- policy
@pytest.mark.mpi
def test_policy_every_k_and_on_check():
    cfg = _cfg()
    msh, _, ft = adapt.adapted_mesh_from_config(COMM, cfg)
    st = initial_state(msh, ft, cfg)
    pol = adapt.RemeshPolicy(cfg, every=5)
    due = []
    for step in range(0, 12):
        st.step = step
        due.append(pol.due(st))
    assert [s for s, d in enumerate(due) if d] == [5, 10]
    pol = adapt.RemeshPolicy(cfg, every=None)
    st.step = 3
    assert not pol.due(st)
    moved = dataclasses.replace(cfg.vesicle, center=(0.5, 0.0))
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, moved, 2), cfg.interface.eps_phi))
    assert pol.due(st) and "coarser" in pol.reason
    assert not adapt.RemeshPolicy(cfg, every=None, check=False).due(st)


@pytest.mark.mpi
def test_monitor_threshold_tracks_shift():
    """The monitor fires once |φ| < 0.9 (|d| < 2.08 ε = 0.104) reaches cells coarser
    than 1.5 h.  The h-cells reach beyond the band (0.3) by the half-cell margins of
    the levels and Plaza's closure: the outermost h-cells lie 0.36–0.45 from the
    membrane (measured), so shifts ≤ 0.3 are quiet and shifts ≥ 0.4 fire."""
    cfg = _cfg()
    msh, _, ft = adapt.adapted_mesh_from_config(COMM, cfg)
    st = initial_state(msh, ft, cfg)
    fires = {}
    for s in (0.0, 0.1, 0.2, 0.3, 0.4, 0.6):
        moved = dataclasses.replace(cfg.vesicle, center=(s, 0.0))
        st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, moved, 2), cfg.interface.eps_phi))
        fires[s] = adapt.needs_remesh(st, cfg)
    assert fires == {0.0: False, 0.1: False, 0.2: False, 0.3: False, 0.4: True, 0.6: True}, fires


# ---------------------------------------------------------------- 1 rank vs 2 ranks
def _gathered(f):
    """(coords, values) of the owned dofs on all ranks, sorted by coordinates."""
    V = f.function_space
    n = V.dofmap.index_map.size_local
    bs = V.dofmap.index_map_bs
    X = np.vstack(V.mesh.comm.allgather(V.tabulate_dof_coordinates()[:n]))
    v = np.vstack(V.mesh.comm.allgather(f.x.array[: n * bs].reshape(n, bs)))
    o = np.lexsort(np.round(X, 10).T[::-1])
    return X[o], v[o]


@pytest.mark.mpi
@pytest.mark.parametrize("remesher", adapt.REMESHERS)
def test_remesh_same_on_any_number_of_ranks(remesher):
    """remesh of a moved vesicle on COMM_WORLD and on COMM_SELF: the same mesh, the same
    conserved quantities (1e-12 relative) and the same φ, c at the same coordinates.
    Under mpirun -n 2 this compares 2 ranks with 1 (gmsh: the gathered membrane points
    are the same set, so rank 0 meshes the same model)."""
    cfg = _cfg(**{"mesh.remesher": f"'{remesher}'"})
    moved = dataclasses.replace(cfg.vesicle, center=(0.25, -0.15), angle_deg=30.0)
    res = {}
    for name, comm in (("self", MPI.COMM_SELF), ("world", COMM)):
        msh, _, ft = box.mesh_from_config(comm, cfg)
        st = initial_state(msh, ft, cfg)
        st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, moved, 2), cfg.interface.eps_phi))
        new = adapt.remesh(st, cfg)
        res[name] = (new.extras, _gathered(new.phi), _gathered(new.c))
    (es, *fs), (ew, *fw) = res["self"], res["world"]
    assert es["remesh"]["dofs_after"] == ew["remesh"]["dofs_after"]
    for stage in ("before", "interpolated", "after"):
        for k, v in es["transfer"][stage].items():
            assert abs(v - ew["transfer"][stage][k]) <= 1e-12 * abs(v), (stage, k)
    for (Xs, vs), (Xw, vw) in zip(fs, fw):
        assert Xs.shape == Xw.shape and np.abs(Xs - Xw).max() <= 1e-12
        assert np.abs(vs - vw).max() <= 1e-12


# ---------------------------------------------------------------- the gmsh remesher
def _moved_state(cfg, center, angle_deg=0.0, comm=COMM):
    """Initial State on the gmsh band mesh, then φ of the vesicle moved to ``center``."""
    msh, _, ft = box.mesh_from_config(comm, cfg)
    st = initial_state(msh, ft, cfg)
    moved = dataclasses.replace(cfg.vesicle, center=center, angle_deg=angle_deg)
    dim = cfg.mesh.dim
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, moved, dim), cfg.interface.eps_phi))
    return st, moved


def _check_wall_tags(msh, ft, L):
    """Every exterior facet is tagged, every tag lies on its face, every face has tags.
    (gmshio also tags a few ghost-side boundary facets that exterior_facet_indices of
    0.5.2 leaves out under MPI, as on the initial mesh: so ⊆, not =.)"""
    tdim = msh.topology.dim
    ext = dmesh.exterior_facet_indices(msh.topology)
    assert np.isin(ext, ft.indices).all()
    mid = dmesh.compute_midpoints(msh, tdim - 1, ft.indices)
    for name, tag in list(box.WALL_TAGS.items())[: 2 * tdim]:
        axis, sign = "xyz".index(name[0]), (1 if name[1] == "+" else -1)
        sel = ft.values == tag
        assert np.allclose(mid[sel, axis], sign * L[axis], atol=1e-12), name
        assert COMM.allreduce(int(sel.sum()), op=MPI.SUM) > 0, name


@pytest.mark.mpi
def test_gmsh_remesh_follows_moved_vesicle():
    """The default remesher (gmsh): after moving the vesicle the monitor fires; on the
    new mesh every cell with a vertex where |φ| < 0.9 has mean edge ≤ 1.5 h (the monitor
    is quiet; measured max 1.20 h), the band around the moved membrane is at h, the
    walls carry WALL_TAGS, and ∫φ, ∫ζ_φ c are restored to 1e-10."""
    cfg = _cfg()
    assert cfg.mesh.remesher == "gmsh"
    st, moved = _moved_state(cfg, (0.25, -0.15), 30.0)
    mon = adapt.BandMonitor(cfg)
    assert mon.check(st)["fires"], mon.last
    new = adapt.remesh(st, cfg)
    rep = new.extras["remesh"]
    assert rep["mesh"]["remesher"] == "gmsh"
    r = mon.check(new)
    assert not r["fires"] and r["max_cell_size_over_h"] <= 1.5 and r["n_membrane_cells"] > 0, r
    h = cfg.mesh.h_membrane
    band = box.band_cell_size(new.mesh, _distance(moved, 2), cfg.mesh.band_width)
    assert band["band_max"] <= 1.5 * h and 0.9 * h <= band["band_mean"] <= 1.1 * h, band
    # graded: the cells far from the moved membrane are coarse
    assert band["out_max"] > 0.5 * cfg.mesh.h_bulk, band
    _check_wall_tags(new.mesh, new.facet_tags, cfg.mesh.half_lengths)
    assert rep["rel_change_interpolated"]["int_phi"] > 1e-12  # there was something to restore
    assert rep["rel_change_after"]["int_phi"] <= 1e-10
    assert rep["rel_change_after"]["int_zeta_c"] <= 1e-10


@pytest.mark.mpi
def test_gmsh_remesher_lighter_than_refine_2d():
    """Same config and membrane (default 2D: h 0.025, h_bulk 0.25, band 0.3): the gmsh
    remesh has fewer P1 and P2-vector DOFs than the refine remesh (measured 8.4k vs 9.5k
    vertices) and ≥ 3x fewer than the uniform estimate (measured 3.4x)."""
    cfg = _cfg(h=0.025, **{"mesh.h_bulk": 0.25})
    msh, _, ft = box.mesh_from_config(COMM, cfg)
    st = initial_state(msh, ft, cfg)
    dist = adapt.MembraneDistance(st.phi)
    counts = {}
    for r in adapt.REMESHERS:
        m, _, info = adapt.membrane_mesh(COMM, cfg, dist, r)
        assert info["remesher"] == r
        m.topology.create_entities(1)
        nv, ne = m.topology.index_map(0).size_global, m.topology.index_map(1).size_global
        counts[r] = (nv, 2 * (nv + ne))
    uni = adapt.uniform_dofs(cfg)
    assert counts["gmsh"][0] < counts["refine"][0] and counts["gmsh"][1] < counts["refine"][1], counts
    assert uni["P1"] >= 3.0 * counts["gmsh"][0], (uni, counts)


@pytest.mark.mpi
def test_gmsh_points_size_is_the_threshold_ramp():
    """meshes.box with membrane_points (k-d tree size callback) makes the same mesh density
    as the MathEval + Threshold band mesh of the same circle: vertex counts within 2%
    (measured 9779 vs 9776), band at h."""
    h, hb, band = 0.025, 0.25, 0.3
    cfg = config.from_dict({"mesh": {"dim": 2, "h_membrane": h}, "vesicle": {"shape": "circle"}})
    expr = geometry.gmsh_distance_expr(cfg.vesicle, 2)
    pts = adapt.surface_points(cfg.vesicle, 2, h / 2)
    assert np.allclose(np.linalg.norm(pts, axis=1), 1.0) and np.all(pts[:, 2] == 0)
    m1, _, _ = box.build_box_mesh(COMM, 2, (2.0, 2.0), h, hb, band, expr)
    m2, _, _ = box.build_box_mesh(COMM, 2, (2.0, 2.0), h, hb, band, membrane_points=pts)
    n1, n2 = m1.topology.index_map(0).size_global, m2.topology.index_map(0).size_global
    assert abs(n2 / n1 - 1) < 0.02, (n1, n2)
    r = box.band_cell_size(m2, lambda x: np.linalg.norm(x[:2], axis=0) - 1, band)
    assert r["band_max"] <= 1.5 * h and 0.9 * h <= r["band_mean"] <= 1.1 * h, r
    ramp = box.band_size(np.array([0.0, band, band + 2 * hb, 10.0]), h, hb, band, 2)
    assert np.allclose(ramp, [h, h, (h + hb) / 2, hb])
    with pytest.raises(box.MeshError, match="^distance_expr and membrane_points"):
        box.build_box_mesh(COMM, 2, (2.0, 2.0), h, hb, band, expr, membrane_points=pts)
    with pytest.raises(box.MeshError, match="^membrane_points must be"):
        box.build_box_mesh(COMM, 2, (2.0, 2.0), h, hb, band, membrane_points=pts[:, :2])


def _face_mismatch(msh, L, axis):
    """(#nodes on x_axis = −L, on +L, max distance from a translated node to the nearest
    node of the other face), gathered from all ranks."""
    x = msh.geometry.x
    faces = []
    for s in (-1.0, 1.0):
        f = np.concatenate(msh.comm.allgather(x[np.abs(x[:, axis] - s * L[axis]) < 1e-12]))
        faces.append(np.unique(f, axis=0))
    lo, hi = faces
    hi = hi.copy()
    hi[:, axis] -= 2 * L[axis]
    d = np.linalg.norm(hi[:, None, :] - lo[None, :, :], axis=2)
    return len(lo), len(faces[1]), max(d.min(axis=1).max(), d.min(axis=0).max())


@pytest.mark.mpi
def test_gmsh_remesh_periodic_faces_match():
    """physics.boundary = walls_periodic: the gmsh remesh keeps node-for-node matching x
    faces (setPeriodic), even with the membrane band reaching a periodic face (the size
    sees the membrane's periodic images)."""
    cfg = _cfg(**{"physics.boundary": "'walls_periodic'", "mesh.half_lengths": "[1.5, 1.5]"})
    st, _ = _moved_state(cfg, (0.35, 0.0))  # tip at x = 1.35: its band crosses x = 1.5
    new = adapt.remesh(st, cfg, project_velocity=False)
    assert new.extras["remesh"]["mesh"]["periodic"]
    L = cfg.mesh.half_lengths
    n_lo, n_hi, dist = _face_mismatch(new.mesh, L, 0)
    assert n_lo == n_hi > 4 and dist < 1e-12, (n_lo, n_hi, dist)
    # the face near the tip is refined: its nodes are ~h apart, not h_bulk
    assert n_lo > 2 * (2 * L[1] / cfg.mesh.h_bulk), n_lo
    assert not adapt.BandMonitor(cfg).check(new)["fires"]


@pytest.mark.mpi
def test_uniform_estimate_matches_gmsh_uniform_2d():
    """uniform_dofs (gmsh): the fit on small uniform cubes predicts the vertices and P2
    DOFs of the real uniform gmsh mesh of [−2, 2]² at h = 0.05 to 5% (measured −2.1%,
    on [−2, 2]³ at h = 0.1: −1.8% / −2.6%)."""
    cfg = _cfg()
    est = adapt.uniform_dofs(cfg)
    m = cfg.mesh
    umsh, _, _ = box.build_box_mesh(COMM, 2, m.half_lengths, m.h_membrane, m.h_bulk, m.band_width,
                                    refine="uniform")
    umsh.topology.create_entities(1)
    nv, ne = umsh.topology.index_map(0).size_global, umsh.topology.index_map(1).size_global
    assert abs(est["P1"] / nv - 1) < 0.05, (est["P1"], nv)
    assert abs(est["P2_vector"] / (2 * (nv + ne)) - 1) < 0.05, (est["P2_vector"], 2 * (nv + ne))
    assert est["fit"]["max_rel_residual"] < 0.03, est["fit"]


def test_gmsh_remesh_3d_tiny():
    """Tiny 3D gmsh remesh (sphere r = 0.8 moved by (0.3, 0, −0.2) in [−1.5, 1.5]³, h 0.15,
    ε 0.075, band 0.3, h_bulk 0.6): the monitor is quiet after it, conservation restored,
    fewer vertices than the refine remesher of the same membrane."""
    cfg = _cfg(dim=3, h=0.15, **{"interface.eps_phi": 0.075, "mesh.band_width": 0.3, "mesh.h_bulk": 0.6,
                                 "vesicle.shape": "'sphere'", "vesicle.radius": 0.8,
                                 "composition.init": "'uniform'"})
    st, moved = _moved_state(cfg, (0.3, 0.0, -0.2))
    assert adapt.needs_remesh(st, cfg)
    new = adapt.remesh(st, cfg)
    r = adapt.BandMonitor(cfg).check(new)
    assert not r["fires"] and r["n_membrane_cells"] > 0, r
    rep = new.extras["remesh"]
    assert rep["rel_change_after"]["int_phi"] <= 1e-10
    assert rep["rel_change_after"]["int_zeta_c"] <= 1e-10
    _check_wall_tags(new.mesh, new.facet_tags, cfg.mesh.half_lengths)
    _, _, info = adapt.adapted_mesh(COMM, cfg, adapt.MembraneDistance(st.phi))
    assert rep["mesh"]["vertices"] < info["vertices"], (rep["mesh"], info)


@pytest.mark.mpi
def test_membrane_points_and_monitor_with_degree_2():
    """mesh.degree = 2: MembraneDistance and BandMonitor read φ's vertex dofs (the first
    tdim + 1 of each P2 cell), so they see what they see for P1 on the same mesh (the
    vertex values are the same profile)."""
    out = {}
    for degree in (1, 2):
        cfg = _cfg(**{"mesh.degree": degree})
        st, _ = _moved_state(cfg, (0.5, 0.0))
        assert st.degree == degree
        out[degree] = (adapt.MembraneDistance(st.phi).points, adapt.BandMonitor(cfg).check(st))
    (p1, m1), (p2, m2) = out[1], out[2]
    assert p1.shape == p2.shape and np.allclose(p1, p2, atol=1e-9)
    assert m1 == m2 and m1["fires"], (m1, m2)


def test_profile_transfer_keeps_bending_energy_across_a_remesh():
    """Tank-treading shear run (configs/tank_treading_2d.toml, h = ε = 0.1, the coarsest
    level), 50 steps, then re-meshed (gmsh, around the current membrane) and 10 more
    steps, against 10 more steps on the old mesh. With φ transferred as ψ = atanh φ
    ("profile", the default) E_bend stays within 1.5% (measured after 200 + 10 steps:
    0.52%); with φ itself interpolated ("nodal") the grid-scale error of the tanh
    profile shows in ω: +14% (and +25% one step after the re-mesh)."""
    from pathlib import Path

    from femvesicle.diagnostics import Diagnostics
    from femvesicle.run import make_stepper
    from femvesicle.transfer import transfer_state

    tt = Path(__file__).resolve().parent.parent / "configs" / "tank_treading_2d.toml"
    cfg = config.load(tt)
    msh, _, ft = box.mesh_from_config(COMM, cfg)
    st = initial_state(msh, ft, cfg)
    steps = make_stepper(st, cfg)
    for _ in range(50):
        steps.advance(cfg.time.dt)
    dist = adapt.MembraneDistance(st.phi, quantum=adapt.SNAP_CELLS * cfg.mesh.h_membrane)
    m2, ft2, _ = adapt.membrane_mesh(COMM, cfg, dist)
    e = {}
    for mode in ("profile", "nodal"):
        new = transfer_state(st, m2, ft2, cfg, project_velocity=False, phi_transfer=mode)
        s2 = make_stepper(new, cfg)
        for _ in range(10):
            s2.advance(cfg.time.dt)
        e[mode] = Diagnostics(new, cfg).row(new)["E_bend"]
    for _ in range(10):
        steps.advance(cfg.time.dt)
    ref = Diagnostics(st, cfg).row(st)["E_bend"]
    rel = {k: v / ref - 1 for k, v in e.items()}
    print("E_bend after re-mesh + 10 steps, relative to the same mesh:", rel)
    assert abs(rel["profile"]) < 0.015, rel
    assert abs(rel["nodal"]) > 4 * abs(rel["profile"]), rel
