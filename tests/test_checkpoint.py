"""Checkpoints (femvesicle.checkpoint): bitwise round trips on the same and on another number
of ranks, rotation, corrupt files, a full disk.

Serial: ``python -m pytest -q tests/test_checkpoint.py``; two ranks:
``mpirun -n 2 python -m pytest -q -m mpi tests/test_checkpoint.py`` (the cross-rank tests need
two ranks and are skipped on one)."""
import errno
import logging
import math

import dolfinx
import h5py
import numpy as np
import pytest
from dolfinx import fem
from mpi4py import MPI
from scipy.spatial import cKDTree

from femvesicle import checkpoint as ck
from femvesicle import config
from femvesicle.checkpoint import CheckpointError
from femvesicle.meshes.box import WALL_TAGS, mesh_from_config
from femvesicle.state import State

BASE = ["mesh.h_membrane=0.1", "interface.eps_phi=0.1", "interface.eps_c=0.1", "mesh.h_bulk=0.4"]
CASE = {  # (dim, degree) -> config overrides
    2: BASE,
    3: BASE + ["mesh.dim=3", "mesh.h_membrane=0.2", "mesh.band_width=0.2", "vesicle.axes=[0.8,0.6,0.6]",
               "mesh.half_lengths=[1.3,1.3,1.3]"],
}
FIELDS = ("phi", "omega", "g", "c", "omega_c", "lam", "p", "u")


def gmsh_state(comm, dim, degree):
    cfg = config.load(overrides=CASE[dim] + [f"mesh.degree={degree}"])
    mesh, _, ft = mesh_from_config(comm, cfg)
    return fill(State.on_mesh(mesh, ft, degree))


def rect_state(comm, degree=1, n=8, velocity_degree=2):
    mesh = dolfinx.mesh.create_rectangle(comm, [np.array([-1.0, -1.0]), np.array([1.0, 1.0])], [n, n])
    return fill(State.on_mesh(mesh, None, degree, velocity_degree))


def fill(st, seed=0.0):
    """Distinct, non-trivial values: a different smooth function of x per field."""
    dim = st.dim
    for k, name in enumerate(FIELDS[:-1]):
        getattr(st, name).interpolate(
            lambda x, k=k: np.sin((k + 1.3) * x[0] + seed) + np.cos(2.7 * x[1] - k) + (k + 1) * x[2] ** 2 / 7)
    st.u.interpolate(lambda x: np.stack([np.sin((i + 1) * x[i] + 0.1 * x[(i + 1) % dim] + seed) for i in range(dim)]))
    for f in (*st.scalar_fields().values(), st.u):
        f.x.scatter_forward()
    st.t, st.step, st.S0 = 0.1 + 1e-17 * 3 + 1 / 3, 17, math.pi * 1.0000001
    return st


def extras(st):
    """A previous-step copy on V, one on Vu and a P1 vector field (a space of its own)."""
    phi_prev = fem.Function(st.V, name="phi_prev")
    phi_prev.x.array[:] = st.phi.x.array * 0.75 - 1e-3
    u_prev = fem.Function(st.Vu, name="u_prev")
    u_prev.x.array[:] = st.u.x.array[::-1]  # a permutation: not a function of x (ghosts consistent? scattered below)
    u_prev.x.scatter_forward()
    W = fem.VectorFunctionSpace(st.mesh, ("Lagrange", 1))
    w = fem.Function(W, name="w")
    w.interpolate(lambda x: np.stack([x[0] * x[1] + i for i in range(st.dim)]))
    return {"phi_prev": phi_prev, "u_prev": u_prev, "w": w}


def canonical(f, root_only=False):
    """(dof coordinates, values) of every owned dof on f's communicator, on every rank."""
    V = f.function_space
    n = V.dofmap.index_map.size_local
    bs = V.dofmap.index_map_bs
    X = V.tabulate_dof_coordinates()[:n]
    v = f.x.array[: n * bs].reshape(n, bs)
    comm = V.mesh.comm
    return np.vstack(comm.allgather(X)), np.vstack(comm.allgather(v))


def facet_canonical(mesh, ft):
    """(midpoints, values) of the owned tagged facets, on every rank."""
    fdim = mesh.topology.dim - 1
    mesh.topology.create_entities(fdim)
    own = ft.indices < mesh.topology.index_map(fdim).size_local
    idx = ft.indices[own]
    mid = dolfinx.mesh.compute_midpoints(mesh, fdim, idx) if len(idx) else np.zeros((0, 3))
    return np.vstack(mesh.comm.allgather(mid)), np.concatenate(mesh.comm.allgather(ft.values[own]))


