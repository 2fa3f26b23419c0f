"""Checkpoints of a :class:`~femvesicle.state.State`: atomic, verified, readable on any number of ranks.

API
    :func:`write_checkpoint` (folder, state, meta, keep=2, extra=None) -> Path
        Every State field (φ, ω, g, c, ω_c, λ on ``V``; p on ``Vp``; u on ``Vu``), the named
        ``extra`` Functions, the mesh and its facet tags, ``step``/``t``/``S0`` and the
        JSON-serialisable ``meta`` dict into ``folder/checkpoint_<step:08d>.h5``, then deletes
        all but the newest ``keep`` checkpoints.  Collective.
    :func:`restore_state` (path, comm, degree=None) -> (State, meta, extra)
        The State rebuilt on the checkpoint's own mesh (``State.on_mesh``), on ``comm`` of any
        size; ``meta`` is the dict given to write_checkpoint, ``extra`` the named Functions.
    :func:`load_latest` (folder, comm, degree=None) -> Restored(state, meta, extra, path, skipped) | None
        The newest checkpoint that verifies; a corrupt newer one (:class:`CheckpointCorrupt`)
        is logged, renamed aside to ``<name>.corrupt`` (out of the rotation) and the previous
        one is used.
    :func:`latest_checkpoint` (folder) -> Path | None, :func:`list_checkpoints`,
    :func:`checkpoint_info` (path, comm) (header only: step, t, S0, meta, fields), :func:`config_hash`.

Every failure raises :class:`CheckpointError` naming the file, on every rank with the same
message (each collective phase ends with an agreement step, so one failing rank never hangs
the others).

File format (one HDF5 file, format ``femvesicle-checkpoint`` version 1)
    ``/`` attributes: format, version, step, t, S0 (float64, exact), degree (of V), gdim, tdim,
    cell_type, n_nodes, written_ranks, dolfinx_version, created, ``meta`` (JSON),
    ``fields`` (JSON: name -> nodes group, block size, degree, role "state"/"extra"),
    ``facet_tags_name``, and ``complete`` = 1, written last.
    ``/mesh/x`` (n_nodes, gdim) float64: the geometry nodes, row r = node key r (rows of
    keys no node has, e.g. a gmsh node in no cell, are 0 and unused).
    ``/mesh/cells`` (n_cells, tdim+1) int64: the cells as node keys, in the order they were
    given to ``create_mesh`` (``topology.original_cell_index``) when that is a permutation,
    else in the global cell order.
    ``/mesh/facets`` (n_tagged, tdim) int64 and ``/mesh/facet_values`` (n_tagged,) int32: the
    facet tags as node keys (absent when the State has no facet tags).
    ``/nodes/<k>/keys`` (n,) int64 and ``/nodes/<k>/coords`` (n, gdim) float64: the dof
    "nodes" of one space layout (P1, P2; a P2 vector space shares the P2 scalar group when
    their layouts coincide, which they do).
    ``/fields/<name>`` (n, bs) float64: the owned dof values, row i belongs to key i of the
    field's nodes group (attribute ``nodes``).
    Every dataset has a ``checksum`` attribute (a position-dependent 64-bit hash summed over
    the rows, so any partition of the rows gives the same value) checked on read.

Rank independence
    The node keys are the nodes' input indices (``geometry.input_global_indices``: gmsh's
    node numbers for a gmsh mesh, the rows of ``/mesh/x`` for a restored one; the global
    node numbers at write time when those are not distinct, :func:`_node_keys`).  On read
    the mesh is rebuilt with ``dolfinx.mesh.create_mesh`` from those rows, so the new mesh's
    ``geometry.input_global_indices`` are the same keys.  As the nodes and cells are stored
    in their input order, a mesh restored on one rank is the original mesh with the same
    node, cell and dof numbering, and a run continued from it repeats the unbroken run's
    arithmetic (bitwise equal diagnostics, tests/test_resume.py).  On several ranks the
    graph partitioner (SCOTCH in Debian's dolfinx 0.5.2; one thread, femvesicle/__init__.py,
    so that it repeats a partition of the same input) is given the rows in even slabs, not
    all on one rank as from gmsh, so the restored mesh is partitioned otherwise and a
    continued run agrees with an unbroken one to solver round-off, as runs on different
    rank counts do.  A
    Lagrange dof of degree <= 2 sits on a vertex or an edge midpoint: its key is the pair of
    its entity's vertex keys (a, b), a <= b (a = b for a vertex), encoded a·n_nodes + b.
    The keys are computed from dolfinx's own dof layout (``dof_layout.entity_dofs``) and
    topology, never from coordinates, so the match is exact; the values are copied as
    stored (bitwise).  On read each rank reads an even slab of every dataset and the
    (key, value) pairs are routed to the ranks that own the dofs with two all-to-alls
    (memory O(N / ranks) per rank).  As a cross-check the stored dof coordinates must match
    the new space's ``tabulate_dof_coordinates()`` within 1e-10 × the box diameter.

Atomicity
    All ranks write ``.checkpoint_<step>.<id>.tmp`` in the folder (parallel HDF5 ``mpio``
    when h5py has MPI and there are several ranks; otherwise rank 0 gathers and writes:
    :data:`IO_MODE`); rank 0 fsyncs it, ``os.replace``-s it to ``checkpoint_<step:08d>.h5``,
    fsyncs the folder, and only then deletes older checkpoints (and stale temporaries).  Any
    OSError (ENOSPC, ...) removes the temporary file and raises CheckpointError with the
    errno text; the earlier checkpoints are untouched.

Facet tags are stored and restored (the WALL_TAGS of meshes.box); a State without facet tags
restores with ``facet_tags = None`` (boundary.py then finds the walls geometrically).
The restored mesh uses ghost mode ``shared_facet`` (as gmshio and create_rectangle do).
Only meshes with linear (P1) geometry and Lagrange spaces of degree 1 or 2 are supported.
"""
from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import re
import time
import uuid
from pathlib import Path
from typing import NamedTuple

import dolfinx
import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from femvesicle.state import PHASE_FIELDS, State

log = logging.getLogger("femvesicle")

