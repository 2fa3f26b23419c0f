"""Box meshes refined in a band around the membrane (femvesicle.meshes.box).

Tolerances: gmsh sizes are targets.  2D Frontal-Delaunay edges in the band measured
0.77-1.40 h (median 1.00), so the band max is checked against 1.5 h.  3D Delaunay
edges spread wider: after the GMSH_3D_EDGE_RATIO correction the median is h, 99% are
<= 1.45 h and the longest ~1.7 h, so 3D uses 1.8 h for the max.
"""
import functools
import math
import re
import time

import gmsh
import numpy as np
import pytest
import ufl
from dolfinx import fem, mesh as dmesh
from mpi4py import MPI

from femvesicle import config, geometry
from femvesicle.meshes import box

COMM = MPI.COMM_WORLD


def circle_expr(dim):
    """gmsh |distance| to the unit circle (2D) or sphere (3D) at the origin."""
    v = config.from_dict({"mesh": {"dim": dim}, "vesicle": {"shape": "circle" if dim == 2 else "sphere"}})
    return geometry.gmsh_distance_expr(v.vesicle, dim)


def unit_distance(x):
    return np.linalg.norm(x, axis=0) - 1.0


def n_cells(msh):
    return msh.topology.index_map(msh.topology.dim).size_global


def measure(msh, integrand_measure):
    value = fem.assemble_scalar(fem.form(fem.Constant(msh, 1.0) * integrand_measure))
    return msh.comm.allreduce(value, op=MPI.SUM)


def cells_near(msh, point, radius):
    """Global mean edge length of the cells whose midpoint is within radius of point."""
    v = box._owned_cell_vertices(msh)
    tdim = msh.topology.dim
    i, j = np.triu_indices(tdim + 1, 1)
    edges = np.linalg.norm(v[:, i] - v[:, j], axis=2)
    near = np.linalg.norm(v.mean(axis=1) - np.asarray(point), axis=1) < radius
    total, n = msh.comm.allreduce(np.array([edges[near].sum(), near.sum() * edges.shape[1]]), op=MPI.SUM)
    return total / n


# ---------------------------------------------------------------- band refinement
@pytest.mark.mpi
def test_circle_band_2d():
    h, hb, band = 0.025, 0.25, 0.3
    msh, _, _ = box.build_box_mesh(COMM, 2, (2.0, 2.0), h, hb, band, circle_expr(2))
    r = box.band_cell_size(msh, unit_distance, band)
    assert r["band_max"] <= 1.5 * h, r
    assert 0.9 * h <= r["band_mean"] <= 1.1 * h, r
    # far field (beyond the size ramp) is at h_bulk
    far = box.band_cell_size(msh, unit_distance, band + box.TRANSITION_CELLS * hb)
    assert far["n_out"] > 0 and far["out_mean"] >= 0.7 * hb, far
    # A uniform mesh at h has the band's cell density everywhere.  The band covers
    # 3.77 of the 16 box area, so no band mesh can be more than 16/3.77 = 4.2x smaller
    # (the 10x of the issue is out of reach at these sizes); measured 3.1x, checked >= 2.5.
    band_area = math.pi * ((1 + band) ** 2 - (1 - band) ** 2)
    n_uniform = r["n_band"] * 16.0 / band_area
    assert n_uniform / r["n_all"] >= 2.5, (n_uniform, r["n_all"])


def test_sphere_band_3d():
    h, hb, band = 0.12, 0.3, 0.2
    t0 = time.perf_counter()
    msh, _, _ = box.build_box_mesh(COMM, 3, (1.5,) * 3, h, hb, band, circle_expr(3))
    elapsed = time.perf_counter() - t0
    r = box.band_cell_size(msh, unit_distance, band)
    print(f"3D sphere band: {r['n_all']} tets in {elapsed:.2f} s, band max {r['band_max'] / h:.2f} h, "
          f"mean {r['band_mean'] / h:.2f} h")
    assert r["band_max"] <= 1.8 * h, r
    assert 0.9 * h <= r["band_mean"] <= 1.15 * h, r
    assert r["out_mean"] >= 1.2 * r["band_mean"] and r["all_max"] >= 0.8 * hb, r
    # The band is 5.1 of the 27 box volume (bound 5.3x); in this small box the size ramp
    # fills most of the rest: measured 1.9x, checked >= 1.5.
    band_vol = 4 / 3 * math.pi * ((1 + band) ** 3 - (1 - band) ** 3)
    n_uniform = r["n_band"] * 27.0 / band_vol
    assert n_uniform / r["n_all"] >= 1.5, (n_uniform, r["n_all"])


