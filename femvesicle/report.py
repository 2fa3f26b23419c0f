"""``femvesicle report RUN_DIR``: one self-contained HTML page per run (docs/report.md).

API
    :func:`write_report` (run_dir, out=None, snapshots=4) -> Path
        Writes ``RUN_DIR/report.html`` (or ``out``) and returns its path. The page holds the
        run's status, the regime with its evidence (femvesicle.regimes.classify), θ(t), the
        energies and the conservation drifts against t, the membrane at a few output times
        coloured by c, the conservation and energy checks, the timings from run.log, the
        output folder's size and the resolved configuration. Every picture is a base64 PNG
        inside the page (``<img src="data:image/png;base64,...">``): the file can be mailed
        or archived alone. The page has no script and no external reference.
    :func:`report_command` (run_dir, out=None) -> int
        The command line: writes the report, prints its path, returns 0; prints one message
        to stderr and returns 2 when ``run_dir`` is not a run folder.

Reading the run needs no dolfinx objects: diagnostics.csv with femvesicle.analysis.read_csv
(a tolerant reader when the last line is being written), the fields series fields.h5,
fields_001.h5, ... with h5py (read-only, without HDF5 file locking, so a running solver
is not disturbed), and checkpoints/ for the newest state of a running run. An HDF5 file
that the solver still holds open is usually unreadable as a whole (its metadata is not
flushed); the page then says so and shows the steps of the closed files and, if there is
one, the newest checkpoint. Every section is built on its own: a failure (a missing
file, a classifier error, no renderer) shows its error text in that section and the rest
of the page is still written.

Pictures
    2D: the φ = 0 curve of the P1 field (marching triangles: each triangle with a sign
    change of φ contributes the segment between the two cut points of its edges, c
    interpolated linearly at them), a polyline coloured by c ∈ [−1, 1] (l_o blue, l_d
    red), the same axes for all times. 3D: the φ = 0 surface (VTK's contour of the P1 field
    on the tetrahedra, c interpolated onto it) rendered off screen with pyvista, seen
    obliquely from the vorticity side (−y) so that the shear plane x–z faces the reader.
"""
from __future__ import annotations

import base64
import csv
import datetime as _dt
import html
import io
import math
import os
import re
import sys
import tomllib
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["write_report", "report_command", "FieldStep", "field_steps", "load_step",
           "membrane_segments_2d", "run_status", "log_summary", "read_table"]

N_SNAPSHOTS = 4
CMAP = "coolwarm"  # c = −1 (l_o) blue, c = +1 (l_d) red
STALE_SECONDS = 3600.0  # a running run's status mentions a kill after this long without a row
ENERGY_TOL = 1e-10  # E_total counts as non-increasing when no increase exceeds this × max|E_total|
ENERGY_COLUMNS = ("E_bend", "E_surf", "E_line", "E_area", "E_kin")
_TS = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) (DEBUG|INFO|WARNING|ERROR|CRITICAL) (.*)$")


# ================================================================ reading the run
def read_table(run_dir: Path) -> tuple[dict[str, np.ndarray], list[str]]:
    """diagnostics.csv as columns (femvesicle.analysis.read_csv) and notes. A last line without its
    newline (being written) or a row that does not parse is dropped, with a note."""
    path = Path(run_dir) / "diagnostics.csv"
    if not path.is_file():
        return {}, ["no diagnostics.csv"]
    text = path.read_text(errors="replace")
    if text and text.endswith("\n"):
        try:
            from femvesicle.analysis import read_csv

            return {k: np.asarray(v, dtype=float) for k, v in read_csv(path).items()}, []
        except Exception:  # noqa: BLE001 - fall back to the tolerant reader below
            pass
    notes = []
    lines = text.splitlines()
    if text and not text.endswith("\n") and lines:
        lines = lines[:-1]
        notes.append("the last line of diagnostics.csv is being written: left out")
    rows = list(csv.reader(lines))
    if not rows:
        return {}, notes + ["diagnostics.csv is empty"]
    head, good = rows[0], []
    for i, r in enumerate(rows[1:], start=2):
        try:
            if len(r) != len(head):
                raise ValueError(f"{len(r)} fields, header has {len(head)}")
            good.append([float(v) for v in r])
        except ValueError as e:
            notes.append(f"diagnostics.csv line {i} left out ({e})")
    a = np.array(good, dtype=float).reshape(len(good), len(head))
    return {k: a[:, j] for j, k in enumerate(head)}, notes


def read_config(run_dir: Path) -> tuple[dict, str]:
    """(config.toml as a dict, its text); ({}, "") when absent."""
    p = Path(run_dir) / "config.toml"
    if not p.is_file():
        return {}, ""
    text = p.read_text()
    return tomllib.loads(text), text


def _parse_ts(date: str, ms: str) -> _dt.datetime:
    return _dt.datetime.strptime(date, "%Y-%m-%d %H:%M:%S").replace(microsecond=int(ms) * 1000)


@dataclass
class LogSummary:
    first: _dt.datetime | None = None
    last: _dt.datetime | None = None
    sessions: list[str] = field(default_factory=list)  # the start / resume lines
    ranks: list[int] = field(default_factory=list)  # ranks per session
    adaptive: list[str] = field(default_factory=list)  # "adaptive dt: N steps accepted, M rejected"
    accepted: int | None = None
    rejected: int | None = None
    mesh: list[str] = field(default_factory=list)
    checkpoints: int = 0
    remeshes: int = 0
    problems: list[str] = field(default_factory=list)  # WARNING / ERROR lines
    last_session: list[str] = field(default_factory=list)  # message texts since the last start
    # per session: [start, ready (set-up done: the "t = 0" or "resume: diagnostics.csv" line), last line]
    spans: list[list] = field(default_factory=list)

    @property
    def wall(self) -> float | None:
        return (self.last - self.first).total_seconds() if self.first and self.last else None

    def stepping(self) -> float | None:
        """Wall seconds after the set-up of each session (sum over the sessions)."""
        got = [(e - r).total_seconds() for _, r, e in self.spans if r is not None]
        return sum(got) if got else None

    def extend_to(self, ts: _dt.datetime) -> None:
        """A running run writes run.log only now and then: its clock runs to ``ts`` (the last
        write of diagnostics.csv)."""
        if self.last is not None and ts > self.last:
            self.last = ts
            if self.spans:
                self.spans[-1][2] = ts