FORMAT = "femvesicle-checkpoint"
VERSION = 1
#: the State's own fields, stored with role "state"
STATE_FIELDS = (*PHASE_FIELDS, "p", "u")
NAME_RE = re.compile(r"^checkpoint_(\d{8,})\.h5$")
TMP_PREFIX = ".checkpoint_"
TMP_SUFFIX = ".tmp"
#: "auto": parallel HDF5 (driver mpio) when h5py is built with MPI and comm.size > 1, else
#: "root" (rank 0 gathers and writes / reads and scatters).  Same file either way.
IO_MODE = "auto"
#: relative tolerance (× box diameter) of the dof-coordinate cross-check on read
COORD_TOL = 1e-10


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or read (raised on every rank with the same message)."""


class CheckpointCorrupt(CheckpointError):
    """The file itself is bad (truncated, not HDF5, checksum mismatch, incomplete, datasets
    missing, dofs not matching its mesh): load_latest falls back to an older checkpoint.
    Other CheckpointErrors (a wrong ``degree``, an unknown format version, I/O errors with an
    errno such as EACCES) are not the file's fault and stop load_latest."""


class _Bad(str):
    """An error text that marks the file as corrupt (survives pickling through allgather)."""


class Restored(NamedTuple):
    state: State
    meta: dict
    extra: dict
    path: Path
    skipped: list  # [(path, reason)] newer checkpoints that failed to load


# ---------------------------------------------------------------- helpers
def _oserror_text(e: BaseException) -> str:
    if isinstance(e, OSError) and e.errno is not None:
        return f"[Errno {e.errno} {errno.errorcode.get(e.errno, '?')}] {e.strerror or e}"
    return f"{type(e).__name__}: {e}"


def _agree(comm, err: str | None) -> None:
    """Raise CheckpointError on every rank if any rank has an error (the lowest rank's text;
    CheckpointCorrupt when that text is a _Bad)."""
    errs = comm.allgather(err)
    first = next((e for e in errs if e), None)
    if first is not None:
        raise (CheckpointCorrupt if isinstance(first, _Bad) else CheckpointError)(str(first))


def _unreadable(label: str, e: BaseException) -> str:
    """Text for an exception opening/reading the file: corrupt unless it is an OS error with
    an errno (permissions, EIO, ...), which is the environment's, not the file's."""
    text = f"{label}: unreadable: {_oserror_text(e)}"
    return text if isinstance(e, OSError) and e.errno is not None else _Bad(text)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def config_hash(cfg) -> str:
    """sha256 (16 hex digits) of the resolved configuration's TOML: store it in ``meta`` and
    compare on restart."""
    return hashlib.sha256(cfg.to_toml().encode()).hexdigest()[:16]


def _io_mode(comm) -> str:
    import h5py

    if IO_MODE not in ("auto", "root", "mpio"):
        raise CheckpointError(f"checkpoint: IO_MODE = {IO_MODE!r} must be auto, root or mpio")
    if comm.size == 1:
        return "root"
    mpi = bool(h5py.get_config().mpi)
    if IO_MODE == "mpio" and not mpi:
        raise CheckpointError("checkpoint: IO_MODE = 'mpio' but h5py is not built with MPI")
    return "mpio" if (IO_MODE == "mpio" or (IO_MODE == "auto" and mpi)) else "root"