def assert_same_values(a, b, what):
    """Equal sets of (point, value) pairs: every point matched (≤ 1e-12), values bitwise."""
    (Xa, va), (Xb, vb) = a, b
    assert Xa.shape == Xb.shape and va.shape == vb.shape, what
    d, i = cKDTree(Xb).query(Xa)
    assert d.max(initial=0.0) < 1e-12, f"{what}: dof points differ by {d.max()}"
    assert len(np.unique(i)) == len(i), f"{what}: dof points not one-to-one"
    assert np.array_equal(va, vb[i]), f"{what}: values differ (max {np.abs(va - vb[i]).max()})"


def snapshot(st, extra=None):
    snap = {n: canonical(getattr(st, n)) for n in FIELDS}
    snap.update({f"extra:{n}": canonical(f) for n, f in (extra or {}).items()})
    if st.facet_tags is not None:
        snap["facets"] = facet_canonical(st.mesh, st.facet_tags)
    tdim = st.mesh.topology.dim
    snap["cells"] = st.mesh.topology.index_map(tdim).size_global
    return snap


def assert_restored(snap, st, extra, meta, want_meta, degree):
    assert st.degree == degree and st.V.ufl_element().degree() == degree
    assert st.Vp.ufl_element().degree() == 1 and (degree != 1 or st.Vp is st.V)
    assert st.mesh.topology.index_map(st.mesh.topology.dim).size_global == snap["cells"]
    for n in FIELDS:
        assert_same_values(snap[n], canonical(getattr(st, n)), n)
    for k in snap:
        if k.startswith("extra:"):
            n = k[len("extra:"):]
            assert extra[n].name == n
            assert_same_values(snap[k], canonical(extra[n]), k)
    if "facets" in snap:
        assert st.facet_tags is not None
        assert_same_values(snap["facets"], facet_canonical(st.mesh, st.facet_tags), "facet tags")
    else:
        assert st.facet_tags is None
    assert (st.t, st.step, st.S0) == (0.1 + 1e-17 * 3 + 1 / 3, 17, math.pi * 1.0000001)
    assert meta == want_meta
    # ghosts were updated: the ghost values equal the owners' (scatter_forward is idempotent)
    for f in (*st.scalar_fields().values(), st.u):
        before = f.x.array.copy()
        f.x.scatter_forward()
        assert np.array_equal(before, f.x.array)


META = {"dt": 1.2345678901234567e-3, "controller": {"rejects": 3, "history": [1e-3, 2e-3]},
        "mesh_generation": 2, "config_hash": "abc", "csv_rows": 11, "xdmf_steps": 5}


# ---------------------------------------------------------------- same number of ranks
@pytest.mark.mpi
@pytest.mark.parametrize("dim,degree", [(2, 1), (2, 2), (3, 1), (3, 2)])
def test_round_trip_bitwise(shared_tmp, dim, degree):
    comm = MPI.COMM_WORLD
    st = gmsh_state(comm, dim, degree)
    ex = extras(st)
    snap = snapshot(st, ex)
    path = ck.write_checkpoint(shared_tmp / "ck", st, META, extra=ex)
    assert path.name == "checkpoint_00000017.h5" and path.is_file()
    st2, meta, ex2 = ck.restore_state(path, comm, degree=degree)
    assert_restored(snap, st2, ex2, meta, META, degree)
    tags = np.unique(facet_canonical(st2.mesh, st2.facet_tags)[1])
    assert tags.tolist() == sorted(WALL_TAGS.values())[: 2 * dim]
    assert ex2["phi_prev"].function_space is st2.V and ex2["u_prev"].function_space is st2.Vu
    assert st2.extras["checkpoint"]["written_ranks"] == comm.size
    info = ck.checkpoint_info(path, comm)
    assert info["step"] == 17 and info["meta"] == META and info["degree"] == degree


@pytest.mark.mpi
def test_no_facet_tags_and_nan_S0(shared_tmp):
    comm = MPI.COMM_WORLD
    st = rect_state(comm, degree=2)
    st.S0 = float("nan")
    snap = snapshot(st)
    path = ck.write_checkpoint(shared_tmp, st, {})
    st2, meta, ex = ck.restore_state(path, comm)
    assert st2.facet_tags is None and meta == {} and ex == {} and math.isnan(st2.S0)
    for n in FIELDS:
        assert_same_values(snap[n], canonical(getattr(st2, n)), n)


