"""Adaptive (femvesicle.adapt) against uniform meshes: DOFs and seconds to build and to
transfer a State, 2D and a small 3D case.

    .venv/bin/python benchmarks/adaptive_mesh.py [--dim 2 3] [--no-uniform]
    .venv/bin/python benchmarks/adaptive_mesh.py --json serial.json
    mpirun -n 2 .venv/bin/python benchmarks/adaptive_mesh.py --compare serial.json   # speed-up

Cases: 2D default config (ellipse 1 × 0.7 in [−2, 2]², h_membrane 0.025, h_bulk 0.25,
band 0.3); 3D sphere r = 0.8 in [−1.5, 1.5]³, h_membrane 0.1, h_bulk 0.4, band 0.2.
For each: gmsh uniform and gmsh band meshes (meshes.box), the adaptive mesh around the
initial membrane, and a remesh after moving the vesicle (new mesh + transfer of every
field + conservation restoration; u = shear + a bump, so the divergence-free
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


def run(dim, comm, uniform=True):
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
    su = adapt.uniform_dofs(cfg)["P1"]
    say(comm, f"structured uniform: {su:8d} P1 dofs (same cells as the adaptive band, everywhere)")
    if uniform:
        say(comm, f"ratio uniform/adaptive: gmsh {res['uniform'][0] / dofs(am):.2f}x, "
                  f"structured {su / dofs(am):.2f}x")
    st = moved_state(comm, cfg, dim)
    new, t = timed(comm, lambda: adapt.remesh(st, cfg))
    rep, tr = new.extras["remesh"], new.extras["transfer"]
    dv = tr.get("divergence", {})
    say(comm, f"remesh            : {rep['dofs_before']['P1']} -> {rep['dofs_after']['P1']} P1 dofs, "
              f"{rep['dofs_after']['P2_vector']} P2 velocity dofs; total {t:.2f} s = mesh "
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
    res["remesh"] = t
    res["remesh_parts"] = {"mesh": rep["seconds_mesh"], "interpolate": tr["seconds_interpolate"],
                           "velocity": tr["seconds_velocity"]}
    if uniform:
        _, t = timed(comm, lambda: transfer.transfer_state(st, um, uft, cfg, project_velocity=False))
        aft = adapt.wall_facet_tags(am, m.half_lengths)
        _, ta = timed(comm, lambda: transfer.transfer_state(st, am, aft, cfg, project_velocity=False))
        say(comm, f"transfer (no velocity projection): to uniform {t:.2f} s, to adaptive {ta:.2f} s")
        res["transfer_uniform"], res["transfer_adaptive"] = t, ta
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dim", type=int, nargs="+", default=[2, 3])
    ap.add_argument("--no-uniform", action="store_true", help="skip the gmsh uniform meshes")
    ap.add_argument("--json", help="write the timings here (rank 0)")
    ap.add_argument("--compare", help="timings of a 1-rank run (--json) to print speed-ups against")
    a = ap.parse_args()
    world = MPI.COMM_WORLD
    out = {"ranks": world.size}
    ref = None
    if a.compare:
        with open(a.compare) as fh:
            ref = json.load(fh)
    for dim in a.dim:
        res = run(dim, world, uniform=not a.no_uniform)
        out[str(dim)] = res
        if ref is not None and str(dim) in ref:
            r = ref[str(dim)]
            parts = ", ".join(f"{k} {r['remesh_parts'][k] / v:.2f}x" for k, v in res["remesh_parts"].items())
            say(world, f"speed-up {world.size} ranks vs {ref['ranks']}: adaptive build "
                       f"{r['adaptive'][1] / res['adaptive'][1]:.2f}x, remesh {r['remesh'] / res['remesh']:.2f}x "
                       f"({parts})")
    if a.json and world.rank == 0:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()