# ---------------------------------------------------------------- checksum
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_GOLD = np.uint64(0x9E3779B97F4A7C15)
_S30, _S27, _S31 = np.uint64(30), np.uint64(27), np.uint64(31)


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64 finalizer, vectorized (uint64 arithmetic wraps)."""
    z = z ^ (z >> _S30)
    z = z * _M1
    z = z ^ (z >> _S27)
    z = z * _M2
    return z ^ (z >> _S31)


def _partial_hash(arr: np.ndarray, start_row: int) -> int:
    """Σ mix(word_i ^ mix(global word index i)) mod 2^64 over this slab's 8-byte words:
    partitions of the rows sum to the same total."""
    a = np.ascontiguousarray(arr)
    if a.dtype.itemsize != 8:
        a = a.astype(np.int64)
    w = a.view(np.uint64).ravel()
    per_row = int(np.prod(a.shape[1:])) if a.ndim > 1 else 1
    base = start_row * per_row
    total = 0
    step = 1 << 20
    with np.errstate(over="ignore"):
        for s in range(0, w.size, step):
            idx = np.arange(base + s, base + min(s + step, w.size), dtype=np.uint64)
            h = _mix(w[s:s + step] ^ _mix(idx * _GOLD + np.uint64(1)))
            total = (total + int(h.sum(dtype=np.uint64))) & 0xFFFFFFFFFFFFFFFF
    return total


def _global_hash(comm, arr, start_row) -> str:
    parts = comm.allgather(_partial_hash(arr, start_row))
    return f"{sum(parts) & 0xFFFFFFFFFFFFFFFF:016x}"


# ---------------------------------------------------------------- exchange
def _exchange(comm, send: np.ndarray, scounts: np.ndarray):
    """All-to-all of rows: ``send`` grouped by destination rank, ``scounts`` rows per rank.
    Returns (received rows grouped by source rank, rows per source)."""
    scounts = np.asarray(scounts, dtype=np.int64)
    rcounts = np.empty_like(scounts)
    comm.Alltoall(scounts, rcounts)
    send = np.ascontiguousarray(send)
    row = int(np.prod(send.shape[1:])) if send.ndim > 1 else 1
    recv = np.empty((int(rcounts.sum()), *send.shape[1:]), dtype=send.dtype)
    sd = np.concatenate([[0], np.cumsum(scounts)[:-1]]) * row
    rd = np.concatenate([[0], np.cumsum(rcounts)[:-1]]) * row
    if comm.size == 1:
        recv[...] = send
    else:
        comm.Alltoallv([send, (list(map(int, scounts * row)), list(map(int, sd)))],
                       [recv, (list(map(int, rcounts * row)), list(map(int, rd)))])
    return recv, rcounts


def _bucket(keys: np.ndarray, size: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        return (_mix(keys.astype(np.int64).view(np.uint64)) % np.uint64(size)).astype(np.int64)


def _fetch(comm, req_keys, file_keys, payload):
    """payload rows of the file entries whose keys equal req_keys (any distribution of both
    over the ranks).  Returns (rows (len(req_keys), k), found mask, duplicate keys seen)."""
    size = comm.size
    fd = _bucket(file_keys, size)
    o = np.argsort(fd, kind="stable")
    cnt = np.bincount(fd, minlength=size)
    fk, _ = _exchange(comm, file_keys[o], cnt)
    fp, _ = _exchange(comm, payload[o], cnt)
    rd = _bucket(req_keys, size)
    order = np.argsort(rd, kind="stable")
    rk, rcounts = _exchange(comm, req_keys[order], np.bincount(rd, minlength=size))
    s = np.argsort(fk, kind="stable")
    fks = fk[s]
    dup = bool(fks.size > 1 and (fks[1:] == fks[:-1]).any())
    pos = np.searchsorted(fks, rk)
    pos_c = np.minimum(pos, max(fks.size - 1, 0))
    found = (fks.size > 0) & (fks[pos_c] == rk) if fks.size else np.zeros(rk.size, dtype=bool)
    ans = np.full((rk.size, payload.shape[1] + 1), np.nan)
    if fks.size:
        ans[:, :-1] = fp[s[pos_c]]
    ans[:, -1] = found
    back, _ = _exchange(comm, ans, rcounts)
    out = np.empty_like(back)
    out[order] = back
    return out[:, :-1], out[:, -1] == 1.0, dup


# ---------------------------------------------------------------- keys
def _check_geometry(mesh) -> None:
    deg = mesh.ufl_domain().ufl_coordinate_element().degree()
    if deg != 1:
        raise CheckpointError(f"checkpoint: only linear geometry is supported (mesh geometry degree {deg})")
    if mesh.topology.cell_name() not in ("triangle", "tetrahedron", "interval"):
        raise CheckpointError(f"checkpoint: cell type {mesh.topology.cell_name()} is not supported (simplices only)")


def _n_cells_local(mesh, d):
    im = mesh.topology.index_map(d)
    return im.size_local + im.num_ghosts


def _vertex_nodes(mesh) -> np.ndarray:
    """Local geometry node of each local vertex (linear geometry: a bijection)."""
    top = mesh.topology
    tdim = top.dim
    top.create_connectivity(tdim, 0)
    nc = _n_cells_local(mesh, tdim)
    c2v = top.connectivity(tdim, 0).array.reshape(nc, -1)
    gdm = mesh.geometry.dofmap.array.reshape(nc, -1)[:, : c2v.shape[1]]
    out = np.full(_n_cells_local(mesh, 0), -1, dtype=np.int64)
    out[c2v] = gdm
    if (out < 0).any():
        raise CheckpointError("checkpoint: a vertex belongs to no local cell")
    return out


def _dof_keys(V, node_key: np.ndarray, n_nodes: int) -> np.ndarray:
    """Rank-independent key of every local (block) dof of V: (a, b) vertex keys of its
    vertex (a = b) or edge (a < b), encoded a·n_nodes + b."""
    mesh = V.mesh
    top = mesh.topology
    tdim = top.dim
    layout = V.dofmap.dof_layout
    imap = V.dofmap.index_map
    nc = _n_cells_local(mesh, tdim)
    cdofs = V.dofmap.list.array.reshape(nc, -1)
    keys = np.full(imap.size_local + imap.num_ghosts, -1, dtype=np.int64)
    vkey = np.asarray(node_key, dtype=np.int64)[_vertex_nodes(mesh)]
    n = np.int64(n_nodes)

    def ent_dofs(d):
        num = dolfinx.cpp.mesh.cell_num_entities(top.cell_type, d)
        out = [list(layout.entity_dofs(d, i)) for i in range(num)]
        if any(len(e) > 1 for e in out):
            raise CheckpointError(f"checkpoint: space {V.ufl_element()} has several dofs per "
                                  f"{d}-entity: only Lagrange degree 1 and 2 are supported")
        return out

    c2v = top.connectivity(tdim, 0).array.reshape(nc, -1)
    for i, ld in enumerate(ent_dofs(0)):
        if ld:
            a = vkey[c2v[:, i]]
            keys[cdofs[:, ld[0]]] = a * n + a
    if tdim >= 1 and any(ent_dofs(1)):
        top.create_entities(1)
        top.create_connectivity(tdim, 1)
        c2e = top.connectivity(tdim, 1).array.reshape(nc, -1)
        e2v = top.connectivity(1, 0).array.reshape(-1, 2)
        for i, ld in enumerate(ent_dofs(1)):
            if ld:
                ab = vkey[e2v[c2e[:, i]]]
                keys[cdofs[:, ld[0]]] = ab.min(axis=1) * n + ab.max(axis=1)
    for d in range(2, tdim + 1):
        if any(ent_dofs(d)):
            raise CheckpointError(f"checkpoint: space {V.ufl_element()} has dofs on {d}-entities: "
                                  "only Lagrange degree 1 and 2 are supported")
    if (keys < 0).any():
        raise CheckpointError(f"checkpoint: space {V.ufl_element()}: some dofs have no key")
    return keys


def _space_info(V) -> tuple[int, int]:
    el = V.ufl_element()
    fam = el.family()
    if fam not in ("Lagrange", "P", "CG", "Q"):
        raise CheckpointError(f"checkpoint: space {el} is not Lagrange")
    return int(el.degree()), int(V.dofmap.index_map_bs)


# ---------------------------------------------------------------- writing
class _Slab:
    """One dataset: global shape, this rank's rows starting at ``offset``, attributes."""

    def __init__(self, name, local, offset, n_global, attrs=None):
        self.name, self.local, self.offset = name, np.ascontiguousarray(local), int(offset)
        self.shape = (int(n_global), *self.local.shape[1:])
        self.attrs = dict(attrs or {})


def _slab(comm, name, local, attrs=None) -> _Slab:
    """A dataset whose rows are the concatenation of every rank's ``local`` in rank order."""
    n = len(local)
    off = comm.exscan(n) or 0
    total = comm.allreduce(n)
    return _Slab(name, local, off, total, attrs)


def _write_slab(dset, offset: int, arr: np.ndarray) -> None:
    """Write this rank's rows (the place tests patch to simulate a full disk)."""
    if len(arr):
        dset[offset:offset + len(arr)] = arr