def log_summary(run_dir: Path) -> LogSummary:
    """The facts of run.log: timestamps, sessions (start and resumes) and their ranks,
    adaptive Δt counters, mesh lines, checkpoints, re-meshes, warnings and errors."""
    s = LogSummary()
    p = Path(run_dir) / "run.log"
    if not p.is_file():
        return s
    for line in p.read_text(errors="replace").splitlines():
        m = _TS.match(line)
        if not m:
            continue
        date, ms, level, msg = m.groups()
        try:
            ts = _parse_ts(date, ms)
        except ValueError:
            continue
        s.first = s.first or ts
        s.last = ts
        if msg.startswith("femvesicle run: ") or msg.startswith("femvesicle run --resume "):
            s.sessions.append(msg)
            s.last_session = []
            s.spans.append([ts, None, ts])
            r = re.findall(r"(\d+) rank\(s\)", msg)  # a resume: "... continuing on N rank(s)"
            if r:
                s.ranks.append(int(r[-1]))
        if s.spans:
            s.spans[-1][2] = ts
            if s.spans[-1][1] is None and (msg.startswith("t = 0:") or msg.startswith("resume: diagnostics.csv")):
                s.spans[-1][1] = ts
        s.last_session.append(f"{level} {msg}")
        m2 = re.match(r"adaptive dt: (\d+) steps accepted, (\d+) rejected", msg)
        if m2:
            s.adaptive.append(msg)
            s.accepted, s.rejected = int(m2.group(1)), int(m2.group(2))  # cumulative (restored on resume)
        if msg.startswith("mesh: "):
            s.mesh.append(msg)
        if msg.startswith("checkpoint: wrote"):
            s.checkpoints += 1
        if msg.startswith("remesh"):
            s.remeshes += 1
        if level in ("WARNING", "ERROR", "CRITICAL"):
            s.problems.append(f"{date} {level} {msg}")
    return s


@dataclass
class RunStatus:
    state: str  # "finished", "running", "stopped", "failed", "unknown"
    text: str
    t_last: float = math.nan
    t_end: float = math.nan


def _age(path: Path) -> str:
    try:
        sec = max(0.0, _dt.datetime.now().timestamp() - path.stat().st_mtime)
    except OSError:
        return ""
    return f"{sec:.0f} s" if sec < 120 else (f"{sec / 60:.0f} min" if sec < 7200 else f"{sec / 3600:.1f} h")


def run_status(run_dir: Path, table: dict, cfg: dict, log: LogSummary) -> RunStatus:
    """Finished ("done" line after the last start), stopped (signal), failed (error line), or
    running: no "done" line yet. The last row's t and time.t_end are given with it."""
    t = table.get("t", np.array([]))
    t_last = float(t[-1]) if len(t) else math.nan
    try:
        t_end = float(cfg.get("time", {}).get("t_end", math.nan))
    except (TypeError, ValueError):
        t_end = math.nan
    of = f" of t_end = {t_end:g}" if math.isfinite(t_end) else ""
    row = f"last row t = {t_last:.6g}" if len(t) else "no row yet"
    sess = log.last_session
    done = [m for m in sess if m.startswith("INFO done:")]
    if done:
        return RunStatus("finished", f"finished ({row}{of}; {done[-1][5:]})", t_last, t_end)
    sig = [m for m in sess if "received: stopping" in m]
    if sig:
        return RunStatus("stopped", f"stopped by a signal ({row}{of}): {sig[-1].split(' ', 1)[1]} — "
                         f"continue with femvesicle run --resume", t_last, t_end)
    err = [m for m in sess if re.match(r"ERROR step \d+ failed", m)]
    if err:
        return RunStatus("failed", f"failed ({row}{of}): {err[-1].split(' ', 1)[1]}", t_last, t_end)
    if not log.sessions and not len(t):
        return RunStatus("unknown", "unknown: no run.log and no row", t_last, t_end)
    csv_path = Path(run_dir) / "diagnostics.csv"
    age = _age(csv_path)
    text = f"running ({row}{of}; no 'done' line in run.log yet" + (
        f"; diagnostics.csv last written {age} ago" if age else "") + ")"
    try:
        mtime = csv_path.stat().st_mtime
        log.extend_to(_dt.datetime.fromtimestamp(mtime))
        if _dt.datetime.now().timestamp() - mtime > STALE_SECONDS:
            text += (" — if no process is running it any more, it was killed without a trace: "
                     "femvesicle run --resume continues it from its newest checkpoint")
    except OSError:
        pass
    return RunStatus("running", text, t_last, t_end)


# ---------------------------------------------------------------- fields
@dataclass
class FieldStep:
    """One stored state: an output time of the fields series or a checkpoint."""
    t: float
    path: Path  # the .h5 file
    key: str | None  # the time key under Function/<name>/ (None: a checkpoint)
    source: str  # file name shown on the page

    @property
    def label(self) -> str:
        return f"t = {self.t:.4g}" + (" (checkpoint)" if self.key is None else "")


