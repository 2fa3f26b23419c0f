"""meshes.box.estimate_size: the mesh size predicted from the configuration, before any mesh is built."""
import time

import pytest
from mpi4py import MPI

from femvesicle import config
from femvesicle.meshes.box import estimate_size, mesh_from_config

BAND_2D = ["mesh.h_membrane=0.1", "interface.eps_phi=0.1", "interface.eps_c=0.1", "mesh.h_bulk=0.4"]
BAND_3D = ["mesh.dim=3", "mesh.h_membrane=0.2", "interface.eps_phi=0.1", "interface.eps_c=0.1", "mesh.h_bulk=0.4",
           "mesh.band_width=0.2", "vesicle.axes=[0.8,0.6,0.6]", "mesh.half_lengths=[1.3,1.3,1.3]"]
# The issue's case: the 2D default h_membrane = 0.025 on a 3D sphere gave 5.9M cells (582 s, 7 GB to build).
# (3D now has its own default sizes, config.DEFAULT_H_*_3D: the issue's 2D sizes are given explicitly.)
ISSUE_3D = ["mesh.dim=3", "vesicle.shape='sphere'", "vesicle.axes=[1,1,1]", "mesh.h_membrane=0.025",
            "mesh.h_bulk=0.25"]


@pytest.mark.mpi
@pytest.mark.parametrize("overrides", [BAND_2D, BAND_3D], ids=["2D band", "3D coarse band"])
def test_estimate_matches_gmsh(overrides):
    cfg = config.load(overrides=overrides)
    est = estimate_size(cfg)
    msh, _, _ = mesh_from_config(MPI.COMM_WORLD, cfg)
    cells = msh.topology.index_map(msh.topology.dim).size_global
    verts = msh.topology.index_map(0).size_global
    assert est["cells"] == pytest.approx(cells, rel=0.35)
    assert est["vertices"] == pytest.approx(verts, rel=0.35)
    assert est["dofs_P1"] == est["vertices"] and est["dofs_V"] == est["dofs_P1"]  # mesh.degree = 1
    msh.topology.create_entities(1)
    assert est["edges"] == pytest.approx(msh.topology.index_map(1).size_global, rel=0.35)


def test_issue_case_predicted_quickly():
    cfg = config.load(overrides=ISSUE_3D)
    assert (cfg.mesh.h_membrane, cfg.mesh.h_bulk, cfg.mesh.band_width) == (0.025, 0.25, pytest.approx(0.3))
    t0 = time.perf_counter()
    est = estimate_size(cfg)
    assert time.perf_counter() - t0 < 1.0
    assert est["cells"] == pytest.approx(5.9e6, rel=0.2)
    assert est["mesh_build_seconds"] > 100 and est["mesh_build_bytes"] > 2e9  # it was 582 s and 7 GB
    assert est["memory_bytes"] > est["mesh_build_bytes"] / 10
    assert est["dofs_P2_vector"] == pytest.approx(3 * est["dofs_P2"], rel=1e-6)


def test_monotone_and_consistent():
    def cells(*extra, base=ISSUE_3D):
        return estimate_size(config.load(overrides=[*base, *extra]))["cells"]

    for base in (ISSUE_3D, []):  # 3D sphere, 2D ellipse (the default)
        hs = [0.1, 0.07, 0.05, 0.035, 0.025, 0.02]
        n = [cells(f"mesh.h_membrane={h}", base=base) for h in hs]
        assert all(a < b for a, b in zip(n, n[1:])), n
        nb = [cells(f"mesh.h_bulk={hb}", base=base) for hb in (0.5, 0.4, 0.3, 0.25, 0.1)]
        assert all(a < b for a, b in zip(nb, nb[1:])), nb
        nw = [cells(f"mesh.band_width={w}", base=base) for w in (0.1, 0.2, 0.3, 0.5)]
        assert all(a < b for a, b in zip(nw, nw[1:])), nw
        assert cells("mesh.refine='uniform'", "mesh.h_membrane=0.05", base=base) > cells("mesh.h_membrane=0.05", base=base)
    e1 = estimate_size(config.load(overrides=ISSUE_3D))
    e2 = estimate_size(config.load(overrides=[*ISSUE_3D, "mesh.degree=2"]))
    assert e1["cells"] == e2["cells"] and e2["dofs_V"] == e2["dofs_P2"] > e1["dofs_V"] == e1["dofs_P1"]
    assert e2["memory_bytes"] > e1["memory_bytes"]


