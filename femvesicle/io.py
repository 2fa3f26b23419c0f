"""Run folder: resolved config, fields.xdmf (P1 vertex values, ParaView), diagnostics.csv, run.log.

The folder is checked (writable, not holding an earlier run unless overwrite)
on rank 0 before anything is written, and the verdict is broadcast so all ranks
fail together.  Rows are flushed as they are written, so a run that stops early
keeps everything it wrote.  Fields are written only when finite.

The field series is one XDMF file per stretch: ``fields.xdmf``, then ``fields_001.xdmf``,
``fields_002.xdmf``, ... A new file starts after every re-mesh (an XDMF time series holds
one mesh) and after every checkpoint (:meth:`RunWriter.seal`): an HDF5 file that is open
when the process is killed is unreadable as a whole (measured: a SIGKILLed run's fields.h5
gave "bad object header version number"), so every file that a checkpoint counts is closed
for good, and a resumed run removes only the files begun after its checkpoint and goes on
in the next number (``resume``).
"""
from __future__ import annotations

import csv
import logging
import os
from pathlib import Path
from typing import NamedTuple

from dolfinx import fem, io

from femvesicle.analysis import read_csv  # noqa: F401  (re-exported: femvesicle.io.read_csv)
from femvesicle.diagnostics import COLUMNS

LOGGER_NAME = "femvesicle"
logger = logging.getLogger(LOGGER_NAME)

RUN_FILES = ("config.toml", "diagnostics.csv", "fields.xdmf", "fields.h5", "run.log")
CHECKPOINT_DIR = "checkpoints"


def fields_name(k: int) -> str:
    """The k-th field file of a run (k = 0, 1, ...): fields.xdmf, fields_001.xdmf, ..."""
    return "fields.xdmf" if k == 0 else f"fields_{k:03d}.xdmf"


def fields_index(name: str) -> int | None:
    """k of fields_name(k), None for another name."""
    import re

    if name == "fields.xdmf":
        return 0
    m = re.fullmatch(r"fields_(\d{3,})\.xdmf", name)
    return int(m.group(1)) if m else None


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


def check_output_dir(comm, out: Path, overwrite: bool, resume: bool = False) -> None:
    """Raise OutputError on every rank if ``out`` cannot hold this run. Writes nothing
    except creating the (empty) folder and removing a probe file; with ``overwrite``
    it removes an earlier run's files (and its checkpoints). With ``resume`` the folder
    must hold a run (its config.toml) and be writable; nothing is removed."""
    msg = None
    if comm.rank == 0:
        try:
            if out.exists() and not out.is_dir():
                raise OutputError(f"output folder {out} exists and is not a folder")
            if resume:
                if not (out / "config.toml").is_file():
                    raise OutputError(f"--resume {out}: not a run folder (no config.toml)")
                probe = out / ".femvesicle-write-probe"
                probe.write_text("")
                probe.unlink()
                raise _Done
            old = [f for f in RUN_FILES if (out / f).exists()] + sorted(p.name for p in out.glob("fields_*.xdmf"))
            if (out / CHECKPOINT_DIR).is_dir() and any((out / CHECKPOINT_DIR).iterdir()):
                old.append(CHECKPOINT_DIR + "/")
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
                ck = out / CHECKPOINT_DIR
                if ck.is_dir():
                    for p in ck.iterdir():
                        if p.is_file():
                            p.unlink()
        except _Done:
            pass
        except OutputError as e:
            msg = str(e)
        except OSError as e:
            msg = f"output folder {out} is not writable: {e.strerror or e}"
    msg = comm.bcast(msg, root=0)
    if msg:
        raise OutputError(msg)


class _Done(Exception):
    pass


class Resume(NamedTuple):
    """Where a resumed run's output continues: the rows of diagnostics.csv and the field files
    (fields_name(0 .. xdmf_files-1), all closed) that its checkpoint counts."""
    csv_rows: int
    xdmf_files: int


def _truncate_csv(path: Path, rows: int) -> int:
    """Keep the header and the first ``rows`` rows of a CSV written by RunWriter (atomically:
    a temporary file, then rename); returns the number of rows dropped. A missing or short
    file is an OutputError (the rows a checkpoint counts are gone). A file from an older
    version with fewer columns gets today's header, with NaN in the new columns."""
    if not path.is_file():
        raise OutputError(f"cannot resume: {path} is missing")
    with open(path, newline="") as fh:
        lines = fh.read().splitlines()  # csv.DictWriter ends lines with \r\n
    header = lines[0].split(",")
    body = [ln for ln in lines[1:] if ln.strip()]
    complete = [ln for ln in body if ln.count(",") == len(header) - 1]
    if len(body) < rows or len(complete[:rows]) < rows or body[:rows] != complete[:rows]:
        raise OutputError(f"cannot resume: {path} has {len(body)} rows, the checkpoint counts {rows}")
    kept = body[:rows]
    if header != list(COLUMNS):
        # written by an older version: its columns must all still exist; the new ones are
        # NaN in the old rows (the rows themselves are kept as they were)
        gone = [k for k in header if k not in COLUMNS]
        if gone:
            raise OutputError(f"cannot resume: {path} has columns this version does not write: {', '.join(gone)}")
        where = {k: i for i, k in enumerate(header)}
        kept = [",".join(v[where[k]] if k in where else "nan" for k in COLUMNS)
                for v in (ln.split(",") for ln in kept)]
        lines[0] = ",".join(COLUMNS)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as fh:
        fh.write("\r\n".join([lines[0], *kept]) + "\r\n")
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return len(body) - rows