def _h5(path: Path):
    import h5py

    try:
        return h5py.File(path, "r", locking=False)
    except TypeError:  # h5py < 3.5
        return h5py.File(path, "r")


def _field_files(run_dir: Path) -> list[Path]:
    """fields.h5, fields_001.h5, ... in series order (the .h5 of each .xdmf, or a lone .h5)."""
    found = {}
    for p in list(run_dir.glob("fields*.h5")) + list(run_dir.glob("fields*.xdmf")):
        m = re.fullmatch(r"fields(?:_(\d{3,}))?\.(?:h5|xdmf)", p.name)
        if m:
            k = int(m.group(1)) if m.group(1) else 0
            found[k] = p.with_suffix(".h5")
    return [found[k] for k in sorted(found)]


def _key_time(key: str) -> float:
    return float(key.replace("_", "."))


def field_steps(run_dir: Path) -> tuple[list[FieldStep], list[str]]:
    """Every readable (phi and c present) output step of the fields series, in time order
    (a time written twice, as after a resume, is taken from the later file), then the newest
    complete checkpoint if it is later than the last of them; and notes on what was not
    readable."""
    run_dir = Path(run_dir)
    steps: dict[float, FieldStep] = {}
    notes = []
    for p in _field_files(run_dir):
        if not p.is_file():
            notes.append(f"{p.name}: missing")
            continue
        try:
            with _h5(p) as f:
                if "Mesh" not in f or "Function" not in f:
                    raise KeyError("no Mesh or Function group")
                fn = f["Function"]
                keys = set(fn["phi"].keys()) & set(fn["c"].keys())
                for k in keys:
                    try:
                        steps[_key_time(k)] = FieldStep(_key_time(k), p, k, p.name)
                    except ValueError:
                        pass
        except Exception as e:  # noqa: BLE001
            notes.append(f"{p.name}: not readable ({_one_line(e)}); an HDF5 file still open in the solver "
                         "(the current one of a running run) becomes readable when it is closed")
    out = [steps[t] for t in sorted(steps)]
    ck = _latest_checkpoint(run_dir, notes)
    if ck is not None and (not out or ck.t > out[-1].t * (1 + 1e-12) + 1e-14):
        out.append(ck)
    return out, notes


def _latest_checkpoint(run_dir: Path, notes: list[str]) -> FieldStep | None:
    folder = run_dir / "checkpoints"
    for p in sorted(folder.glob("checkpoint_*.h5"), reverse=True) if folder.is_dir() else []:
        try:
            with _h5(p) as f:
                if int(f.attrs.get("complete", 0)) != 1 or "fields/phi" not in f or "fields/c" not in f:
                    raise ValueError("incomplete")
                return FieldStep(float(f.attrs["t"]), p, None, f"checkpoints/{p.name}")
        except Exception as e:  # noqa: BLE001
            notes.append(f"checkpoints/{p.name}: not readable ({_one_line(e)})")
    return None


def load_step(step: FieldStep) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x (n, gdim), cells (m, tdim+1) vertex indices, phi (n,), c (n,)) of one step; P1
    vertex values. A checkpoint's fields are mapped from its node keys to the vertices."""
    with _h5(step.path) as f:
        if step.key is not None:
            x = np.asarray(f["Mesh/mesh/geometry"][...], dtype=float)
            cells = np.asarray(f["Mesh/mesh/topology"][...], dtype=np.int64)
            phi = np.asarray(f[f"Function/phi/{step.key}"][...], dtype=float).reshape(len(x), -1)[:, 0]
            c = np.asarray(f[f"Function/c/{step.key}"][...], dtype=float).reshape(len(x), -1)[:, 0]
        else:
            x = np.asarray(f["mesh/x"][...], dtype=float)
            cells = np.asarray(f["mesh/cells"][...], dtype=np.int64)
            n = int(f.attrs.get("n_nodes", len(x)))
            vals = {}
            for name in ("phi", "c"):
                d = f[f"fields/{name}"]
                keys = np.asarray(f[f"nodes/{d.attrs['nodes']}/keys"][...], dtype=np.int64)
                v = np.full(len(x), np.nan)
                vert = keys % (n + 1) == 0  # a vertex's key is a·n + a
                v[keys[vert] // (n + 1)] = np.asarray(d[...], dtype=float)[vert, 0]
                vals[name] = v
            phi, c = vals["phi"], vals["c"]
    gdim = x.shape[1]
    tdim = 2 if gdim == 2 else (3 if cells.shape[1] >= 4 else 2)
    return x, cells[:, :tdim + 1], phi, c


def membrane_segments_2d(x, cells, phi, c) -> tuple[np.ndarray, np.ndarray]:
    """The φ = 0 curve of a P1 field on triangles: (segments (k, 2, 2), c at their ends
    (k, 2)). A vertex with φ ≥ 0 counts as outside; each triangle with both signs has
    exactly two cut edges, the cut point of edge (a, b) is at s = φ_a/(φ_a − φ_b)."""
    tri = np.asarray(cells)[:, :3]
    P = phi[tri]
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(c[tri]), axis=1)
    neg = P < 0
    k = neg.sum(axis=1)
    sel = ok & ((k == 1) | (k == 2))
    tri, P, neg = tri[sel], P[sel], neg[sel]
    if not len(tri):
        return np.zeros((0, 2, 2)), np.zeros((0, 2))
    X, C = x[tri][:, :, :2], c[tri]
    pts, cv, cut = [], [], []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        cut.append(neg[:, i] != neg[:, j])
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(cut[-1], P[:, i] / (P[:, i] - P[:, j]), 0.0)
        pts.append(X[:, i] + s[:, None] * (X[:, j] - X[:, i]))
        cv.append(C[:, i] + s * (C[:, j] - C[:, i]))
    cut, pts, cv = np.stack(cut, 1), np.stack(pts, 1), np.stack(cv, 1)
    order = np.argsort(~cut, axis=1, kind="stable")[:, :2]  # the two cut edges
    rows = np.arange(len(tri))[:, None]
    return pts[rows, order], cv[rows, order]