def _even_starts(n: int, size: int) -> np.ndarray:
    """First row of each rank's even slab of n rows (the slabs the reader reads), and n."""
    return np.array([n * r // size for r in range(size + 1)], dtype=np.int64)


def _keyed_slab(comm, name, keys, rows, n, fill, attrs=None) -> _Slab:
    """A dataset of n rows where row keys[i] is rows[i] (keys unique over the ranks, in
    [0, n)); rows no rank holds get ``fill``.  The rows are routed to the rank whose even
    slab holds them, so each rank writes one contiguous block."""
    rows = np.ascontiguousarray(rows)
    starts = _even_starts(n, comm.size)
    dest = np.searchsorted(starts, keys, side="right") - 1
    order = np.argsort(dest, kind="stable")
    cnt = np.bincount(dest, minlength=comm.size)
    rk, _ = _exchange(comm, np.asarray(keys, dtype=np.int64)[order], cnt)
    rr, _ = _exchange(comm, rows[order], cnt)
    lo, hi = starts[comm.rank], starts[comm.rank + 1]
    block = np.full((hi - lo, *rows.shape[1:]), fill, dtype=rows.dtype)
    block[rk - lo] = rr
    return _Slab(name, block, lo, n, attrs)


def _unique_keys(comm, keys: np.ndarray, n_total: int, n_max: int) -> bool:
    """True on every rank when the owned ``keys`` (over all ranks) are n_total distinct
    integers in [0, n_max)."""
    keys = np.asarray(keys, dtype=np.int64)
    ok = bool(keys.size == 0 or (keys.min() >= 0 and keys.max() < n_max))
    if not comm.allreduce(ok, op=MPI.LAND) or comm.allreduce(int(keys.size)) != n_total:
        return False
    got, _ = _exchange(comm, keys[np.argsort(_bucket(keys, comm.size), kind="stable")],
                       np.bincount(_bucket(keys, comm.size), minlength=comm.size))
    return bool(comm.allreduce(bool(np.unique(got).size == got.size), op=MPI.LAND))


def _node_keys(mesh) -> tuple[np.ndarray, int]:
    """(key of every local geometry node, owned and ghost; the key range n_keys).

    The key is the node's input index (``geometry.input_global_indices``: the row of the x
    that ``create_mesh`` was given, gmsh's node number for a gmsh mesh, the row of /mesh/x
    for a restored one) when those are distinct and below 2 × the number of nodes; else the
    current global node number.  With input keys, /mesh/x and /mesh/cells hold the mesh as
    it was given to ``create_mesh`` (rows by input index, cells by original cell index), so
    that on the same single rank the restored mesh is the original one node for node and
    cell for cell (the same dof numbering, hence the same assembly and solver round-off)."""
    geom = mesh.geometry
    gim = geom.index_map()
    n_loc = gim.size_local + gim.num_ghosts
    n = int(gim.size_global)
    inp = np.asarray(geom.input_global_indices, dtype=np.int64)
    comm = mesh.comm
    n_in = comm.allreduce(int(inp[: gim.size_local].max()) + 1 if gim.size_local else 0, op=MPI.MAX)
    if inp.size == n_loc and n_in <= 2 * n and _unique_keys(comm, inp[: gim.size_local], n, n_in):
        return inp, n_in
    return gim.local_to_global(np.arange(n_loc, dtype=np.int32)).astype(np.int64), n


def _mesh_slabs(mesh, facet_tags, node_key: np.ndarray, n_keys: int) -> tuple[list, dict]:
    comm = mesh.comm
    _check_geometry(mesh)
    top, geom = mesh.topology, mesh.geometry
    tdim, gdim = top.dim, geom.dim
    gim = geom.index_map()
    x = geom.x[: gim.size_local, :gdim]
    cim = top.index_map(tdim)
    nv = tdim + 1
    cells = node_key[geom.dofmap.array.reshape(-1, nv)[: cim.size_local]]
    n_cells = int(cim.size_global)
    oci = np.asarray(top.original_cell_index, dtype=np.int64)
    if oci.size >= cim.size_local and _unique_keys(comm, oci[: cim.size_local], n_cells, n_cells):
        cell_key = oci[: cim.size_local]  # the order the cells were given to create_mesh
    else:
        cell_key = np.arange(*cim.local_range, dtype=np.int64)
    slabs = [_keyed_slab(comm, "mesh/x", node_key[: gim.size_local], x, n_keys, 0.0),
             _keyed_slab(comm, "mesh/cells", cell_key, cells, n_cells, -1)]
    info = {"gdim": gdim, "tdim": tdim, "cell_type": top.cell_name(), "n_nodes": int(n_keys),
            "facet_tags_name": ""}
    if facet_tags is not None:
        fdim = tdim - 1
        top.create_entities(fdim)
        top.create_connectivity(fdim, 0)
        fim = top.index_map(fdim)
        idx = np.asarray(facet_tags.indices)
        vals = np.asarray(facet_tags.values)
        own = idx < fim.size_local
        f2v = top.connectivity(fdim, 0).array.reshape(-1, tdim)
        ents = node_key[_vertex_nodes(mesh)[f2v[idx[own]]]]
        if not np.issubdtype(vals.dtype, np.integer):
            raise CheckpointError("checkpoint: facet tags must have integer values")
        slabs += [_slab(comm, "mesh/facets", ents), _slab(comm, "mesh/facet_values", vals[own].astype(np.int32))]
        info["facet_tags_name"] = str(facet_tags.name)
    return slabs, info


def _field_slabs(state, extra, node_key: np.ndarray, n_keys: int) -> tuple[list, dict]:
    """Node groups (keys, coords) and field values; fields: name -> description."""
    comm, mesh = state.comm, state.mesh
    gdim = mesh.geometry.dim
    funcs = [(n, getattr(state, n), "state") for n in STATE_FIELDS] + [(n, f, "extra") for n, f in extra.items()]
    groups = []  # (degree, owned keys, owned coords)
    space_group = {}  # id(space) -> group index
    slabs, fields = [], {}
    for name, f, role in funcs:
        V = f.function_space
        if V.mesh.topology.index_map(V.mesh.topology.dim).size_global != mesh.topology.index_map(
                mesh.topology.dim).size_global:
            raise CheckpointError(f"checkpoint: field {name!r} is not on the State's mesh")
        deg, bs = _space_info(V)
        n_own = V.dofmap.index_map.size_local
        if id(V) not in space_group:
            keys = _dof_keys(V, node_key, n_keys)[:n_own]
            k = None
            for j, (d, kj, _) in enumerate(groups):  # the same layout (P2 scalar / vector): share
                same = d == deg and kj.shape == keys.shape and np.array_equal(kj, keys)
                if comm.allreduce(bool(same), op=MPI.LAND):
                    k = j
                    break
            if k is None:
                coords = V.tabulate_dof_coordinates()[:n_own, :gdim]
                groups.append((deg, keys, coords))
                k = len(groups) - 1
            space_group[id(V)] = k
        k = space_group[id(V)]
        vals = f.x.array[: n_own * bs].reshape(n_own, bs)
        slabs.append(_slab(comm, f"fields/{name}", vals, {"nodes": str(k), "bs": bs, "degree": deg, "role": role}))
        fields[name] = {"nodes": str(k), "bs": bs, "degree": deg, "role": role}
    for k, (deg, keys, coords) in enumerate(groups):
        slabs += [_slab(comm, f"nodes/{k}/keys", keys, {"degree": deg}),
                  _slab(comm, f"nodes/{k}/coords", coords, {"degree": deg})]
    return slabs, fields


def _seal_h5(f, root_attrs: dict, err: str | None, label: str, tmp: Path) -> str | None:
    """Unless a write failed already (``err``): the root attributes, then ``complete``; close
    the file either way. Returns the first error (None: sealed)."""
    if err is None:
        try:
            for k, v in root_attrs.items():
                f.attrs[k] = v
            f.attrs["complete"] = np.int64(1)
        except Exception as e:  # noqa: BLE001
            err = f"{label}: write failed: {_oserror_text(e)}"
    try:
        f.close()
    except Exception as e:  # noqa: BLE001
        err = err or f"{label}: closing {tmp} failed: {_oserror_text(e)}"
    return err


def _write_h5(comm, tmp: Path, slabs: list, root_attrs: dict, mode: str, label: str) -> None:
    """Write every slab and the root attributes (``complete`` last) to ``tmp``; raise
    CheckpointError on every rank on any failure."""
    import h5py

    for s in slabs:
        s.attrs["checksum"] = _global_hash(comm, s.local, s.offset)
    err = None
    if mode == "mpio":
        f = None
        try:
            f = h5py.File(tmp, "w", driver="mpio", comm=comm)
        except Exception as e:  # noqa: BLE001
            err = f"{label}: cannot create {tmp}: {_oserror_text(e)}"
        _agree(comm, err)
        try:
            dsets = []
            for s in slabs:  # metadata: collective, identical on every rank
                d = f.create_dataset(s.name, shape=s.shape, dtype=s.local.dtype)
                for k, v in s.attrs.items():
                    d.attrs[k] = v
                dsets.append(d)
            for s, d in zip(slabs, dsets):  # raw data: independent
                _write_slab(d, s.offset, s.local)
        except Exception as e:  # noqa: BLE001
            err = f"{label}: write failed: {_oserror_text(e)}"
        errs = comm.allgather(err)
        err = next((e for e in errs if e), None)
        _agree(comm, _seal_h5(f, root_attrs, err, label, tmp))
        return
    # root: rank 0 gathers every dataset and writes it
    f = None
    if comm.rank == 0:
        try:
            f = h5py.File(tmp, "w")
        except Exception as e:  # noqa: BLE001
            err = f"{label}: cannot create {tmp}: {_oserror_text(e)}"
    err = comm.bcast(err, root=0)
    if err is not None:
        raise CheckpointError(err)
    for s in slabs:
        parts = comm.gather((s.offset, s.local), root=0) if comm.size > 1 else [(s.offset, s.local)]
        if comm.rank == 0 and err is None:
            try:
                d = f.create_dataset(s.name, shape=s.shape, dtype=s.local.dtype)
                for k, v in s.attrs.items():
                    d.attrs[k] = v
                for off, arr in parts:
                    _write_slab(d, off, arr)
            except Exception as e:  # noqa: BLE001
                err = f"{label}: write failed: {_oserror_text(e)}"
    if comm.rank == 0:
        err = _seal_h5(f, root_attrs, err, label, tmp)
    err = comm.bcast(err, root=0)
    if err is not None:
        raise CheckpointError(err)


def _fsync(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def list_checkpoints(folder) -> list[Path]:
    """checkpoint_<step>.h5 files in ``folder``, oldest (lowest step) first (no verification)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = []
    for p in folder.iterdir():
        m = NAME_RE.match(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    return [p for _, p in sorted(found)]


def latest_checkpoint(folder) -> Path | None:
    """The checkpoint with the highest step in ``folder`` (not verified: see load_latest)."""
    cps = list_checkpoints(folder)
    return cps[-1] if cps else None


def _prune(folder: Path, keep: int, current: Path) -> None:
    """Rank 0: delete all but the newest ``keep`` checkpoints (never ``current``) and stale
    temporaries of interrupted writes."""
    cps = [p for p in list_checkpoints(folder) if p != current]
    for p in cps[: max(len(cps) - (keep - 1), 0)]:
        try:
            p.unlink()
            log.info("checkpoint: removed %s (keep %d)", p.name, keep)
        except OSError as e:
            log.warning("checkpoint: could not remove old %s: %s", p, _oserror_text(e))
    for p in folder.glob(f"{TMP_PREFIX}*{TMP_SUFFIX}"):
        try:
            p.unlink()
            log.info("checkpoint: removed the temporary file %s of an interrupted write", p.name)
        except OSError:
            pass


def write_checkpoint(folder, state: State, meta: dict | None = None, keep: int = 2,
                     extra: dict[str, fem.Function] | None = None) -> Path:
    """Write ``state`` (every field, the mesh and facet tags, step, t, S0), the named
    ``extra`` Functions (on state.mesh, Lagrange degree 1 or 2, scalar or vector) and the
    JSON-serialisable ``meta`` (rank 0's copy; numpy scalars/arrays are converted) to
    ``folder/checkpoint_<state.step:08d>.h5`` atomically, then delete all but the newest
    ``keep`` checkpoints.  Collective; returns the path on every rank; raises
    CheckpointError on every rank (the earlier checkpoints are then untouched)."""
    comm = state.comm
    folder = Path(folder)
    t0 = time.perf_counter()
    final = folder / f"checkpoint_{int(state.step):08d}.h5"
    label = f"checkpoint {final}"
    err, meta_json, extra = None, None, dict(extra or {})
    try:
        if not (isinstance(keep, int) and keep >= 1):
            raise ValueError(f"keep = {keep!r} must be an integer >= 1")
        if comm.rank == 0:
            meta_json = json.dumps({} if meta is None else meta, default=_json_default, sort_keys=True)
            if not isinstance(json.loads(meta_json), dict):
                raise TypeError("meta must be a dict")
        for n, f in extra.items():
            if not isinstance(n, str) or not re.fullmatch(r"[A-Za-z0-9_.\-]+", n):
                raise ValueError(f"extra name {n!r} must be a non-empty string of letters, digits, _ . -")
            if n in STATE_FIELDS:
                raise ValueError(f"extra name {n!r} clashes with a State field")
            if not isinstance(f, fem.Function):
                raise TypeError(f"extra[{n!r}] is a {type(f).__name__}, not a dolfinx Function")
    except (TypeError, ValueError) as e:
        err = f"{label}: {e}"
    errs = comm.allgather(err)
    err = next((e for e in errs if e), None)
    if err is not None:
        raise CheckpointError(err)
    meta_json = comm.bcast(meta_json, root=0)
    mode = _io_mode(comm)

    tmp = None
    if comm.rank == 0:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f"{TMP_PREFIX}{int(state.step):08d}.{uuid.uuid4().hex[:12]}{TMP_SUFFIX}"
        except OSError as e:
            err = f"{label}: cannot create the folder: {_oserror_text(e)}"
    err, tmp = comm.bcast((err, tmp), root=0)
    if err is not None:
        raise CheckpointError(err)

    try:
        node_key, n_keys = _node_keys(state.mesh)
        mesh_slabs, info = _mesh_slabs(state.mesh, state.facet_tags, node_key, n_keys)
        field_slabs, fields = _field_slabs(state, extra, node_key, n_keys)
    except CheckpointError as e:  # raised on every rank alike (same meshes/spaces)
        raise CheckpointError(f"{label}: {e}") from None
    root = {"format": FORMAT, "version": np.int64(VERSION), "step": np.int64(state.step),
            "t": np.float64(state.t), "S0": np.float64(state.S0), "degree": np.int64(state.degree),
            "gdim": np.int64(info["gdim"]), "tdim": np.int64(info["tdim"]), "cell_type": info["cell_type"],
            "n_nodes": np.int64(info["n_nodes"]), "written_ranks": np.int64(comm.size),
            "dolfinx_version": dolfinx.__version__, "created": np.float64(time.time()),
            "meta": meta_json, "fields": json.dumps(fields, sort_keys=True),
            "facet_tags_name": info["facet_tags_name"]}
    try:
        _write_h5(comm, tmp, mesh_slabs + field_slabs, root, mode, label)
        err = None
        if comm.rank == 0:
            try:
                _fsync(tmp)
                os.replace(tmp, final)
                _fsync(folder, directory=True)
            except OSError as e:
                err = f"{label}: could not commit {tmp.name}: {_oserror_text(e)}"
        _agree(comm, comm.bcast(err, root=0))
    except CheckpointError:
        if comm.rank == 0:
            try:
                tmp.unlink(missing_ok=True)
            except OSError as e:
                log.warning("checkpoint: could not remove the temporary file %s: %s", tmp, _oserror_text(e))
        comm.barrier()
        raise
    if comm.rank == 0:
        _prune(folder, keep, final)
        try:
            size = final.stat().st_size
        except OSError:
            size = 0
        log.info("checkpoint: wrote %s (step %d, t = %.6g, %.1f MB, %s I/O on %d rank%s) in %.2f s",
                 final.name, state.step, state.t, size / 1e6, mode, comm.size, "s" if comm.size > 1 else "",
                 time.perf_counter() - t0)
    comm.barrier()
    return final


# ---------------------------------------------------------------- reading
class _Reader:
    """Header (rank 0, serial open) and verified even row slabs of each dataset."""

    def __init__(self, comm, path):
        import h5py

        self.comm, self.path = comm, Path(path)
        self.label = f"checkpoint {self.path}"
        self.mode = _io_mode(comm)
        header, err = None, None
        f = None
        if comm.rank == 0:
            try:
                if not self.path.is_file():
                    raise CheckpointError("no such file")
                f = h5py.File(self.path, "r")
                header = self._header(f)
            except CheckpointCorrupt as e:
                err = _Bad(f"{self.label}: {e}")
            except CheckpointError as e:
                err = f"{self.label}: {e}"
            except Exception as e:  # noqa: BLE001  (truncated / not HDF5: OSError without errno)
                err = _unreadable(self.label, e)
            if err is not None or self.mode == "mpio":
                if f is not None:
                    try:
                        f.close()
                    except Exception:  # noqa: BLE001
                        pass
                f = None
        err, header = comm.bcast((err, header), root=0)
        _agree(comm, err)
        self.header = header
        self.f = f
        if self.mode == "mpio":
            try:
                self.f = h5py.File(self.path, "r", driver="mpio", comm=comm)
            except Exception as e:  # noqa: BLE001
                err = _unreadable(self.label, e)
            _agree(comm, err)

    def _header(self, f) -> dict:
        a = f.attrs
        if a.get("format") != FORMAT:
            raise CheckpointCorrupt(f"not a {FORMAT} file (format = {a.get('format')!r})")
        if int(a.get("version", -1)) != VERSION:
            raise CheckpointError(f"format version {a.get('version')} (this code reads {VERSION})")
        if int(a.get("complete", 0)) != 1:
            raise CheckpointCorrupt("incomplete (the 'complete' flag is missing: the write was interrupted)")
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in a.items()}
        datasets = {}

        def visit(name, obj):
            if hasattr(obj, "shape") and hasattr(obj, "dtype"):
                datasets[name] = {"shape": tuple(int(s) for s in obj.shape), "dtype": obj.dtype.str,
                                  "attrs": {k: (v.item() if isinstance(v, np.generic) else v)
                                            for k, v in obj.attrs.items()}}

        f.visititems(visit)
        attrs["meta"] = json.loads(attrs["meta"])
        attrs["fields"] = json.loads(attrs["fields"])
        need = ["mesh/x", "mesh/cells"] + [f"fields/{n}" for n in attrs["fields"]]
        missing = [n for n in need if n not in datasets]
        if missing:
            raise CheckpointCorrupt(f"datasets missing: {', '.join(missing)}")
        return {"attrs": attrs, "datasets": datasets}

    def has(self, name) -> bool:
        return name in self.header["datasets"]

    def chunk(self, name) -> tuple[int, np.ndarray]:
        """(first row, rows) of this rank's even slab of ``name``, checksum verified."""
        comm = self.comm
        info = self.header["datasets"][name]
        n = info["shape"][0]
        start, stop = n * comm.rank // comm.size, n * (comm.rank + 1) // comm.size
        err, arr = None, None
        if self.mode == "mpio":
            try:
                arr = self.f[name][start:stop]
            except Exception as e:  # noqa: BLE001
                err = _Bad(f"{self.label}: dataset {name} unreadable: {_oserror_text(e)}")
        else:
            parts = None
            if comm.rank == 0:
                try:
                    d = self.f[name]
                    parts = [d[n * r // comm.size: n * (r + 1) // comm.size] for r in range(comm.size)]
                except Exception as e:  # noqa: BLE001
                    err = _Bad(f"{self.label}: dataset {name} unreadable: {_oserror_text(e)}")
                    parts = [None] * comm.size
            arr = comm.scatter(parts, root=0) if comm.size > 1 else parts[0]
            err = comm.bcast(err, root=0)
        _agree(comm, err)
        got = _global_hash(comm, arr, start)
        if got != info["attrs"].get("checksum"):
            raise CheckpointCorrupt(f"{self.label}: dataset {name} is corrupt (checksum {got}, "
                                  f"stored {info['attrs'].get('checksum')})")
        return start, arr

    def close(self):
        if self.f is not None:
            try:
                self.f.close()
            except Exception:  # noqa: BLE001
                pass
            self.f = None


def _read_mesh(rd: _Reader):
    comm = rd.comm
    a = rd.header["attrs"]
    gdim, tdim, cell = int(a["gdim"]), int(a["tdim"]), str(a["cell_type"])
    _, x = rd.chunk("mesh/x")
    _, cells = rd.chunk("mesh/cells")
    domain = ufl.Mesh(ufl.VectorElement("Lagrange", ufl.Cell(cell, geometric_dimension=gdim), 1))
    err = None
    try:
        mesh = dolfinx.mesh.create_mesh(comm, np.ascontiguousarray(cells, dtype=np.int64),
                                        np.ascontiguousarray(x, dtype=np.float64), domain,
                                        ghost_mode=dolfinx.mesh.GhostMode.shared_facet)
    except Exception as e:  # noqa: BLE001
        err = _Bad(f"{rd.label}: the mesh could not be rebuilt: {e}")
    _agree(comm, err)
    n_cells = mesh.topology.index_map(tdim).size_global
    if n_cells != rd.header["datasets"]["mesh/cells"]["shape"][0]:
        raise CheckpointCorrupt(f"{rd.label}: rebuilt mesh has {n_cells} cells, the file "
                              f"{rd.header['datasets']['mesh/cells']['shape'][0]}")
    ft = None
    if rd.has("mesh/facets"):
        _, ents = rd.chunk("mesh/facets")
        _, vals = rd.chunk("mesh/facet_values")
        fdim = tdim - 1
        loc_ents, loc_vals = dolfinx.cpp.io.distribute_entity_data(
            mesh._mesh, fdim, np.ascontiguousarray(ents, dtype=np.int64),
            np.ascontiguousarray(vals, dtype=np.int32))
        mesh.topology.create_connectivity(fdim, tdim)
        adj = dolfinx.cpp.graph.AdjacencyList_int32(loc_ents)
        ft = dolfinx.mesh.meshtags_from_entities(mesh, fdim, adj, loc_vals.astype(np.int32))
        ft.name = str(a.get("facet_tags_name") or "Facet tags")
    return mesh, ft


def _box_diameter(mesh) -> float:
    x = mesh.geometry.x[:, : mesh.geometry.dim]
    lo = x.min(axis=0) if len(x) else np.full(x.shape[1], np.inf)
    hi = x.max(axis=0) if len(x) else np.full(x.shape[1], -np.inf)
    glo, ghi = np.empty_like(lo), np.empty_like(hi)
    mesh.comm.Allreduce(np.ascontiguousarray(lo), glo, op=MPI.MIN)
    mesh.comm.Allreduce(np.ascontiguousarray(hi), ghi, op=MPI.MAX)
    return float(np.linalg.norm(ghi - glo))


def _fill(rd: _Reader, V, group: str, funcs: list) -> None:
    """Place the stored values of ``funcs`` [(name, Function on V)] from nodes group ``group``."""
    comm, mesh = rd.comm, V.mesh
    gdim = mesh.geometry.dim
    n_nodes = int(rd.header["attrs"]["n_nodes"])
    node_key = np.asarray(mesh.geometry.input_global_indices, dtype=np.int64)
    n_own = V.dofmap.index_map.size_local
    bs = V.dofmap.index_map_bs
    keys = _dof_keys(V, node_key, n_nodes)[:n_own]
    _, fkeys = rd.chunk(f"nodes/{group}/keys")
    _, fco = rd.chunk(f"nodes/{group}/coords")
    cols = [fco]
    for name, _ in funcs:
        _, v = rd.chunk(f"fields/{name}")
        cols.append(v.reshape(len(v), -1))
    payload = np.hstack(cols) if len(cols) > 1 else fco
    got, found, dup = _fetch(comm, keys, fkeys.astype(np.int64), payload.astype(np.float64, copy=False))
    err = None
    if dup:
        err = _Bad(f"{rd.label}: nodes group {group} has duplicate dof keys")
    elif not found.all():
        err = _Bad(f"{rd.label}: {int((~found).sum())} dofs of {V.ufl_element()} not found in the "
               f"checkpoint (the mesh does not match the stored dofs)")
    _agree(comm, err)
    tol = COORD_TOL * _box_diameter(mesh)
    new_co = V.tabulate_dof_coordinates()[:n_own, :gdim]
    dev = float(np.abs(got[:, :gdim] - new_co).max()) if n_own else 0.0
    dev = comm.allreduce(dev, op=MPI.MAX)
    if not dev <= tol:
        raise CheckpointCorrupt(f"{rd.label}: dof coordinates of {V.ufl_element()} differ from the "
                              f"stored ones by {dev:.3g} > {tol:.3g}")
    c = gdim
    for name, f in funcs:
        f.x.array[: n_own * bs] = got[:, c:c + bs].ravel()
        f.x.scatter_forward()
        c += bs


def restore_state(path, comm=MPI.COMM_WORLD, degree: int | None = None, velocity_degree: int | None = None):
    """The State stored in checkpoint ``path``, rebuilt on its own mesh on ``comm`` (any
    number of ranks), with t, step and S0 set.  ``degree`` and ``velocity_degree``
    (mesh.degree, mesh.velocity_degree of the run) must match the stored ones when given.
    Returns (State, meta, extra): meta the dict given to write_checkpoint, extra the named
    Functions (on State.V / Vp / Vu when their element matches, else on a new Lagrange
    space).  ``state.extras["checkpoint"]`` holds the path,
    step, t and the number of ranks it was written on.  Collective."""
    rd = _Reader(comm, path)
    try:
        a = rd.header["attrs"]
        stored = int(a["degree"])
        if degree is not None and int(degree) != stored:
            raise CheckpointError(f"{rd.label}: written with mesh.degree = {stored}, asked for {degree}")
        fields = a["fields"]
        missing = [n for n in STATE_FIELDS if n not in fields]
        if missing:
            raise CheckpointCorrupt(f"{rd.label}: State fields missing: {', '.join(missing)}")
        stored_u = int(fields["u"]["degree"])
        if velocity_degree is not None and int(velocity_degree) != stored_u:
            raise CheckpointError(f"{rd.label}: written with mesh.velocity_degree = {stored_u}, "
                                  f"asked for {velocity_degree}")
        mesh, ft = _read_mesh(rd)
        state = State.on_mesh(mesh, ft, stored, stored_u)
        spaces = {(stored, 1): state.V, (1, 1): state.Vp, (stored_u, mesh.geometry.dim): state.Vu}
        extra = {}
        todo = {}  # (id(V), group) -> (V, [(name, f)])
        for name, d in sorted(fields.items()):
            deg, bs = int(d["degree"]), int(d["bs"])
            if d["role"] == "state":
                f = getattr(state, name)
            else:
                V = spaces.get((deg, bs))
                if V is None:
                    V = spaces[(deg, bs)] = (fem.FunctionSpace(mesh, ("Lagrange", deg)) if bs == 1 else
                                             fem.VectorFunctionSpace(mesh, ("Lagrange", deg), dim=bs))
                f = extra[name] = fem.Function(V, name=name)
            if _space_info(f.function_space) != (deg, bs):
                raise CheckpointError(f"{rd.label}: field {name!r} was stored as P{deg} (block size {bs}), "
                                      f"the restored space is {f.function_space.ufl_element()}")
            V = f.function_space
            todo.setdefault((id(V), d["nodes"]), (V, []))[1].append((name, f))
        for (_, group), (V, funcs) in todo.items():
            _fill(rd, V, group, funcs)
        state.t, state.step, state.S0 = float(a["t"]), int(a["step"]), float(a["S0"])
        state.extras["checkpoint"] = {"path": str(rd.path), "step": state.step, "t": state.t,
                                      "written_ranks": int(a["written_ranks"])}
        meta = a["meta"]
    finally:
        rd.close()
    return state, meta, extra


def checkpoint_info(path, comm=MPI.COMM_WORLD) -> dict:
    """Header of a checkpoint (step, t, S0, degree, meta, fields, written_ranks, ...) without
    reading the mesh or fields; checks format and the complete flag (not the checksums).
    Collective."""
    rd = _Reader(comm, path)
    try:
        return dict(rd.header["attrs"])
    finally:
        rd.close()


def load_latest(folder, comm=MPI.COMM_WORLD, degree: int | None = None,
                quarantine: bool = True, velocity_degree: int | None = None) -> Restored | None:
    """Restore the newest checkpoint in ``folder`` that verifies; None when there is none.

    A newer checkpoint that is corrupt (:class:`CheckpointCorrupt`: truncated, checksum
    mismatch, incomplete, ...) is logged with the reason and, with ``quarantine``, renamed
    to ``<name>.corrupt`` (rank 0) so it leaves the rotation; then the previous one is
    tried.  Other errors (a ``degree`` or ``velocity_degree`` that does not match, an
    unknown format version, a permission error) are raised at once.  Raises CheckpointCorrupt listing every reason
    when all are corrupt.  Returns Restored(state, meta, extra, path, skipped).  Collective."""
    cps = comm.bcast(list_checkpoints(folder) if comm.rank == 0 else None, root=0)
    skipped = []
    for path in reversed(cps):
        try:
            state, meta, extra = restore_state(path, comm, degree, velocity_degree)
        except CheckpointCorrupt as e:
            skipped.append((path, str(e)))
            if comm.rank == 0:
                log.warning("checkpoint: %s cannot be used (%s); falling back to the previous one", path.name, e)
                if quarantine:
                    try:
                        os.replace(path, path.with_name(path.name + ".corrupt"))
                        log.warning("checkpoint: renamed %s to %s.corrupt", path.name, path.name)
                    except OSError as e2:
                        log.warning("checkpoint: could not rename %s aside: %s", path, _oserror_text(e2))
            comm.barrier()
            continue
        if comm.rank == 0:
            log.info("checkpoint: restored %s (step %d, t = %.6g)%s", path.name, state.step, state.t,
                     f" after skipping {len(skipped)} newer" if skipped else "")
        return Restored(state, meta, extra, path, skipped)
    if skipped:
        raise CheckpointCorrupt("no usable checkpoint in {}: {}".format(
            folder, "; ".join(f"{p.name}: {r}" for p, r in skipped)))
    return None