# ---------------------------------------------------------------- other number of ranks
def on_rank_0(comm, fn):
    """fn() on rank 0 alone; its result (or its failure, re-raised) on every rank, so a
    failing rank 0 does not leave the others waiting."""
    out = err = None
    if comm.rank == 0:
        try:
            out = fn()
        except Exception as e:  # noqa: BLE001
            err = f"rank 0: {type(e).__name__}: {e}"
    out, err = comm.bcast((out, err), root=0)
    assert err is None, err
    return out


needs2 = pytest.mark.skipif(MPI.COMM_WORLD.size < 2, reason="writes on all ranks, reads on one (or back)")


@pytest.mark.mpi
@needs2
@pytest.mark.parametrize("dim,degree,mode", [(2, 2, "auto"), (3, 2, "auto"), (2, 1, "root")])
def test_written_on_all_ranks_read_on_one(shared_tmp, monkeypatch, dim, degree, mode):
    comm = MPI.COMM_WORLD
    monkeypatch.setattr(ck, "IO_MODE", mode)
    st = gmsh_state(comm, dim, degree)
    ex = extras(st)
    snap = snapshot(st, ex)  # gathered on every rank
    path = ck.write_checkpoint(shared_tmp, st, META, extra=ex)

    def read_on_rank_0():
        st1, meta, ex1 = ck.restore_state(path, MPI.COMM_SELF, degree=degree)
        assert_restored(snap, st1, ex1, meta, META, degree)
        assert st1.extras["checkpoint"]["written_ranks"] == comm.size

    on_rank_0(comm, read_on_rank_0)


@pytest.mark.mpi
@needs2
@pytest.mark.parametrize("dim,degree,mode", [(2, 2, "auto"), (3, 2, "auto"), (3, 1, "root")])
def test_written_on_one_rank_read_on_all(shared_tmp, monkeypatch, dim, degree, mode):
    comm = MPI.COMM_WORLD
    monkeypatch.setattr(ck, "IO_MODE", mode)

    def write_on_rank_0():
        st = gmsh_state(MPI.COMM_SELF, dim, degree)
        ex = extras(st)
        return snapshot(st, ex), ck.write_checkpoint(shared_tmp, st, META, extra=ex)

    snap, path = on_rank_0(comm, write_on_rank_0)
    st2, meta, ex2 = ck.restore_state(path, comm, degree=degree)
    assert st2.mesh.topology.index_map(st2.mesh.topology.dim).size_local < snap["cells"]  # distributed
    assert_restored(snap, st2, ex2, meta, META, degree)
    assert st2.extras["checkpoint"]["written_ranks"] == 1


# ---------------------------------------------------------------- rotation and failures
@pytest.mark.mpi
def test_keeps_the_newest_two(shared_tmp):
    comm = MPI.COMM_WORLD
    st = rect_state(comm)
    if comm.rank == 0:  # left by a write that crashed: not a checkpoint, removed by the next write
        (shared_tmp / ".checkpoint_00000009.0123456789ab.tmp").write_bytes(b"\x89HDF partial")
    comm.barrier()
    assert ck.latest_checkpoint(shared_tmp) is None
    for step in (1, 2, 3, 10):
        st.step = step
        ck.write_checkpoint(shared_tmp, st, {"step_meta": step})
    names = sorted(p.name for p in shared_tmp.iterdir())
    assert names == ["checkpoint_00000003.h5", "checkpoint_00000010.h5"]  # no temporary left
    assert ck.latest_checkpoint(shared_tmp).name == "checkpoint_00000010.h5"
    r = ck.load_latest(shared_tmp, comm)
    assert r.state.step == 10 and r.meta == {"step_meta": 10} and r.skipped == []
    st.step = 11
    ck.write_checkpoint(shared_tmp, st, {}, keep=1)
    assert [p.name for p in ck.list_checkpoints(shared_tmp)] == ["checkpoint_00000011.h5"]


class _Catch(logging.Handler):
    def __init__(self):
        super().__init__(logging.WARNING)
        self.messages = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@pytest.fixture
def femvesicle_warnings():
    h = _Catch()
    lg = logging.getLogger("femvesicle")
    old = lg.level
    lg.addHandler(h)
    lg.setLevel(logging.INFO)
    yield h.messages
    lg.removeHandler(h)
    lg.setLevel(old)


def _two_checkpoints(comm, folder):
    st = rect_state(comm, degree=2)
    snap = snapshot(st)
    st.step = 5
    ck.write_checkpoint(folder, st, {"n": 5})
    st.step = 6
    st.phi.x.array[:] += 1.0
    p6 = ck.write_checkpoint(folder, st, {"n": 6})
    return snap, p6


