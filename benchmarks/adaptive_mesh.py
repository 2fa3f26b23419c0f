"""Adaptive (femvesicle.adapt) against uniform meshes: DOFs and seconds to build and to
transfer a State, 2D and a small 3D case; and the paper ellipsoid in 3D (``--paper``).

    .venv/bin/python benchmarks/adaptive_mesh.py [--dim 2 3] [--no-uniform]
    .venv/bin/python benchmarks/adaptive_mesh.py --json serial.json
    mpirun -n 2 .venv/bin/python benchmarks/adaptive_mesh.py --compare serial.json   # speed-up
    .venv/bin/python benchmarks/adaptive_mesh.py --paper [--paper-h 0.05 0.035 0.025]
        [--paper-band 0.3 0.2 0.15] [--paper-remeshers gmsh refine] [--state-min-h 0.05]

Paper case (``--paper``, configs/sec32_d070_paper.toml: ellipsoid 1 × 0.7 × 0.7 in
[−2, 2]³, h_bulk 0.25, walls_periodic): for each membrane h and band width, the P1 and
P2-vector DOFs of the gmsh remesh and of the refine remesh around the membrane, the
uniform estimate at the same h (``adapt.uniform_dofs``: gmsh's uniform mesh fitted on
small cubes; also the refine remesher's exact structured count) and the ratios
uniform / remesh.  For h ≥ ``--state-min-h`` the membrane is the φ = 0 set of an
initial State (gmsh band mesh + ``initial_state``; the gmsh row is a full
``adapt.remesh``, without velocity projection); below it the State is too heavy here and
the membrane is the analytic surface (``adapt.surface_points`` at spacing h/2): mesh only.

Cases: 2D default config (ellipse 1 × 0.7 in [−2, 2]², h_membrane 0.025, h_bulk 0.25,
band 0.3); 3D sphere r = 0.8 in [−1.5, 1.5]³, h_membrane 0.1, h_bulk 0.4, band 0.2.
For each: gmsh uniform and gmsh band meshes (meshes.box), the adaptive mesh around the
initial membrane, and a remesh after moving the vesicle (new mesh + transfer of every
field + conservation restoration, by each of ``--remeshers``; u = shear + a bump, so the divergence-free
projection runs).  "transfer to uniform" moves the same State onto the gmsh uniform
mesh.  The speed-up compares with the timings of a separate serial run (``--json`` /
``--compare``): timing 1 rank inside an mpirun would either run the serial copies
concurrently or leave the other ranks busy-polling in a barrier.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np
from mpi4py import MPI

from femvesicle import adapt, config, geometry, transfer
from femvesicle.initial import initial_state, phi_profile
from femvesicle.meshes import box

CASES = {
    2: ["mesh.dim=2", "mesh.h_membrane=0.025", "mesh.h_bulk=0.25", "composition.a_ld=0.3"],
    3: ["mesh.dim=3", "mesh.half_lengths=[1.5,1.5,1.5]", "mesh.h_membrane=0.1", "mesh.h_bulk=0.4",
        "mesh.band_width=0.2", "vesicle.shape='sphere'", "vesicle.radius=0.8",
        "composition.init='uniform'", "composition.a_ld=0.3"],
}
SHIFT = {2: ((0.25, -0.15), 30.0), 3: ((0.2, 0.0, -0.15), 0.0)}


def say(comm, *a):
    if MPI.COMM_WORLD.rank == 0:
        print(*a, flush=True)


def dofs(msh):
    n = msh.topology.index_map(0).size_global
    return n


def timed(comm, fn):
    comm.barrier()
    t = time.perf_counter()
    out = fn()
    comm.barrier()
    return out, comm.allreduce(time.perf_counter() - t, op=MPI.MAX)


def velocity(x, dim):
    """Shear (γ = 1, walls y = ±L in 2D, z = ±L in 3D) plus a Gaussian bump (not
    divergence free), so the projection has work to do."""
    b = np.exp(-4 * (x[0] ** 2 + x[1] ** 2 + x[2] ** 2))
    if dim == 2:
        return np.vstack([x[1] + 0.3 * b, 0.2 * b])
    return np.vstack([x[2] + 0.3 * b, 0.2 * b, 0 * b])


def moved_state(comm, cfg, dim):
    msh, _, ft = box.mesh_from_config(comm, cfg)
    st = initial_state(msh, ft, cfg)
    c, ang = SHIFT[dim]
    mv = dataclasses.replace(cfg.vesicle, center=c, angle_deg=ang)
    st.phi.interpolate(lambda x: phi_profile(geometry.signed_distance(x, mv, dim), cfg.interface.eps_phi))
    st.u.interpolate(lambda x: velocity(x, dim))
    return st


def run(dim, comm, uniform=True, remeshers=("refine", "gmsh")):
    cfg = config.load(overrides=CASES[dim])
    m = cfg.mesh
    say(comm, f"\n== {dim}D on {comm.size} rank(s): h_membrane {m.h_membrane}, h_bulk {m.h_bulk}, "
              f"band {m.band_width}, box {m.half_lengths}")
    res = {}
    if uniform:
        (um, _, uft), t = timed(comm, lambda: box.build_box_mesh(
            comm, dim, m.half_lengths, m.h_membrane, m.h_bulk, m.band_width, refine="uniform"))
        res["uniform"] = (dofs(um), t)
        say(comm, f"gmsh uniform      : {dofs(um):8d} P1 dofs, built in {t:6.2f} s")
    (bm, _, _), t = timed(comm, lambda: box.mesh_from_config(comm, cfg))
    say(comm, f"gmsh band         : {dofs(bm):8d} P1 dofs, built in {t:6.2f} s")
    (am, _, info), t = timed(comm, lambda: adapt.adapted_mesh_from_config(comm, cfg))
    res["adaptive"] = (dofs(am), t)
    say(comm, f"adaptive (initial): {dofs(am):8d} P1 dofs, built in {t:6.2f} s ({info['levels']} levels)")
    su = adapt.uniform_dofs(cfg, remesher="refine")["P1"]
    say(comm, f"structured uniform: {su:8d} P1 dofs (same cells as the adaptive band, everywhere)")
    gu = adapt.uniform_dofs(cfg, remesher="gmsh")["P1"]
    say(comm, f"gmsh uniform (est): {gu:8d} P1 dofs (fitted on small uniform cubes; "
              f"gmsh band {gu / dofs(bm):.2f}x fewer)")
    if uniform:
        say(comm, f"ratio uniform/adaptive: gmsh {res['uniform'][0] / dofs(am):.2f}x, "
                  f"structured {su / dofs(am):.2f}x")
    st = moved_state(comm, cfg, dim)
    for r in remeshers:
        new, t = timed(comm, lambda: adapt.remesh(st, cfg, remesher=r))
        rep, tr = new.extras["remesh"], new.extras["transfer"]
        dv = tr.get("divergence", {})
        say(comm, f"remesh ({r:6s})   : {rep['dofs_before']['P1']} -> {rep['dofs_after']['P1']} P1 dofs, "
                  f"{rep['dofs_after']['u']} velocity dofs; total {t:.2f} s = mesh "
                  f"{rep['seconds_mesh']:.2f} + interpolate {tr['seconds_interpolate']:.2f} + velocity "
                  f"{tr['seconds_velocity']:.2f} ({dv.get('solver', '-')}, {dv.get('iterations', '-')} its) + rest")
        ri, ra = rep["rel_change_interpolated"], rep["rel_change_after"]
        say(comm, f"  rel. change by interpolation: int phi {ri['int_phi']:.2e}, int zeta c {ri['int_zeta_c']:.2e}, "
                  f"area {ri['area']:.2e}; after restoration: {ra['int_phi']:.1e}, {ra['int_zeta_c']:.1e}, "
                  f"area {ra['area']:.2e}")
        if dv:
            say(comm, f"  |div u|: weak {dv['before']['div_weak']:.2e} -> {dv['after']['div_weak']:.2e}, "
                      f"L2 old {dv['old']['div_L2']:.3e}, transferred {dv['before']['div_L2']:.3e}, "
                      f"projected {dv['after']['div_L2']:.3e}")
        key = "remesh" if r == "refine" else f"remesh_{r}"  # "remesh": the refine timings, as before
        res[key] = t
        res[key + "_parts"] = {"mesh": rep["seconds_mesh"], "interpolate": tr["seconds_interpolate"],
                               "velocity": tr["seconds_velocity"]}
    if uniform:
        _, t = timed(comm, lambda: transfer.transfer_state(st, um, uft, cfg, project_velocity=False))
        aft = adapt.wall_facet_tags(am, m.half_lengths)
        _, ta = timed(comm, lambda: transfer.transfer_state(st, am, aft, cfg, project_velocity=False))
        say(comm, f"transfer (no velocity projection): to uniform {t:.2f} s, to adaptive {ta:.2f} s")
        res["transfer_uniform"], res["transfer_adaptive"] = t, ta
    return res


PAPER = "configs/sec32_d070_paper.toml"


def mesh_dofs(msh):
    """(P1, P2-vector) DOFs of a simplex mesh: vertices, dim × (vertices + edges)."""
    msh.topology.create_entities(1)
    nv, ne = msh.topology.index_map(0).size_global, msh.topology.index_map(1).size_global
    return nv, msh.topology.dim * (nv + ne)


def paper(comm, hs, bands, remeshers, state_min_h):
    """The paper ellipsoid table (module docstring); returns its rows."""
    import pathlib

    path = pathlib.Path(__file__).parents[1] / PAPER
    rows = []
    eps = config.load(path).interface.eps_phi
    say(comm, f"\n== paper ellipsoid ({PAPER}), {comm.size} rank(s); the profile's |phi| < 0.99 "
              f"needs |d| < sqrt2 eps atanh(0.99) = {np.sqrt(2) * eps * np.arctanh(0.99):.3f}")
    say(comm, f"{'h':>6} {'band':>5} {'membrane':>9} {'remesher':>8} {'P1':>9} {'P2 vec':>10} "
              f"{'mesh s':>7} {'unif P1':>9} {'unif P2':>10} {'P1 x':>6} {'P2 x':>6} {'struct x':>8}")
    for h in hs:
        cfg0 = config.load(path, [f"mesh.h_membrane={h}"])
        st = None
        if h >= state_min_h:
            (msh, _, ft), t_init = timed(comm, lambda: box.mesh_from_config(comm, cfg0))
            st = initial_state(msh, ft, cfg0)
            dist, source = adapt.MembraneDistance(st.phi), "phi=0"
            say(comm, f"  h {h}: initial State on the gmsh band mesh, {mesh_dofs(msh)[0]} P1 dofs, "
                      f"mesh {t_init:.1f} s; {len(dist.points)} membrane points")
        else:
            dist, source = adapt.PointsDistance(adapt.surface_points(cfg0.vesicle, 3, h / 2)), "analytic"
        for band in bands:
            cfg = cfg0.replace(mesh={"band_width": band})
            uni = adapt.uniform_dofs(cfg, "gmsh")
            struct = adapt.uniform_dofs(cfg, "refine")
            for r in remeshers:
                if r == "gmsh" and st is not None:
                    new, t = timed(comm, lambda: adapt.remesh(st, cfg, project_velocity=False, remesher=r))
                    msh, t = new.mesh, new.extras["remesh"]["seconds_mesh"]
                    ra = new.extras["remesh"]["rel_change_after"]
                    mon = adapt.BandMonitor(cfg).check(new)
                    extra = (f"restored: int phi {ra['int_phi']:.1e}, int zeta c {ra['int_zeta_c']:.1e}; "
                             f"monitor {'fires' if mon['fires'] else 'quiet'} (|phi| < 0.9 cells: largest "
                             f"mean edge {mon['max_cell_size_over_h']:.2f} h)")
                else:
                    (msh, _, _), t = timed(comm, lambda: adapt.membrane_mesh(comm, cfg, dist, r))
                    extra = ""
                p1, p2 = mesh_dofs(msh)
                row = {"h": h, "band": band, "membrane": source, "remesher": r, "P1": p1, "P2_vector": p2,
                       "seconds_mesh": t, "uniform_P1": uni["P1"], "uniform_P2_vector": uni["P2_vector"],
                       "ratio_P1": uni["P1"] / p1, "ratio_P2": uni["P2_vector"] / p2,
                       "structured_P1": struct["P1"], "ratio_structured_P1": struct["P1"] / p1}
                rows.append(row)
                say(comm, f"{h:6.3f} {band:5.2f} {source:>9} {r:>8} {p1:9d} {p2:10d} {t:7.1f} "
                          f"{uni['P1']:9d} {uni['P2_vector']:10d} {row['ratio_P1']:6.2f} "
                          f"{row['ratio_P2']:6.2f} {row['ratio_structured_P1']:8.2f} {extra}")
                del msh
            for r in rows[-len(remeshers):]:
                if r["remesher"] == "gmsh":
                    say(comm, f"  >= 10x fewer DOFs than uniform (gmsh, h {h}, band {band}): "
                              f"P1 {'yes' if r['ratio_P1'] >= 10 else 'no'}, "
                              f"P2 {'yes' if r['ratio_P2'] >= 10 else 'no'}")
        del st
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--no-uniform", action="store_true", help="skip the gmsh uniform meshes")
    ap.add_argument("--json", help="write the timings here (rank 0)")
    ap.add_argument("--compare", help="timings of a 1-rank run (--json) to print speed-ups against")
    ap.add_argument("--remeshers", nargs="+", default=["refine", "gmsh"], choices=adapt.REMESHERS,
                    help="remeshers timed on the moved vesicle (2D/3D cases)")
    ap.add_argument("--paper", action="store_true", help="only the paper ellipsoid table (module docstring)")
    ap.add_argument("--paper-h", type=float, nargs="+", default=[0.05, 0.035, 0.025])
    ap.add_argument("--paper-band", type=float, nargs="+", default=[0.3])
    ap.add_argument("--paper-remeshers", nargs="+", default=list(adapt.REMESHERS), choices=adapt.REMESHERS)
    ap.add_argument("--state-min-h", type=float, default=0.05,
                    help="build an initial State (phi = 0 membrane) for h >= this; below: analytic surface")
    a = ap.parse_args()
    world = MPI.COMM_WORLD
    out = {"ranks": world.size}
    if a.paper:
        out["paper"] = paper(world, a.paper_h, a.paper_band, a.paper_remeshers, a.state_min_h)
        if a.json and world.rank == 0:
            with open(a.json, "w") as fh:
                json.dump(out, fh, indent=1)
        return
    ref = None
    if a.compare:
        with open(a.compare) as fh:
            ref = json.load(fh)
    for dim in a.dim:
        res = run(dim, world, uniform=not a.no_uniform, remeshers=a.remeshers)
        out[str(dim)] = res
        if ref is not None and str(dim) in ref:
            r = ref[str(dim)]
            say(world, f"speed-up {world.size} ranks vs {ref['ranks']}: adaptive build "
                       f"{r['adaptive'][1] / res['adaptive'][1]:.2f}x")
            for key in ("remesh", "remesh_gmsh"):
                if key in r and key in res:
                    parts = ", ".join(f"{k} {r[key + '_parts'][k] / v:.2f}x" for k, v in res[key + "_parts"].items())
                    say(world, f"  {key}: {r[key] / res[key]:.2f}x ({parts})")
    if a.json and world.rank == 0:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