@pytest.mark.mpi
def test_rotated_ellipse_band_follows_rotation(caplog):
    h, band = 0.02, 0.08
    cfg = config.from_dict({"mesh": {"dim": 2, "h_membrane": h, "h_bulk": 0.25, "band_width": band},
                            "vesicle": {"shape": "ellipse", "axes": [1.0, 0.5], "angle_deg": 30.0}})
    with caplog.at_level("INFO", logger="femvesicle"):
        msh, _, _ = box.mesh_from_config(COMM, cfg)
    if COMM.rank == 0:
        assert "cells" in caplog.text and "vertices" in caplog.text
    rotated = functools.partial(geometry.signed_distance, vesicle=cfg.vesicle, dim=2)
    unrotated = functools.partial(geometry.signed_distance, vesicle=cfg.replace(vesicle={"angle_deg": 0.0}).vesicle, dim=2)
    assert box.band_cell_size(msh, rotated, band)["band_max"] <= 1.5 * h
    assert box.band_cell_size(msh, unrotated, band)["band_max"] >= 3 * h
    tip = (math.cos(math.pi / 6), math.sin(math.pi / 6))
    assert cells_near(msh, tip, 0.05) <= 1.2 * h
    # the un-rotated tips (+-1, 0) are 0.2 from the rotated membrane: in the ramp
    for x in (1.0, -1.0):
        assert cells_near(msh, (x, 0.0), 0.05) >= 1.8 * h


@pytest.mark.mpi
def test_uniform_2d():
    h = 0.1
    msh, _, _ = box.build_box_mesh(COMM, 2, (1.0, 1.0), h, h, 0.1, refine="uniform")
    r = box.band_cell_size(msh, unit_distance, 0.1)
    assert 0.95 * h <= r["all_mean"] <= 1.05 * h and r["all_max"] <= 1.5 * h, r


# ---------------------------------------------------------------- tags and volume
@pytest.mark.mpi
@pytest.mark.parametrize("dim, L, h", [(2, (1.0, 0.5), 0.1), (3, (1.0, 0.75, 0.5), 0.25)])
def test_wall_facet_tags(dim, L, h):
    msh, cell_tags, ft = box.build_box_mesh(COMM, dim, L, h, h, 0.1, refine="uniform")
    fdim = dim - 1
    assert np.all(cell_tags.values == box.DOMAIN_TAG)
    assert math.isclose(measure(msh, ufl.dx(domain=msh)), math.prod(2 * v for v in L), rel_tol=1e-12)
    ds = ufl.Measure("ds", domain=msh, subdomain_data=ft)
    for name, tag in list(box.WALL_TAGS.items())[: 2 * dim]:
        axis, sign = "xyz".index(name[0]), 1.0 if name[1] == "+" else -1.0
        facets = ft.indices[ft.values == tag]
        mid = dmesh.compute_midpoints(msh, fdim, facets)
        assert np.allclose(mid[:, axis], sign * L[axis], atol=1e-12), name
        assert COMM.allreduce(len(facets), op=MPI.SUM) > 0, name
        face = math.prod(2 * v for k, v in enumerate(L) if k != axis)
        assert math.isclose(measure(msh, ds(tag)), face, rel_tol=1e-12), name
    # every boundary facet carries a wall tag
    n_owned = msh.topology.index_map(fdim).size_local
    ext = dmesh.exterior_facet_indices(msh.topology)
    tagged = ft.indices[np.isin(ft.values, list(box.WALL_TAGS.values()))]
    assert COMM.allreduce(np.sum(ext < n_owned), op=MPI.SUM) == COMM.allreduce(np.sum(tagged < n_owned), op=MPI.SUM)