# ================================================================ pictures
def _fig(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _png_fig(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight", facecolor="white")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _png_array(img: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img[..., :3]).astype(np.uint8)).save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _finite_xy(t, y):
    m = np.isfinite(t) & np.isfinite(y)
    return t[m], y[m]


def _theta_png(d) -> str | None:
    t, th = d.get("t"), d.get("theta_deg")
    if t is None or th is None or not np.any(np.isfinite(th)):
        return None
    from femvesicle.analysis import unwrap_axis_deg, unwrap_deg

    ld = d.get("ld_angle_deg")
    two = ld is not None and np.any(np.isfinite(ld))
    fig = _fig(11 if two else 7.5, 3.2)
    ax = fig.add_subplot(121 if two else 111)
    tt, yy = _finite_xy(t, th)
    ax.plot(tt, yy, ".-", ms=3, lw=1.2, color="C0", label="θ")
    uw = unwrap_axis_deg(yy)
    if len(uw) and np.nanmax(np.abs(uw - yy)) > 1.0:
        ax.plot(tt, uw, "-", lw=1.0, color="C3", label="θ unwrapped")
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("t")
    ax.set_ylabel("θ (deg)")
    ax.set_title("θ: long axis from the flow direction x", fontsize=10)
    ax.grid(alpha=0.3)
    if two:
        ax2 = fig.add_subplot(122)
        tl, yl = _finite_xy(t, ld)
        ax2.plot(tl, unwrap_deg(yl), ".-", ms=3, lw=1.1, color="C2")
        ax2.set_xlabel("t")
        ax2.set_ylabel("deg (unwrapped)")
        ax2.set_title("angle of the l_d centroid about the vesicle centroid", fontsize=10)
        ax2.grid(alpha=0.3)
    return _png_fig(fig)


def _energy_png(d) -> str | None:
    t = d.get("t")
    if t is None or not len(t):
        return None
    fig = _fig(10, 3.4)
    ax1, ax2 = fig.add_subplot(121), fig.add_subplot(122)
    if "E_total" in d:
        ax1.plot(*_finite_xy(t, d["E_total"]), ".-", ms=3, color="k")
    ax1.set_title("E_total")
    ax1.set_xlabel("t")
    ax1.grid(alpha=0.3)
    ax1.ticklabel_format(useOffset=False, axis="y")
    series = {}
    for name in ENERGY_COLUMNS:
        if name in d:
            tt, yy = _finite_xy(t, d[name])
            m = yy > 0
            if np.any(m):
                series[name] = (tt[m], yy[m])
    floor = max((y.max() for _, y in series.values()), default=0.0) * 1e-9  # round-off terms left out
    tiny = []
    for i, name in enumerate(ENERGY_COLUMNS):
        if name in series:
            tt, yy = series[name]
            if yy.max() < floor:
                tiny.append(name)
            else:
                ax2.plot(tt, yy, ".-", ms=2, lw=1.1, color=f"C{i}", label=name)
    if len(series) > len(tiny):
        ax2.set_yscale("log")
        ax2.legend(fontsize=8, loc="best")
    title = "energy terms (positive values, log scale)"
    if tiny:
        title += f"\nnot drawn, below 1e-9 of the largest: {', '.join(tiny)}"
    ax2.set_title(title, fontsize=10)
    ax2.set_xlabel("t")
    ax2.grid(alpha=0.3, which="both")
    return _png_fig(fig)


def _drift_png(d) -> str | None:
    t = d.get("t")
    if t is None or len(t) < 2:
        return None
    fig = _fig(7.5, 3.0)
    ax = fig.add_subplot(111)
    for i, name in enumerate(("volume", "area", "a_ld")):
        if name in d and np.isfinite(d[name][0]) and d[name][0] != 0:
            ax.plot(*_finite_xy(t, d[name] / d[name][0] - 1.0), ".-", ms=3, lw=1.1, color=f"C{i}",
                    label=f"{name}/{name}₀ − 1")
    ax.axhline(0.0, color="grey", lw=0.6)
    ax.set_xlabel("t")
    ax.set_title("conservation: relative drift from the first row")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _png_fig(fig)


def _pick(steps: list[FieldStep], n: int) -> list[FieldStep]:
    if len(steps) <= n:
        return list(steps)
    idx = np.unique(np.round(np.linspace(0, len(steps) - 1, n)).astype(int))
    return [steps[i] for i in idx]


def _membrane_2d_png(loaded) -> str:
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    segs = [(s, membrane_segments_2d(*data)) for s, data in loaded]
    allp = np.concatenate([g.reshape(-1, 2) for _, (g, _) in segs if len(g)] or [np.zeros((0, 2))])
    if len(allp):
        lo, hi = allp.min(0), allp.max(0)
        pad = 0.08 * max(hi - lo) + 1e-9
        lo, hi = lo - pad, hi + pad
    n = len(segs)
    fig = _fig(3.3 * n + 0.9, 3.6)
    norm = Normalize(-1.0, 1.0)
    lc = None
    for i, (s, (g, cv)) in enumerate(segs):
        ax = fig.add_subplot(1, n, i + 1)
        if len(g):
            lc = LineCollection(g, array=cv.mean(axis=1), cmap=CMAP, norm=norm, linewidths=3.0,
                                capstyle="round")
            ax.add_collection(lc)
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
        else:
            ax.text(0.5, 0.5, "no φ = 0 curve", ha="center", va="center", transform=ax.transAxes)
        ax.set_aspect("equal")
        ax.set_title(s.label, fontsize=10)
        ax.grid(alpha=0.25)
        ax.tick_params(labelsize=7)
    if lc is not None:
        cb = fig.colorbar(lc, ax=fig.axes, fraction=0.025, pad=0.02)
        cb.set_label("c  (−1 l_o, +1 l_d)")
    return _png_fig(fig)


def _membrane_3d_png(loaded) -> str:
    """Each time rendered alone by pyvista (the surface and an axes widget, no VTK text or
    scalar bar: with dolfinx loaded, VTK's scalar bar aborts the process in std::regex),
    then the frames, their titles and the colour bar put together by matplotlib."""
    import pyvista as pv
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    pv.OFF_SCREEN = True
    isos = []
    for s, (x, cells, phi, c) in loaded:
        m = len(cells)
        conn = np.hstack([np.full((m, 1), 4, dtype=np.int64), cells[:, :4]]).ravel()
        grid = pv.UnstructuredGrid(conn, np.full(m, pv.CellType.TETRA, dtype=np.uint8), x)
        grid.point_data["phi"] = np.nan_to_num(phi, nan=1.0)
        grid.point_data["c"] = np.nan_to_num(c, nan=0.0)
        iso = grid.contour([0.0], scalars="phi")
        isos.append((s, iso if iso.n_points else None))
    b = np.array([iso.bounds for _, iso in isos if iso is not None], dtype=float).reshape(-1, 6)
    box = ([b[:, 0].min(), b[:, 1].max(), b[:, 2].min(), b[:, 3].max(), b[:, 4].min(), b[:, 5].max()]
           if len(b) else None)
    frames = []
    for s, iso in isos:
        if iso is None:
            frames.append((s, None))
            continue
        p = pv.Plotter(off_screen=True, window_size=(420, 420))
        try:
            p.set_background("white")
            p.add_mesh(iso, scalars="c", cmap=CMAP, clim=[-1.0, 1.0], show_scalar_bar=False,
                       smooth_shading=True)
            p.add_axes(color="black", line_width=3, viewport=(0.0, 0.0, 0.3, 0.3))
            p.view_xz()
            p.reset_camera(bounds=box)
            cam = p.renderer.camera
            cam.Elevation(20.0)  # VTK's relative rotations (pyvista's are absolute properties)
            cam.Azimuth(-25.0)
            cam.OrthogonalizeViewUp()
            cam.Zoom(1.15)
            frames.append((s, p.screenshot(return_img=True)))
        finally:
            p.close()
    n = len(frames)
    fig = _fig(3.3 * n + 0.9, 3.6)
    for i, (s, img) in enumerate(frames):
        ax = fig.add_subplot(1, n, i + 1)
        if img is None:
            ax.text(0.5, 0.5, "no φ = 0 surface", ha="center", va="center", transform=ax.transAxes)
        else:
            ax.imshow(img)
        ax.set_title(s.label, fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
    cb = fig.colorbar(ScalarMappable(norm=Normalize(-1.0, 1.0), cmap=CMAP), ax=fig.axes, fraction=0.025, pad=0.02)
    cb.set_label("c  (−1 l_o, +1 l_d)")
    return _png_fig(fig)


# ================================================================ HTML helpers
def _e(s) -> str:
    return html.escape(str(s))


def _one_line(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}".replace("\n", " ")[:400]


def _fmt(x, spec=".4g") -> str:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return _e(x)
    return "—" if not math.isfinite(x) else format(x, spec)


def _img(b64: str, alt: str) -> str:
    return f'<img class="pic" alt="{_e(alt)}" src="data:image/png;base64,{b64}">'


def _error(where: str, e: BaseException) -> str:
    tb = "".join(traceback.format_exception(type(e), e, e.__traceback__)[-3:])
    return (f'<p class="error">{_e(where)} failed: {_e(_one_line(e))}</p>'
            f"<details><summary>traceback</summary><pre>{_e(tb)}</pre></details>")


def _table(rows, head=None, cls="kv") -> str:
    h = "".join(f"<th>{_e(c)}</th>" for c in head) if head else ""
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}">' + (f"<thead><tr>{h}</tr></thead>" if h else "") + f"<tbody>{body}</tbody></table>"


def _size(nbytes: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB"):
        if nbytes < 1000 or unit == "TB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.3g} {unit}"
        nbytes /= 1000
    return ""


def _duration(sec: float | None) -> str:
    if sec is None or not math.isfinite(sec):
        return "—"
    h, rem = divmod(sec, 3600)
    m, s = divmod(rem, 60)
    return (f"{int(h)} h {int(m):02d} min {s:04.1f} s" if h else f"{int(m)} min {s:04.1f} s" if m
            else f"{s:.1f} s")


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:0 auto;max-width:1150px;
padding:0 18px 40px;color:#222;background:#fff;line-height:1.4}
h1{font-size:1.5em;margin:18px 0 4px}
h2{font-size:1.2em;border-bottom:1px solid #ccc;margin-top:28px;padding-bottom:3px}
h3{font-size:1.0em;margin:14px 0 4px}
.sub{color:#555;font-size:.9em} nav a{margin-right:12px;font-size:.9em}
.badge{display:inline-block;padding:2px 9px;border-radius:10px;color:#fff;font-weight:600;font-size:.9em}
.finished{background:#2e7d32}.running{background:#1565c0}.stopped{background:#ef6c00}
.failed,.unknown{background:#c62828}
table{border-collapse:collapse;font-size:.88em;margin:4px 0 8px}
td,th{border:1px solid #ddd;padding:2px 8px;text-align:left;vertical-align:top}
th{background:#f3f3f3} table.kv td:first-child{color:#444;white-space:nowrap}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.grid{display:flex;flex-wrap:wrap;gap:10px 18px;align-items:flex-start}
.grid table{margin:0} .grid h3{margin:0 0 2px}
img.pic{max-width:100%;height:auto;display:block;margin:6px 0;border:1px solid #eee}
.error{color:#b71c1c;font-weight:600} .note{color:#6d4c00} .ok{color:#2e7d32;font-weight:600}
.bad{color:#b71c1c;font-weight:600} pre{background:#f7f7f7;padding:8px;overflow-x:auto;font-size:.85em}
ul.ev li{margin:1px 0}
"""


# ================================================================ sections
def _section_regime(run_dir: Path) -> tuple[str, str]:
    """(HTML, one-line summary)."""
    try:
        from femvesicle.regimes import classify, format_classification

        c = classify(run_dir)
    except Exception as e:  # noqa: BLE001
        return _error("femvesicle.regimes.classify", e), f"classification failed ({_one_line(e)})"
    name = getattr(c, "name", "")
    undecided = bool(getattr(c, "undecided", False))
    rows = [("regime", f"<b>{_e(c.regime)}</b>" + (f" — {_e(name)}" if name and name != c.regime else "")),
            ("confidence", _fmt(getattr(c, "confidence", math.nan), ".2f"))]
    if undecided:
        rows.append(("undecided", f'<span class="note">{_e(getattr(c, "reason", ""))}</span>'))
    if getattr(c, "rule", ""):
        rows.append(("rule", _e(c.rule)))
    w = getattr(c, "window", None)
    if w is not None:
        try:
            rows.append(("window", f"t ∈ [{_fmt(w[0])}, {_fmt(w[1])}]"))
        except (TypeError, IndexError):
            pass
    rows.append(("vesicle", f"{'multi' if getattr(c, 'multicomponent', False) else 'single'}-component, "
                            f"dim {_e(getattr(c, 'dim', '?') or '?')}"))
    ev = getattr(c, "evidence", []) or []
    out = _table(rows) + "<h3>evidence</h3>" + (
        '<ul class="ev">' + "".join(f"<li>{_e(x)}</li>" for x in ev) + "</ul>" if ev else "<p>none given</p>")
    try:
        out += ("<details><summary>femvesicle classify output</summary>"
                f"<pre>{_e(format_classification(c))}</pre></details>")
    except Exception as e:  # noqa: BLE001
        out += _error("format_classification", e)
    summary = (f"undecided: {getattr(c, 'reason', '')}" if undecided
               else f"{c.regime} ({name}), confidence {_fmt(getattr(c, 'confidence', math.nan), '.2f')}")
    return out, summary


def _section_series(d) -> str:
    if not d or not len(d.get("t", [])):
        return "<p class='note'>no rows yet</p>"
    out = []
    for title, fn in (("θ(t)", _theta_png), ("energies", _energy_png), ("conservation", _drift_png)):
        try:
            b64 = fn(d)
        except Exception as e:  # noqa: BLE001
            out.append(_error(f"the {title} plot", e))
            continue
        if b64 is None:
            out.append(f"<p class='note'>{_e(title)}: nothing to plot"
                       + (" (θ is undefined: the shape is isotropic in the shear plane)" if title == "θ(t)" else "")
                       + "</p>")
        else:
            out.append(_img(b64, title))
    return "\n".join(out)


def _section_membrane(run_dir: Path, dim: int | None, n: int) -> str:
    try:
        steps, notes = field_steps(run_dir)
    except Exception as e:  # noqa: BLE001
        return _error("reading the field files", e)
    out = []
    loaded = []
    for s in _pick(steps, n):
        try:
            loaded.append((s, load_step(s)))
        except Exception as e:  # noqa: BLE001
            notes.append(f"{s.source} {s.label}: not readable ({_one_line(e)})")
    if loaded:
        gdim = loaded[0][1][0].shape[1]
        dim = dim or gdim
        try:
            if dim == 2:
                b64 = _membrane_2d_png(loaded)
                how = "the φ = 0 curve coloured by c"
            else:
                b64 = _membrane_3d_png(loaded)
                how = "the φ = 0 surface coloured by c, seen from −y (vorticity side), x to the right, z up"
            srcs = list(dict.fromkeys(s.source for s, _ in loaded))
            out.append(f"<p>{_e(how)}; {len(loaded)} of {len(steps)} stored steps: "
                       f"{_e(', '.join(s.label for s, _ in loaded))} (from {_e(', '.join(srcs))}).</p>")
            out.append(_img(b64, "membrane coloured by c"))
        except Exception as e:  # noqa: BLE001
            out.append(_error("drawing the membrane", e))
    else:
        out.append("<p class='note'>no readable field step: no picture of the membrane</p>")
    if notes:
        out.append("<ul>" + "".join(f"<li class='note'>{_e(x)}</li>" for x in notes) + "</ul>")
    return "\n".join(out)


def _drift(d, name):
    x = d.get(name)
    if x is None or len(x) < 2 or not np.isfinite(x[0]):
        return None
    rest = x[1:]
    if x[0] != 0:
        r = np.abs(rest / x[0] - 1.0)
        kind = "relative"
    else:
        r = np.abs(rest - x[0])
        kind = "absolute (x₀ = 0)"
    if not np.any(np.isfinite(r)):
        return None
    i = int(np.nanargmax(r))
    return float(r[i]), float(d["t"][1 + i]), kind, float(x[0]), float(x[-1])


def _section_checks(d, cfg) -> str:
    t = d.get("t", np.array([]))
    rows = [("rows", f"{len(t)}" + (f" (t = {_fmt(t[0])} … {_fmt(t[-1])})" if len(t) else ""))]
    trows = []
    for name in ("volume", "area", "a_ld"):
        r = _drift(d, name)
        if r is None:
            trows.append((name, "—", "—", "—", "—"))
        else:
            trows.append((name, f"{_fmt(r[3], '.6g')}", f"{_fmt(r[4], '.6g')}",
                          f"{r[0]:.3e}" + ("" if r[2] == "relative" else f" ({_e(r[2])})"), _fmt(r[1])))
    v = d.get("reduced_volume")
    if v is not None and np.any(np.isfinite(v)):
        rows.append(("reduced volume", f"{_fmt(np.nanmin(v), '.5g')} … {_fmt(np.nanmax(v), '.5g')} "
                                       f"(first {_fmt(v[0], '.5g')}, last {_fmt(v[-1], '.5g')})"))
    flow = cfg.get("physics", {}).get("flow")
    E = d.get("E_total")
    if E is None or len(E) < 2:
        rows.append(("E_total non-increasing", "— (fewer than 2 rows)"))
    elif flow == "shear":
        rows.append(("E_total non-increasing", "not checked: the shear flow does work on the vesicle "
                                               "(physics.flow = shear)"))
    elif flow is None:
        rows.append(("E_total non-increasing", "not checked: physics.flow unknown (no config.toml)"))
    else:
        dE = np.diff(E)
        scale = float(np.nanmax(np.abs(E))) or 1.0
        i = int(np.nanargmax(dE)) if np.any(np.isfinite(dE)) else 0
        inc = float(dE[i]) if len(dE) else math.nan
        ok = np.all(np.isfinite(dE)) and inc <= ENERGY_TOL * scale
        word = "<span class='ok'>yes</span>" if ok else "<span class='bad'>no</span>"
        what = "largest increase" if inc > 0 else "no increase; the smallest decrease"
        rows.append(("E_total non-increasing", f"{word} (physics.flow = {_e(flow)}): {what} "
                     f"ΔE = {inc:.3e} ({inc / scale:.2e} of max|E_total|) between t = {_fmt(t[i])} and "
                     f"{_fmt(t[i + 1])}; tolerance {ENERGY_TOL:g}·max|E_total|"))
    bad = [k for k, x in d.items() if k in ("t", "volume", "area", "a_ld", "E_total", "reduced_volume")
           and not np.all(np.isfinite(x))]
    rows.append(("non-finite values", "<span class='ok'>none</span>" if not bad else
                 f"<span class='bad'>in {_e(', '.join(bad))}</span>"))
    return (_table(trows, head=("quantity", "first row", "last row", "max |x/x₀ − 1| after the first row",
                                "at t"), cls="num") + _table(rows))


def _section_timings(run_dir: Path, log: LogSummary, d, cfg, out_path: Path, status: RunStatus) -> str:
    rows = []
    t = d.get("t", np.array([]))
    wall = log.wall
    running = status.state == "running"
    rows.append(("wall time", f"{_duration(wall)} (first to last timestamp of run.log"
                 + (f": {log.first:%Y-%m-%d %H:%M:%S} → {log.last:%Y-%m-%d %H:%M:%S}" if log.first else "")
                 + ("; a running run: to the last write of diagnostics.csv" if running else "") + ")"))
    stepping = log.stepping()
    if stepping is not None and wall:
        rows.append(("set-up / time stepping", f"{_duration(wall - stepping)} / {_duration(stepping)}"))
    if log.sessions:
        rows.append(("sessions", f"{len(log.sessions)} (a start and {len(log.sessions) - 1} resume(s))"
                     if len(log.sessions) > 1 else "1"))
    if log.ranks:
        rows.append(("MPI ranks", ", ".join(str(r) for r in log.ranks)))
    steps = None
    if log.accepted is not None:
        steps = log.accepted
        rows.append(("steps", f"{log.accepted} accepted, {log.rejected} rejected (adaptive Δt"
                     + (", at the last 'adaptive dt' line of run.log" if running else "") + ")"))
    else:
        dt = cfg.get("time", {}).get("dt")
        if isinstance(dt, (int, float)) and not isinstance(dt, bool) and dt > 0 and len(t):
            steps = int(round((t[-1] - t[0]) / dt))
            rows.append(("steps", f"≈ {steps} (fixed Δt = {dt:g}, t = {_fmt(t[0])} … {_fmt(t[-1])})"))
        elif dt is not None:
            rows.append(("steps", f"— (Δt = {_e(dt)}; run.log has no 'adaptive dt' line"
                         + (" yet: it is written at the end" if running else "") + ")"))
    if steps and stepping:
        rows.append(("wall time per step", f"{stepping / steps:.3g} s (time stepping only)"))
    if len(t) > 1 and stepping:
        rows.append(("simulated time per hour of wall time", _fmt((t[-1] - t[0]) / stepping * 3600)))
    for m in log.mesh:
        rows.append(("mesh", _e(m[6:])))
    if log.checkpoints:
        rows.append(("checkpoints written", str(log.checkpoints)))
    if log.remeshes:
        rows.append(("re-mesh log lines", str(log.remeshes)))
    if not log.sessions:
        rows.append(("run.log", "absent or without timestamped lines"))
    # the folder
    files, total = [], 0
    for p in sorted(run_dir.rglob("*")):
        if p.is_file() and p.resolve() != out_path.resolve() and not p.name.startswith(".report-"):
            try:
                sz = p.stat().st_size
            except OSError:
                continue
            total += sz
            files.append((_e(p.relative_to(run_dir)), f"<span class='num'>{_size(sz)}</span>"))
    rows.append(("output folder", f"{_size(total)} in {len(files)} files (without this report)"))
    out = _table(rows)
    out += "<details><summary>files</summary>" + _table(files, head=("file", "size")) + "</details>"
    if log.problems:
        shown = log.problems[-20:]
        out += (f"<h3>warnings and errors in run.log ({len(log.problems)})</h3><pre>"
                + _e("\n".join(shown)) + "</pre>")
    return out


def _section_config(cfg: dict, text: str) -> str:
    if not cfg:
        return "<p class='note'>no config.toml</p>"
    tables = []
    for sec, kv in cfg.items():
        if isinstance(kv, dict):
            rows = [(_e(k), f"<code>{_e(_toml_value(v))}</code>") for k, v in kv.items()]
            tables.append(f"<div><h3>[{_e(sec)}]</h3>{_table(rows)}</div>")
        else:
            tables.append(f"<div>{_table([(_e(sec), _e(_toml_value(kv)))])}</div>")
    return (f'<div class="grid">{"".join(tables)}</div>'
            f"<details><summary>config.toml</summary><pre>{_e(text)}</pre></details>")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


# ================================================================ the page
def write_report(run_dir, out=None, snapshots: int = N_SNAPSHOTS) -> Path:
    """Write the report of the run folder ``run_dir`` to ``out`` (default
    ``run_dir/report.html``; written to a temporary file and renamed) and return its path."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"no run folder {run_dir}")
    out_path = Path(out) if out is not None else run_dir / "report.html"
    errors = []
    try:
        cfg, cfg_text = read_config(run_dir)
    except Exception as e:  # noqa: BLE001
        cfg, cfg_text = {}, ""
        errors.append(_error("reading config.toml", e))
    try:
        d, tnotes = read_table(run_dir)
    except Exception as e:  # noqa: BLE001
        d, tnotes = {}, []
        errors.append(_error("reading diagnostics.csv", e))
    try:
        log = log_summary(run_dir)
    except Exception as e:  # noqa: BLE001
        log = LogSummary()
        errors.append(_error("reading run.log", e))
    status = run_status(run_dir, d, cfg, log)
    dim = cfg.get("mesh", {}).get("dim")
    phys = cfg.get("physics", {})

    def guarded(label, fn, *args):
        try:
            return fn(*args)
        except Exception as e:  # noqa: BLE001
            return _error(label, e)

    regime_html, regime_line = _section_regime(run_dir) if d else (
        "<p class='note'>no diagnostics rows: nothing to classify</p>", "no rows")
    membrane = guarded("the membrane section", _section_membrane, run_dir, dim, snapshots)
    series = guarded("the time series", _section_series, d)
    checks = guarded("the checks", _section_checks, d, cfg)
    timings = guarded("the timings", _section_timings, run_dir, log, d, cfg, out_path, status)
    config = guarded("the configuration", _section_config, cfg, cfg_text)

    t = d.get("t", np.array([]))
    summary = [("status", f'<span class="badge {status.state}">{_e(status.state)}</span> {_e(status.text)}'),
               ("regime", _e(regime_line)),
               ("run", f"dim {_e(dim or '?')}, flow {_e(phys.get('flow', '?'))}, boundary "
                       f"{_e(phys.get('boundary', '?'))}, coupling {_e(cfg.get('solver', {}).get('coupling', '?'))}"
                       f", {len(t)} rows")]
    if tnotes:
        summary.append(("notes", "<br>".join(_e(x) for x in tnotes)))
    now = _dt.datetime.now().strftime("%Y-%m-%d %H:%M:%S")
    try:
        from femvesicle import __version__ as version
    except Exception:  # noqa: BLE001
        version = "?"
    name = run_dir.resolve().name
    sections = [("regime", "Regime", regime_html), ("series", "θ(t), energies, conservation", series),
                ("membrane", "The membrane, coloured by c", membrane),
                ("checks", "Conservation and energy checks", checks),
                ("timings", "Timings and output", timings), ("config", "Configuration (resolved)", config)]
    page = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        f"<title>femvesicle report: {_e(name)}</title><style>{_CSS}</style></head><body>",
        f"<h1>femvesicle report: {_e(name)}</h1>",
        f'<p class="sub">{_e(run_dir.resolve())} — written {now} by femvesicle {_e(version)}'
        f" (<code>femvesicle report</code>)</p>",
        "<nav>" + "".join(f'<a href="#{k}">{_e(h)}</a>' for k, h, _ in sections) + "</nav>",
        _table(summary), *errors,
    ]
    for k, h, body in sections:
        page.append(f'<section id="{k}"><h2>{_e(h)}</h2>\n{body}\n</section>')
    page.append("</body></html>\n")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_name(f".report-{os.getpid()}-{out_path.name}")
    tmp.write_text("\n".join(page), encoding="utf-8")
    os.replace(tmp, out_path)
    return out_path


def report_command(run_dir, out=None) -> int:
    """``femvesicle report RUN_DIR``: write the report, print its path; 0 on success, 2 when
    RUN_DIR is not a run folder (no config.toml, diagnostics.csv or run.log)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir() or not any((run_dir / f).exists() for f in ("config.toml", "diagnostics.csv",
                                                                        "run.log")):
        print(f"femvesicle report: {run_dir} is not a run folder (no config.toml, diagnostics.csv or run.log)",
              file=sys.stderr)
        return 2
    try:
        path = write_report(run_dir, out)
    except OSError as e:
        print(f"femvesicle report: cannot write the report: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":  # python -m femvesicle.report RUN_DIR [OUT]
    if not 2 <= len(sys.argv) <= 3:
        print("usage: python -m femvesicle.report RUN_DIR [OUT.html]", file=sys.stderr)
        sys.exit(2)
    sys.exit(report_command(sys.argv[1], sys.argv[2] if len(sys.argv) == 3 else None))