def test_size_guard(monkeypatch):
    """Refuses above the available memory (MemAvailable, or $FEMVESICLE_MEMORY_AVAILABLE) with a
    message naming the size keys and the estimate; passes with force; quick."""
    from femvesicle.meshes.box import MEMORY_ENV, MeshTooLarge, _parse_bytes, available_memory, size_guard

    assert _parse_bytes("8G") == 8 * 2**30 and _parse_bytes("512M") == 512 * 2**20 and _parse_bytes("1000") == 1000
    monkeypatch.delenv(MEMORY_ENV, raising=False)
    avail, source = available_memory()
    assert avail > 1e8 and "MemAvailable" in source
    big = config.load(overrides=ISSUE_3D)
    t0 = time.perf_counter()
    with pytest.raises(MeshTooLarge) as e:
        size_guard(big, MPI.COMM_WORLD)
    assert time.perf_counter() - t0 < 1.0
    for k in ("mesh.dim = 3", "mesh.h_membrane = 0.025", "mesh.h_bulk = 0.25", "mesh.band_width = 0.3",
              "mesh.refine = 'band'", "cells", "P1 dofs", "GB", "MemAvailable", "--force"):
        assert k in str(e.value), str(e.value)
    assert size_guard(big, MPI.COMM_WORLD, force=True)["cells"] > 5e6
    small = config.load(overrides=BAND_2D)
    est = size_guard(small, MPI.COMM_WORLD)
    assert est["available_bytes"] == avail or est["available_bytes"] > 1e8
    monkeypatch.setenv(MEMORY_ENV, "1M")
    with pytest.raises(MeshTooLarge, match=r"\$FEMVESICLE_MEMORY_AVAILABLE"):
        size_guard(small, MPI.COMM_WORLD)


@pytest.mark.parametrize("vdeg", [1, 2])
def test_implicit_estimate_is_the_coupled_system(vdeg):
    """solver.coupling = "implicit": the memory is that of one factorization of the nine-field
    system, N = d·dofs_u + dofs_P1 + 7·dofs_V (forms.coupled.mixed_element). N matches the mixed
    space on the built mesh to the vertex count's tolerance, and the estimate exceeds the split
    scheme's (whose three- and two-field systems are factored apart): on shear_2d at
    h = 0.0125 the implicit run peaked at 3.8 GB (P1 u) and 5.6 GB (P2 u), the split
    estimate was 0.98 GB (docs/implicit.md, "Memory")."""
    from pathlib import Path

    from dolfinx import fem

    from femvesicle.forms.coupled import mixed_element

    shear = Path(__file__).resolve().parents[1] / "configs" / "shear_2d.toml"

    over = [*BAND_2D, "solver.coupling='implicit'", f"mesh.velocity_degree={vdeg}"]
    cfg = config.load(overrides=over)
    est = estimate_size(cfg)
    msh, _, _ = mesh_from_config(MPI.COMM_WORLD, cfg)
    W = fem.FunctionSpace(msh, mixed_element(msh, 1, vdeg))
    n = W.dofmap.index_map.size_global * W.dofmap.index_map_bs
    assert est["dofs_coupled"] == pytest.approx(n, rel=0.35)
    assert "implicit coupled step" in est["step"] and f"{est['dofs_coupled']} dofs" in est["step"]
    split = estimate_size(config.load(overrides=BAND_2D))
    assert split["cells"] == est["cells"] and "implicit" not in split["step"]
    fine = ["mesh.h_membrane=0.0125", "interface.eps_phi=0.05", "interface.eps_c=0.05"]
    e_imp = estimate_size(config.load(shear, overrides=[*fine, *over[4:]]))
    e_split = estimate_size(config.load(shear, overrides=[*fine, "solver.coupling='split'"]))
    assert e_imp["memory_bytes"] > 3 * e_split["memory_bytes"]
    e_p1 = estimate_size(config.load(shear, overrides=[*fine, "solver.coupling='implicit'",
                                                                          "mesh.velocity_degree=1"]))
    assert e_imp["memory_bytes"] >= e_p1["memory_bytes"]


def test_slender_vesicle_counts_the_gmsh_distance():
    """gmsh sizes the mesh by geometry.gmsh_distance, which reads short off the tips of a
    slender ellipse: the estimate follows it (it was 9% low on this mesh without the factor)."""
    cfg = config.load(overrides=["vesicle.axes=[1.0,0.3]"])
    est = estimate_size(cfg)
    msh, _, _ = mesh_from_config(MPI.COMM_WORLD, cfg)
    assert est["cells"] == pytest.approx(msh.topology.index_map(msh.topology.dim).size_global, rel=0.04)


def test_gmsh_distance_is_the_expression_gmsh_gets():
    import numpy as np

    from femvesicle import geometry
    for dim, over in ((2, ["vesicle.axes=[1.0,0.3]", "vesicle.angle_deg=25"]),
                      (3, ["mesh.dim=3", "vesicle.axes=[1.0,0.25,0.4]", "vesicle.center=[0.1,-0.2,0.05]"])):
        v = config.load(overrides=over).vesicle
        expr = geometry.gmsh_distance_expr(v, dim)
        py = expr.replace("^", "**").replace("Sqrt", "np.sqrt").replace("Abs", "np.abs").replace("Max", "np.maximum")
        X = np.random.default_rng(1).uniform(-1.5, 1.5, (3, 200))
        got = eval(py, {"np": np, "x": X[0], "y": X[1], "z": X[2]})
        assert np.allclose(geometry.gmsh_distance(X, v, dim), got, rtol=1e-12, atol=1e-14)