@pytest.mark.mpi
def test_parallel_matches_serial():
    args = (2, (2.0, 2.0), 0.05, 0.25, 0.2, circle_expr(2))
    serial = n_cells(box.build_box_mesh(MPI.COMM_SELF, *args)[0])
    assert len(set(COMM.allgather(serial))) == 1  # gmsh is deterministic
    msh, _, _ = box.build_box_mesh(COMM, *args, rank=COMM.size - 1)  # also: gmsh on the last rank
    assert n_cells(msh) == serial
    assert math.isclose(measure(msh, ufl.dx(domain=msh)), 16.0, rel_tol=1e-12)


@pytest.mark.mpi
def test_partition_repeats():
    """The same mesh built twice is partitioned the same way (femvesicle sets
    SCOTCH_PTHREAD_NUMBER = 1: with SCOTCH's threads 6 builds on 2 ranks gave 4 partitions),
    so the dof numbering on K ranks repeats itself."""
    import os

    assert os.environ.get("SCOTCH_PTHREAD_NUMBER") == "1"
    args = (2, (2.0, 2.0), 0.1, 0.25, 0.2, circle_expr(2))
    keys = []
    for _ in range(3):
        msh = box.build_box_mesh(COMM, *args)[0]
        keys.append((msh.topology.index_map(2).size_local,
                     np.asarray(msh.topology.original_cell_index).copy(),
                     msh.geometry.x[: msh.geometry.index_map().size_local].copy()))
    for n, cells, x in keys[1:]:
        assert n == keys[0][0]
        assert np.array_equal(cells, keys[0][1])
        assert np.array_equal(x, keys[0][2])


# ---------------------------------------------------------------- errors
GOOD = dict(dim=2, half_lengths=(1.0, 1.0), h_membrane=0.1, h_bulk=0.2, band_width=0.1,
            distance_expr="Abs(Sqrt(x^2+y^2)-0.5)", refine="band")


@pytest.mark.mpi
@pytest.mark.parametrize("bad, name", [
    (dict(dim=4), "dim"),
    (dict(half_lengths=(1.0, 1.0, 1.0)), "half_lengths"),
    (dict(half_lengths=(1.0, -1.0)), "half_lengths[1]"),
    (dict(half_lengths="1 1"), "half_lengths"),
    (dict(h_membrane=0.0), "h_membrane"),
    (dict(h_membrane="fine"), "h_membrane"),
    (dict(h_bulk=0.05), "h_bulk"),
    (dict(band_width=0.0), "band_width"),
    (dict(refine="adaptive"), "refine"),
    (dict(distance_expr=None), "distance_expr"),
    (dict(rank=2**20), "rank"),
])
def test_bad_input_names_parameter(bad, name):
    with pytest.raises(box.MeshError, match="^" + re.escape(name)):
        box.build_box_mesh(COMM, **{**GOOD, **bad})


@pytest.mark.mpi
@pytest.mark.parametrize("rank", [0, COMM.size - 1])
def test_gmsh_failure_raises_on_all_ranks(rank):
    # gmsh 4.8 would abort the process on this string with its default AbortOnError
    with pytest.raises(box.MeshError, match="invalid matheval expression") as err:
        box.build_box_mesh(COMM, **{**GOOD, "distance_expr": "Abs(Sqrt(x^2+y^2)-0.5", "rank": rank})
    assert len(set(COMM.allgather(str(err.value)))) == 1
    assert not box._gmsh_running()  # finalized after the error
    assert n_cells(box.build_box_mesh(COMM, **GOOD)[0]) > 0  # and usable again


def test_caller_gmsh_session_is_left_running():
    gmsh.initialize()
    try:
        gmsh.model.add("caller")
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("Mesh.MeshSizeFromPoints", 1)
        box.build_box_mesh(MPI.COMM_SELF, **GOOD)
        assert box._gmsh_running()
        assert gmsh.model.getCurrent() == "caller" and gmsh.model.list() == ["", "caller"]
        assert gmsh.option.getNumber("Mesh.MeshSizeFromPoints") == 1
    finally:
        gmsh.finalize()


# ---------------------------------------------------------------- periodic faces
def face_nodes(msh, axis, value):
    """Unique geometry nodes on the face x_axis = value, gathered from all ranks."""
    x = msh.geometry.x[:, : msh.geometry.dim]
    x = np.concatenate(msh.comm.allgather(x[np.abs(x[:, axis] - value) < 1e-12]))
    return np.unique(x, axis=0)