class RunWriter:
    """Writes one run folder. Use as a context manager so files are closed on error.

    ``resume`` (a :class:`Resume`): continue an earlier run's folder: diagnostics.csv is cut
    back to ``csv_rows`` rows and appended to, the field files from number ``xdmf_files`` on
    (begun after the checkpoint) are removed and the series goes on in
    ``fields_name(xdmf_files)``; config.toml is rewritten (a resume may change keys such as
    time.t_end). ``dropped_rows``, ``removed_files``: what the resume took away."""

    def __init__(self, comm, out: Path, cfg, mesh=None, overwrite: bool = False, xdmf: bool = True,
                 resume: Resume | None = None):
        self.comm, self.out, self.cfg = comm, Path(out), cfg
        self.csv_rows = resume.csv_rows if resume is not None else 0
        self.files = resume.xdmf_files if resume is not None else 0  # field files begun so far
        self.dropped_rows, self.removed_files = 0, []
        err = None
        if comm.rank == 0:
            try:
                (self.out / "config.toml").write_text(cfg.to_toml())
                path = self.out / "diagnostics.csv"
                if resume is None:
                    self._csv_file = open(path, "w", newline="")
                    self._csv = csv.DictWriter(self._csv_file, fieldnames=COLUMNS)
                    self._csv.writeheader()
                else:
                    self.dropped_rows = _truncate_csv(path, resume.csv_rows)
                    for p in sorted(self.out.glob("fields*.xdmf")):
                        k = fields_index(p.name)
                        if k is not None and k >= resume.xdmf_files:
                            for q in (p, p.with_suffix(".h5")):
                                if q.exists():
                                    q.unlink()
                                    self.removed_files.append(q.name)
                    self._csv_file = open(path, "a", newline="")
                    self._csv = csv.DictWriter(self._csv_file, fieldnames=COLUMNS)
                self._csv_file.flush()
            except OutputError as e:
                err = str(e)
            except OSError as e:
                err = f"run folder {self.out}: {e.strerror or e}"
        err, self.dropped_rows, self.removed_files = comm.bcast((err, self.dropped_rows, self.removed_files), root=0)
        if err:
            raise OutputError(err)
        self._xdmf = None
        self._xdmf_mesh = None
        self._want_xdmf = xdmf
        if mesh is not None and resume is None:
            self._open_xdmf(mesh)

    def _open_xdmf(self, mesh) -> None:
        """The next field file, fields_name(self.files), for ``mesh``."""
        self._close_xdmf()
        if self._want_xdmf:
            name = fields_name(self.files)
            self.files += 1
            self._xdmf = io.XDMFFile(self.comm, str(self.out / name), "w")
            self._xdmf.write_mesh(mesh)
            self._xdmf_mesh = mesh
            self._Vu1 = fem.VectorFunctionSpace(mesh, ("Lagrange", 1))
            self._u1 = fem.Function(self._Vu1, name="u")
            self._V1 = None  # P1 scalar space for P2 fields, made on the first write
            self._p1 = {}  # name -> P1 output function

    def _close_xdmf(self) -> None:
        if self._xdmf is not None:
            self._xdmf.close()
            self._xdmf = None
            self._xdmf_mesh = None

    def new_mesh(self, mesh) -> None:
        """Continue the field output on a new mesh (after re-meshing): the current file is
        closed, the next one begins with the next write."""
        self._close_xdmf()

    def seal(self) -> int:
        """Close the current field file for good (before a checkpoint): the next write begins
        the next file. Returns the number of field files begun so far (all closed now)."""
        self._close_xdmf()
        return self.files

    def write_row(self, row: dict) -> None:
        if self.comm.rank == 0:
            self._csv.writerow({k: row[k] for k in COLUMNS})
            self._csv_file.flush()
            os.fsync(self._csv_file.fileno())
        self.csv_rows += 1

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
        if not self._want_xdmf:
            return
        if not state.all_finite():
            raise FloatingPointError("refusing to write non-finite fields")
        if self._xdmf is None or self._xdmf_mesh is not state.mesh:
            self._open_xdmf(state.mesh)
        for name, f in state.scalar_fields().items():
            self._xdmf.write_function(self._as_p1(name, f), state.t)
        self._u1.interpolate(state.u)
        self._xdmf.write_function(self._u1, state.t)

    def close(self) -> None:
        self._close_xdmf()
        if self.comm.rank == 0 and getattr(self, "_csv_file", None):
            self._csv_file.close()
            self._csv_file = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


