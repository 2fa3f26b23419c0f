"""Run folder: resolved config, fields.xdmf (P1 vertex values, ParaView), diagnostics.csv, run.log.

The folder is checked (writable, not holding an earlier run unless overwrite)
on rank 0 before anything is written, and the verdict is broadcast so all ranks
fail together.  Rows are flushed as they are written, so a run that stops early
keeps everything it wrote.  Fields are written only when finite.
"""
from __future__ import annotations

import csv
import logging
import os
from pathlib import Path

import numpy as np
from dolfinx import fem, io

from femvesicle.diagnostics import COLUMNS

LOGGER_NAME = "femvesicle"
logger = logging.getLogger(LOGGER_NAME)

RUN_FILES = ("config.toml", "diagnostics.csv", "fields.xdmf", "fields.h5", "run.log")


class OutputError(RuntimeError):
    """The output folder cannot be used."""


def quiet_jit_logging() -> None:
    """Keep FFCx/cffi compiler chatter off the terminal. ffcx installs a root handler
    (basicConfig) and cffi lowers the root level on every JIT build, so the
    handler's own level is the one that holds."""
    root = logging.getLogger()
    if not root.handlers:
        logging.basicConfig()
    for h in root.handlers:
        h.setLevel(logging.WARNING)


def setup_logging(comm, quiet: bool = False, logfile: Path | None = None) -> logging.Logger:
    """One named logger, emitting on rank 0 only (other ranks: errors only)."""
    quiet_jit_logging()
    logger.handlers.clear()
    logger.propagate = False
    if comm.rank != 0:
        logger.setLevel(logging.ERROR)
        logger.addHandler(logging.NullHandler())
        return logger
    logger.setLevel(logging.INFO)
    h = logging.StreamHandler()
    h.setLevel(logging.WARNING if quiet else logging.INFO)
    h.setFormatter(logging.Formatter("[femvesicle] %(levelname)s %(message)s" if quiet
                                     else "[femvesicle] %(message)s"))
    logger.addHandler(h)
    if logfile is not None:
        fh = logging.FileHandler(logfile, mode="a")
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        logger.addHandler(fh)
    return logger


def check_output_dir(comm, out: Path, overwrite: bool) -> None:
    """Raise OutputError on every rank if ``out`` cannot hold this run. Writes nothing
    except creating the (empty) folder and removing a probe file; with ``overwrite``
    it removes an earlier run's files."""
    msg = None
    if comm.rank == 0:
        try:
            if out.exists() and not out.is_dir():
                raise OutputError(f"output folder {out} exists and is not a folder")
            old = [f for f in RUN_FILES if (out / f).exists()] + sorted(p.name for p in out.glob("fields_*.xdmf"))
            if old and not overwrite:
                raise OutputError(f"output folder {out} already holds a run ({', '.join(old)}); "
                                  f"choose another --out or pass --overwrite")
            out.mkdir(parents=True, exist_ok=True)
            probe = out / ".femvesicle-write-probe"
            probe.write_text("")
            probe.unlink()
            if overwrite:  # asked for: the earlier run's files go before this run logs anything
                for f in [*RUN_FILES, *(p.name for p in out.glob("fields_*.*"))]:
                    if (out / f).exists():
                        (out / f).unlink()
        except OutputError as e:
            msg = str(e)
        except OSError as e:
            msg = f"output folder {out} is not writable: {e.strerror or e}"
    msg = comm.bcast(msg, root=0)
    if msg:
        raise OutputError(msg)


class RunWriter:
    """Writes one run folder. Use as a context manager so files are closed on error."""

    def __init__(self, comm, out: Path, cfg, mesh, overwrite: bool = False, xdmf: bool = True):
        self.comm, self.out, self.cfg = comm, Path(out), cfg
        if comm.rank == 0:
            (self.out / "config.toml").write_text(cfg.to_toml())
            self._csv_file = open(self.out / "diagnostics.csv", "w", newline="")
            self._csv = csv.DictWriter(self._csv_file, fieldnames=COLUMNS)
            self._csv.writeheader()
            self._csv_file.flush()
        comm.barrier()
        self._xdmf = None
        self._want_xdmf = xdmf
        self._meshes = 0
        self._open_xdmf(mesh)

    def _open_xdmf(self, mesh) -> None:
        """fields.xdmf for the first mesh; fields_<k>.xdmf after the k-th re-mesh
        (an XDMF time series holds one mesh)."""
        if self._xdmf is not None:
            self._xdmf.close()
            self._xdmf = None
        if self._want_xdmf:
            name = "fields.xdmf" if self._meshes == 0 else f"fields_{self._meshes:03d}.xdmf"
            self._meshes += 1
            self._xdmf = io.XDMFFile(self.comm, str(self.out / name), "w")
            self._xdmf.write_mesh(mesh)
            self._Vu1 = fem.VectorFunctionSpace(mesh, ("Lagrange", 1))
            self._u1 = fem.Function(self._Vu1, name="u")
            self._V1 = None  # P1 scalar space for P2 fields, made on the first write
            self._p1 = {}  # name -> P1 output function

    def new_mesh(self, mesh) -> None:
        """Continue the field output on a new mesh (after re-meshing)."""
        self._open_xdmf(mesh)

    def write_row(self, row: dict) -> None:
        if self.comm.rank == 0:
            self._csv.writerow({k: row[k] for k in COLUMNS})
            self._csv_file.flush()
            os.fsync(self._csv_file.fileno())

    def _as_p1(self, name: str, f: fem.Function) -> fem.Function:
        """f itself if it is P1, else its P1 interpolant (vertex values) under the same name."""
        if f.function_space.ufl_element().degree() == 1:
            return f
        if self._V1 is None:
            self._V1 = fem.FunctionSpace(f.function_space.mesh, ("Lagrange", 1))
        out = self._p1.get(name)
        if out is None:
            out = self._p1[name] = fem.Function(self._V1, name=name)
        out.interpolate(f)
        return out

    def write_fields(self, state) -> None:
        """Write the fields as P1 (XDMF keeps only vertex values): P1 fields as they are,
        P2 scalars (``mesh.degree = 2``) and u interpolated P2 → P1."""
        if self._xdmf is None:
            return
        if not state.all_finite():
            raise FloatingPointError("refusing to write non-finite fields")
        for name, f in state.scalar_fields().items():
            self._xdmf.write_function(self._as_p1(name, f), state.t)
        self._u1.interpolate(state.u)
        self._xdmf.write_function(self._u1, state.t)

    def close(self) -> None:
        if self._xdmf is not None:
            self._xdmf.close()
            self._xdmf = None
        if self.comm.rank == 0 and getattr(self, "_csv_file", None):
            self._csv_file.close()
            self._csv_file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """diagnostics.csv as columns of floats."""
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return {k: np.array([float(r[k]) for r in rows]) for k in (rows[0] if rows else COLUMNS)}