def periodic_node_mismatch(msh, L, axis):
    """(#nodes on x_axis = −L, #nodes on +L, max distance from a translated + node to the
    nearest − node and back): 0 when the faces match node for node."""
    lo, hi = face_nodes(msh, axis, -L[axis]), face_nodes(msh, axis, L[axis])
    shifted = hi.copy()
    shifted[:, axis] -= 2 * L[axis]
    d = np.linalg.norm(shifted[:, None, :] - lo[None, :, :], axis=2)
    return len(lo), len(hi), max(d.min(axis=1).max(), d.min(axis=0).max())


@pytest.mark.mpi
@pytest.mark.parametrize("dim, L, h, hb, refine", [
    (2, (1.0, 0.5), 0.1, 0.1, "uniform"),
    (2, (2.0, 1.5), 0.05, 0.25, "band"),
    (3, (1.0, 0.75, 0.5), 0.25, 0.25, "uniform"),
    (3, (1.2, 1.3, 1.2), 0.15, 0.4, "band"),
])
def test_periodic_faces_match(dim, L, h, hb, refine):
    """periodic=True: every node on an x+ (and y+ in 3D) face is the translate by 2L of a node
    on the opposite face, to 1e-12 (measured 0.0 in 3D, 6e-17 in 2D), on 1 and 2 ranks; the
    walls and the tags are as without it."""
    expr = circle_expr(dim) if refine == "band" else None
    msh, _, ft = box.build_box_mesh(COMM, dim, L, h, hb, 0.2, expr, refine=refine, periodic=True)
    for axis in box.periodic_axes(dim):
        n_lo, n_hi, dist = periodic_node_mismatch(msh, L, axis)
        assert n_lo == n_hi > 4 and dist < 1e-12, ("xyz"[axis], n_lo, n_hi, dist)
    ds = ufl.Measure("ds", domain=msh, subdomain_data=ft)
    for name, tag in list(box.WALL_TAGS.items())[: 2 * dim]:
        axis = "xyz".index(name[0])
        face = math.prod(2 * v for k, v in enumerate(L) if k != axis)
        assert math.isclose(measure(msh, ds(tag)), face, rel_tol=1e-12), name


@pytest.mark.mpi
def test_non_periodic_3d_faces_do_not_match():
    """Why periodic=True exists: without it gmsh meshes the 3D faces independently (on this
    box the y faces differ by 0.045 = 0.18 h), which dolfinx_mpc can only interpolate."""
    L = (1.0, 0.75, 0.5)
    msh, _, _ = box.build_box_mesh(COMM, 3, L, 0.25, 0.25, 0.1, refine="uniform")
    assert periodic_node_mismatch(msh, L, 1)[2] > 1e-3


@pytest.mark.mpi
@pytest.mark.parametrize("boundary", ["walls_periodic", "box_shear"])
def test_mesh_from_config_periodic(boundary):
    """mesh_from_config makes the faces periodic exactly for physics.boundary = "walls_periodic"
    (box_shear keeps the mesh it had, bit for bit: the same gmsh calls)."""
    cfg = config.from_dict({"mesh": {"dim": 3, "half_lengths": [1.0, 1.0, 1.0], "h_membrane": 0.2,
                                     "h_bulk": 0.3, "band_width": 0.2},
                            "vesicle": {"shape": "sphere", "radius": 0.4},
                            "interface": {"eps_phi": 0.1, "eps_c": 0.1},
                            "physics": {"boundary": boundary}})
    msh, _, _ = box.mesh_from_config(COMM, cfg)
    L = cfg.mesh.half_lengths
    dists = [periodic_node_mismatch(msh, L, ax)[2] for ax in (0, 1)]
    if boundary == "walls_periodic":
        assert max(dists) < 1e-12, dists
    else:
        ref, _, _ = box.build_box_mesh(COMM, 3, L, 0.2, 0.3, 0.2,
                                       geometry.gmsh_distance_expr(cfg.vesicle, 3))
        assert n_cells(msh) == n_cells(ref)


def test_periodic_must_be_bool():
    with pytest.raises(box.MeshError, match="^periodic"):
        box.build_box_mesh(COMM, **{**GOOD, "periodic": "yes"})
