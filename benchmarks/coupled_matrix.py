"""Size, fill and factorizability of the implicit coupled system (docs/implicit.md, "3D").

    .venv/bin/python benchmarks/coupled_matrix.py 2|3

Assembles the Jacobian of the first Newton iteration on the coarse 2D ellipse
(h = ε = 0.1) or the small 3D shear box of tests/test_coupled.py, prints its size,
nonzeros per row and the per-field row norms, then factors it with SciPy's SuperLU
(serial) and prints the time, the nonzeros of L + U and the pivot range.
"""
import sys
import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from femvesicle import config
from femvesicle.coupled import ImplicitCoupled
from femvesicle.forms.coupled import FIELDS
from femvesicle.initial import initial_state
from femvesicle.meshes.box import mesh_from_config
from mpi4py import MPI

SMALL = {
    2: ["mesh.h_membrane=0.1", "mesh.h_bulk=0.25", "interface.eps_phi=0.1", "interface.eps_c=0.1"],
    3: ["mesh.dim=3", "mesh.half_lengths=[1.2, 1.0, 1.0]", "vesicle.axes=[0.6, 0.45, 0.45]",
        "mesh.h_membrane=0.25", "mesh.h_bulk=0.5", "interface.eps_phi=0.125", "interface.eps_c=0.125",
        "mesh.band_width=0.25"],
}


def main(dim: int) -> None:
    if MPI.COMM_WORLD.size > 1:
        sys.exit("serial only (SciPy factorization)")
    cfg = config.load(overrides=SMALL[dim] + ["solver.coupling='implicit'", "physics.flow='shear'",
                                              "physics.boundary='box_shear'"])
    mesh, _, ft = mesh_from_config(MPI.COMM_WORLD, cfg)
    st = initial_state(mesh, ft, cfg)
    step = ImplicitCoupled(st, cfg)
    s = step.system
    step.linearize(0.02)
    ai, aj, av = s.A.getValuesCSR()
    M = sp.csr_matrix((av, aj, ai), shape=s.A.getSize())
    print(f"{dim}D: {M.shape[0]} dofs, {M.nnz} nonzeros ({M.nnz / M.shape[0]:.0f} per row)")
    rn = abs(M).sum(axis=1).A1
    for k, name in enumerate(FIELDS):
        m = np.asarray(step.W.sub(k).collapse()[1])
        print(f"  {name:6s} {len(m):7d} dofs, row 1-norms {rn[m].min():.3e} .. {rn[m].max():.3e}")
    t0 = time.perf_counter()
    lu = spla.splu(M.tocsc(), permc_spec="COLAMD")
    d = abs(lu.U.diagonal())
    print(f"SuperLU: {time.perf_counter() - t0:.1f} s, L + U {lu.L.nnz + lu.U.nnz} nonzeros "
          f"(fill {(lu.L.nnz + lu.U.nnz) / M.nnz:.1f}), |U_ii| {d.min():.2e} .. {d.max():.2e}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