@pytest.mark.mpi
def test_truncated_newest_falls_back_to_previous(shared_tmp, femvesicle_warnings):
    comm = MPI.COMM_WORLD
    snap, p6 = _two_checkpoints(comm, shared_tmp)
    if comm.rank == 0:
        with open(p6, "r+b") as fh:
            fh.truncate(p6.stat().st_size // 2)
    comm.barrier()
    with pytest.raises(CheckpointError, match="checkpoint_00000006.h5"):
        ck.restore_state(p6, comm)
    r = ck.load_latest(shared_tmp, comm)
    assert r.state.step == 5 and r.meta == {"n": 5} and r.path.name == "checkpoint_00000005.h5"
    assert [p.name for p, _ in r.skipped] == ["checkpoint_00000006.h5"]
    assert "truncated" in r.skipped[0][1] or "unreadable" in r.skipped[0][1]
    for n in FIELDS:
        assert_same_values(snap[n], canonical(getattr(r.state, n)), n)
    if comm.rank == 0:
        assert any("checkpoint_00000006.h5" in m and "falling back" in m for m in femvesicle_warnings)
        assert (shared_tmp / "checkpoint_00000006.h5.corrupt").is_file()  # out of the rotation
    assert ck.latest_checkpoint(shared_tmp).name == "checkpoint_00000005.h5"


@pytest.mark.mpi
def test_flipped_bytes_and_missing_complete_flag_are_detected(shared_tmp):
    comm = MPI.COMM_WORLD
    _, p6 = _two_checkpoints(comm, shared_tmp)
    if comm.rank == 0:
        with h5py.File(p6, "r") as f:
            off = f["fields/omega"].id.get_offset() + 8 * 7  # inside the data of one field
        with open(p6, "r+b") as fh:
            fh.seek(off)
            fh.write(b"\x7f\x01")
    comm.barrier()
    with pytest.raises(CheckpointError, match=r"checkpoint_00000006\.h5.*fields/omega is corrupt"):
        ck.restore_state(p6, comm)
    p5 = shared_tmp / "checkpoint_00000005.h5"
    if comm.rank == 0:
        with h5py.File(p5, "r+") as f:
            del f.attrs["complete"]
    comm.barrier()
    with pytest.raises(CheckpointError, match=r"checkpoint_00000005\.h5.*incomplete"):
        ck.restore_state(p5, comm)
    with pytest.raises(ck.CheckpointCorrupt, match="no usable checkpoint"):
        ck.load_latest(shared_tmp, comm)
    with pytest.raises(CheckpointError, match="no such file"):
        ck.restore_state(shared_tmp / "checkpoint_00000099.h5", comm)
    assert ck.load_latest(shared_tmp / "empty", comm) is None


def _enospc(*args, **kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.mpi
@pytest.mark.parametrize("where", ["data", "rename"])
def test_full_disk_keeps_previous_checkpoint(shared_tmp, monkeypatch, where):
    comm = MPI.COMM_WORLD
    snap, p6 = _two_checkpoints(comm, shared_tmp)
    st = rect_state(comm, degree=2)
    st.step = 7
    if where == "data" and comm.rank == comm.size - 1:  # one rank only: the others must not hang
        monkeypatch.setattr(ck, "_write_slab", _enospc)
    if where == "rename" and comm.rank == 0:
        monkeypatch.setattr(ck.os, "replace", _enospc)
    with pytest.raises(CheckpointError, match=r"checkpoint_00000007\.h5.*ENOSPC.*No space left on device"):
        ck.write_checkpoint(shared_tmp, st, {"n": 7})
    monkeypatch.undo()
    comm.barrier()
    assert sorted(p.name for p in shared_tmp.iterdir()) == ["checkpoint_00000005.h5", "checkpoint_00000006.h5"]
    r = ck.load_latest(shared_tmp, comm)
    assert r.state.step == 6 and r.meta == {"n": 6} and r.skipped == []


@pytest.mark.mpi
def test_bad_arguments(shared_tmp):
    comm = MPI.COMM_WORLD
    st = rect_state(comm, degree=2)
    with pytest.raises(CheckpointError, match="not JSON serializable|not JSON serialisable"):
        ck.write_checkpoint(shared_tmp, st, {"f": object()} if comm.rank == 0 else {})
    with pytest.raises(CheckpointError, match="clashes"):
        ck.write_checkpoint(shared_tmp, st, {}, extra={"phi": st.phi})
    W = fem.FunctionSpace(st.mesh, ("Lagrange", 3))
    with pytest.raises(CheckpointError, match="degree 1 and 2"):
        ck.write_checkpoint(shared_tmp, st, {}, extra={"p3": fem.Function(W)})
    assert ck.list_checkpoints(shared_tmp) == [] and list(shared_tmp.iterdir()) == []
    path = ck.write_checkpoint(shared_tmp, st, {})
    with pytest.raises(CheckpointError, match="mesh.degree = 2, asked for 1"):
        ck.restore_state(path, comm, degree=1)
    # not the file's fault: no fallback, nothing renamed aside
    with pytest.raises(CheckpointError, match="mesh.degree = 2, asked for 1") as e:
        ck.load_latest(shared_tmp, comm, degree=1)
    assert not isinstance(e.value, ck.CheckpointCorrupt)
    assert ck.list_checkpoints(shared_tmp) == [path]


@pytest.mark.mpi
def test_p1_velocity_round_trip_and_mismatch(shared_tmp):
    """A State with u in P1 (mesh.velocity_degree = 1) comes back with u in P1, bitwise;
    a run asking for Taylor–Hood is refused with the key named."""
    comm = MPI.COMM_WORLD
    st = rect_state(comm, velocity_degree=1)
    snap = snapshot(st)
    path = ck.write_checkpoint(shared_tmp, st, {})
    st2, _, _ = ck.restore_state(path, comm, degree=1, velocity_degree=1)
    assert st2.velocity_degree == 1 and st2.Vu.dofmap.index_map_bs == 2
    assert_same_values(snap["u"], canonical(st2.u), "u")
    with pytest.raises(CheckpointError, match="mesh.velocity_degree = 1, asked for 2"):
        ck.load_latest(shared_tmp, comm, degree=1, velocity_degree=2)
    assert ck.list_checkpoints(shared_tmp) == [path]


# ---------------------------------------------------------------- the same mesh on one rank
@pytest.mark.parametrize("dim,degree", [(2, 1), (2, 2), (3, 1)])
def test_restored_on_one_rank_is_the_original_mesh(tmp_path, dim, degree):
    """Nodes and cells are stored in their input order (gmsh's numbering), so on one rank the
    restored mesh is the original one node for node and cell for cell, with the same dof
    numbering of every space: a continued run repeats the unbroken run's arithmetic."""
    comm = MPI.COMM_SELF
    st = gmsh_state(comm, dim, degree)
    path = ck.write_checkpoint(tmp_path, st, {})
    st2, _, _ = ck.restore_state(path, comm, degree=degree)
    assert np.array_equal(st.mesh.geometry.x, st2.mesh.geometry.x)
    assert np.array_equal(st.mesh.geometry.dofmap.array, st2.mesh.geometry.dofmap.array)
    assert np.array_equal(st.mesh.geometry.input_global_indices, st2.mesh.geometry.input_global_indices)
    for V, V2 in ((st.V, st2.V), (st.Vp, st2.Vp), (st.Vu, st2.Vu)):
        assert np.array_equal(V.dofmap.list.array, V2.dofmap.list.array)
        assert np.array_equal(V.tabulate_dof_coordinates(), V2.tabulate_dof_coordinates())
    for n in FIELDS:
        assert np.array_equal(getattr(st, n).x.array, getattr(st2, n).x.array), n
    # and again from the restored mesh (its input order is the file's)
    p2 = ck.write_checkpoint(tmp_path / "again", st2, {})
    st3, _, _ = ck.restore_state(p2, comm, degree=degree)
    assert np.array_equal(st.mesh.geometry.x, st3.mesh.geometry.x)
    assert np.array_equal(st.V.dofmap.list.array, st3.V.dofmap.list.array)


@pytest.mark.mpi
def test_refined_mesh_round_trip(shared_tmp):
    """A mesh from dolfinx.mesh.refine (the "refine" re-mesher) checkpoints and restores."""
    comm = MPI.COMM_WORLD
    msh = dolfinx.mesh.create_rectangle(comm, [np.array([-1.0, -1.0]), np.array([1.0, 1.0])], [8, 8])
    msh.topology.create_entities(1)
    fine = dolfinx.mesh.refine(msh, dolfinx.mesh.locate_entities(msh, 1, lambda x: x[0] < 0.2), redistribute=True)
    st = fill(State.on_mesh(fine, None, 1))
    snap = snapshot(st)
    st2, _, _ = ck.restore_state(ck.write_checkpoint(shared_tmp, st, {}), comm)
    for n in FIELDS:
        assert_same_values(snap[n], canonical(getattr(st2, n)), n)
