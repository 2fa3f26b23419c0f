"""Resumable parameter sweeps: ``femvesicle sweep SWEEP.toml --out DIR [--jobs N] [--mpi K]``
(docs/sweeps.md).

A sweep file names a base configuration, fixed overrides and the swept values::

    base = "configs/v3_small.toml"       # omitted: the built-in default (femvesicle run without CONFIG)
    [set]                                # the same for every point
    "time.t_end" = 40.0
    [grid]                               # the points: the Cartesian product of the lists
    "physics.kappa_B" = [0.25, 0.45, 0.65, 0.85]
    "physics.Ca" = [0.01, 0.02, 0.03, 0.05, 0.1, 1.0]
    # or, instead of [grid], an explicit list:
    # [[point]]
    # "physics.kappa_B" = 0.65
    # "physics.Ca" = 0.03

Every point is one run folder ``DIR/<name>`` named by its swept values (``kappa_B=0.65,Ca=0.03``),
run by ``femvesicle run`` in a subprocess (``--jobs`` side by side, ``--mpi K``: each under
``mpirun -n K``). Everything is checked before anything runs: the sweep file, every point's
configuration (``femvesicle.config.load``), and every existing run folder's config.toml against
the one the sweep would write now (a changed point is refused, not mixed in). A rerun skips the
finished points (diagnostics.csv reaches time.t_end and run.log says done), resumes the
interrupted ones from their checkpoint (``femvesicle run --resume``) or restarts them when they
had none, and does not retry failed ones unless ``--retry-failed``; ``--extend`` continues
points whose folders differ only in keys a resume may change (a longer time.t_end). The sweep sets
``output.checkpoint_every`` for every point (:func:`default_checkpoint_every`) unless the sweep
file or the base sets it.

Results: ``DIR/sweep.csv`` (:data:`RESULT_COLUMNS` after the swept keys), ``DIR/phase_diagram.png``
(:func:`plot_phase_diagram`), ``DIR/report.html`` (:func:`write_sweep_report`, the sweep page of
``femvesicle report SWEEP_DIR``); per point ``DIR/logs/<name>.log`` (the subprocess output) and
``DIR/logs/<name>.json`` (status, exit code, error).

Exit codes: 0 every selected point done; 2 refused before anything ran (bad sweep file, invalid
points, changed points, no mpirun); 3 some point failed (the others ran); 4 stopped by SIGINT,
SIGTERM or SIGUSR1 (forwarded to the running points as SIGUSR1: each writes a checkpoint and
stops; rerun the same command to continue).
"""
from __future__ import annotations

import argparse
import base64
import csv
import ctypes
import dataclasses
import fcntl
import hashlib
import html
import io
import itertools
import json
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from femvesicle import config as _config
from femvesicle.analysis import hysteresis_flips

TOP_KEYS = ("base", "set", "grid", "point")
KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\.[A-Za-z_][A-Za-z0-9_]*")
CHECKPOINT_KEY = "output.checkpoint_every"
#: checkpoints per point that the default output.checkpoint_every aims at (fixed Δt)
CHECKPOINTS_PER_RUN = 20
#: output.checkpoint_every with time.dt = "auto" (the number of steps is not known beforehand)
AUTO_CHECKPOINT_EVERY = 100
LOGS = "logs"
NAME_MAX = 200

#: the columns of sweep.csv after ``name`` and the swept keys
RESULT_COLUMNS = ("status", "regime", "regime_name", "confidence", "undecided", "undecided_reason",
                  "theta_mean_deg", "swing_amplitude_deg", "swing_period", "t_last", "t_end",
                  "E_bend", "E_line", "E_surf", "E_total", "wall_time_s", "action", "exit_code", "error")

EXIT_OK, EXIT_REFUSED, EXIT_FAILED, EXIT_INTERRUPTED = 0, 2, 3, 4


class SweepError(ValueError):
    """The sweep file or its points are invalid, or a point's run folder does not match it."""


# ---------------------------------------------------------------- the sweep file
@dataclass(frozen=True)
class Point:
    """One point: its swept values (as given), its folder name, the ``section.key=value``
    overrides of the base and the resolved configuration."""
    index: int
    params: dict[str, Any]
    name: str
    overrides: tuple[str, ...]
    cfg: Any = field(repr=False, compare=False)

    @property
    def config_toml(self) -> str:
        return self.cfg.to_toml()

    @property
    def t_end(self) -> float:
        return float(self.cfg.time.t_end)

    def value(self, key: str):
        """The resolved value of ``section.key`` in this point's configuration."""
        sec, k = key.split(".")
        return getattr(getattr(self.cfg, sec), k)


@dataclass(frozen=True)
class Sweep:
    path: Path
    base: Path  # the resolved base config file (the built-in default when omitted)
    fixed: dict[str, Any]  # [set]
    keys: tuple[str, ...]  # swept keys, in order: the parameter columns of sweep.csv
    points: tuple[Point, ...]
    text: str  # the sweep file
    checkpoint_note: str = ""


def toml_value(v) -> str:
    """``v`` as a TOML value (the right-hand side of a ``--set``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"{v!r} ({type(v).__name__}) is not a config value")


def name_value(v) -> str:
    """A value as it appears in a folder name: numbers in %.12g, lists joined by 'x'."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return f"{v:.12g}"
    if isinstance(v, (list, tuple)):
        return "x".join(name_value(x) for x in v)
    return str(v)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._+\-]", "_", text)


def point_name(params: dict[str, Any], short: dict[str, str]) -> str:
    """``kappa_B=0.65,Ca=0.03``: the swept keys (without the section unless two share a name)
    and values, filesystem-safe; a name longer than NAME_MAX is cut and ends in a hash."""
    name = ",".join(f"{_safe(short[k])}={_safe(name_value(v))}" for k, v in params.items())
    if len(name) > NAME_MAX:
        digest = hashlib.sha1(name.encode()).hexdigest()[:10]
        name = name[:NAME_MAX - 11] + "-" + digest
    return name


def _short_names(keys) -> dict[str, str]:
    last = [k.split(".")[1] for k in keys]
    return {k: (k if last.count(s) > 1 else s) for k, s in zip(keys, last)}


def _flatten(table: dict, where: str, errors: list[str]) -> dict[str, Any]:
    """``{"physics.Ca": v}`` from a table whose keys are quoted ``"section.key"`` or unquoted
    dotted keys (TOML nests those: ``{"physics": {"Ca": v}}``); checks the form and that the
    section and key exist."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            for k2, v2 in v.items():
                if isinstance(v2, dict):
                    errors.append(f"{where}: {k}.{k2}.{', '.join(v2)}: keys must be section.key (one dot)")
                else:
                    out[f"{k}.{k2}"] = v2
        else:
            out[k] = v
    good = {}
    for k, v in out.items():
        if not KEY_RE.fullmatch(k):
            errors.append(f"{where}: key {k!r} is not of the form section.key")
            continue
        sec, name = k.split(".")
        if sec not in _config.SECTIONS:
            errors.append(f"{where}: {k}: unknown config section [{sec}]; known: {', '.join(_config.SECTIONS)}")
            continue
        known = [f.name for f in dataclasses.fields(_config.SECTIONS[sec])]
        if name not in known:
            errors.append(f"{where}: {k}: unknown key in [{sec}]; known: {', '.join(known)}")
            continue
        good[k] = v
    return good


def default_checkpoint_every(cfg) -> int | None:
    """output.checkpoint_every the sweep sets when neither the sweep file nor the base does:
    about CHECKPOINTS_PER_RUN per run, on output steps (a multiple of output.every);
    AUTO_CHECKPOINT_EVERY steps with time.dt = "auto"; None for t_end = 0 (no step)."""
    t = cfg.time
    if t.t_end == 0:
        return None
    if t.auto:
        return AUTO_CHECKPOINT_EVERY
    n = max(1, math.ceil(t.t_end / t.dt - 1e-9))
    every = cfg.output.every
    return every * max(1, round(n / (CHECKPOINTS_PER_RUN * every)))


def _resolve_base(base, sweep_path: Path, errors: list[str]) -> Path | None:
    if base is None:
        return _config.DEFAULT_RUN
    if not isinstance(base, str):
        errors.append(f"base = {base!r} must be a path (a string)")
        return None
    p = Path(base)
    if p.is_absolute():
        tried = [p]
    else:  # the current folder, then the sweep file's folder and the folders above it
        here = sweep_path.resolve().parent
        tried = [Path.cwd() / p, *(d / p for d in (here, *here.parents))]
    for q in tried:
        if q.is_file():
            return q.resolve()
    errors.append(f"base = {base!r}: no such file (looked in the current folder and in the sweep file's folder "
                  f"and those above it: {', '.join(str(q) for q in tried[:3])}, ...)")
    return None


def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep file and every point's configuration; all errors are reported
    together in one SweepError. A relative ``base`` is looked up from the current folder, then
    from the sweep file's folder and each folder above it (configs/sweeps/x.toml with
    base = "configs/y.toml" finds the repository's configs/y.toml from anywhere)."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"sweep file {path} does not exist")
    text = path.read_text()
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"sweep file {path}: not valid TOML: {e}") from None
    errors: list[str] = []
    unknown = [k for k in doc if k not in TOP_KEYS]
    if unknown:
        errors.append(f"unknown top-level key(s) {', '.join(unknown)}; a sweep file has base, [set], [grid] "
                      f"or [[point]]")
    base = _resolve_base(doc.get("base"), path, errors)
    fixed_t = doc.get("set", {})
    if not isinstance(fixed_t, dict):
        errors.append("set must be a table: [set]")
        fixed_t = {}
    fixed = _flatten(fixed_t, "[set]", errors)
    grid_t, point_t = doc.get("grid"), doc.get("point")
    params_list: list[dict[str, Any]] = []
    keys: list[str] = []
    if grid_t is not None and point_t is not None:
        errors.append("give either [grid] or [[point]], not both")
    elif grid_t is None and point_t is None:
        errors.append("no points: give a [grid] table of \"section.key\" = [values] or [[point]] tables")
    elif grid_t is not None:
        if not isinstance(grid_t, dict):
            errors.append("grid must be a table: [grid]")
        else:
            grid = _flatten(grid_t, "[grid]", errors)
            if not grid_t:
                errors.append("[grid] is empty: give \"section.key\" = [values, ...]")
            for k, vals in grid.items():
                if not isinstance(vals, list):
                    errors.append(f"[grid] {k} = {vals!r}: must be a list of values (a fixed value goes in [set])")
                elif not vals:
                    errors.append(f"[grid] {k} = []: empty list")
                else:
                    dup = sorted({name_value(v) for v in vals if sum(name_value(w) == name_value(v) for w in vals) > 1})
                    if dup:
                        errors.append(f"[grid] {k}: value(s) {', '.join(dup)} given more than once")
                if k in fixed:
                    errors.append(f"{k} is both in [set] and in [grid]")
            good = {k: v for k, v in grid.items() if isinstance(v, list) and v}
            if len(good) == len(grid) and grid:
                keys = list(grid)
                params_list = [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]
    else:
        if not isinstance(point_t, list) or not all(isinstance(p, dict) for p in point_t):
            errors.append("point must be an array of tables: [[point]]")
        elif not point_t:
            errors.append("[[point]] is empty")
        else:
            for i, p in enumerate(point_t):
                fp = _flatten(p, f"[[point]] #{i + 1}", errors)
                if not p:
                    errors.append(f"[[point]] #{i + 1} is empty")
                for k in fp:
                    if k in fixed:
                        errors.append(f"[[point]] #{i + 1}: {k} is also in [set]")
                    if k not in keys:
                        keys.append(k)
                params_list.append(fp)
    if errors:
        raise SweepError(_errors(path, errors))

    short = _short_names(keys)
    own_ck = CHECKPOINT_KEY in fixed or CHECKPOINT_KEY in keys
    points, names = [], {}
    note = ""
    for i, params in enumerate(params_list):
        name = point_name(params, short)
        names.setdefault(name, []).append(i)
        try:
            ov = [f"{k}={toml_value(v)}" for k, v in {**fixed, **params}.items()]
        except TypeError as e:
            errors.append(f"point {name}: {e}")
            continue
        try:
            cfg = _config.load(base, ov)
            if not own_ck and cfg.output.checkpoint_every == 0:
                n = default_checkpoint_every(cfg)
                if n is not None:
                    ov.append(f"{CHECKPOINT_KEY}={n}")
                    cfg = _config.load(base, ov)
                    note = f"{CHECKPOINT_KEY} set by the sweep (not in the sweep file or the base)"
        except _config.ConfigError as e:
            errors.append(f"point {name}: {e}")
            continue
        points.append(Point(i, params, name, tuple(ov), cfg))
    for name, idx in names.items():
        if len(idx) > 1:
            errors.append(f"points {', '.join(f'#{i + 1}' for i in idx)} have the same folder name {name}")
    if errors:
        raise SweepError(_errors(path, errors, len(params_list)))
    return Sweep(path, base, fixed, tuple(keys), tuple(points), text, note)


def _errors(path, errors, n_points=None) -> str:
    of = f" ({n_points} points)" if n_points is not None else ""
    return f"sweep file {path}{of}: {len(errors)} error(s), nothing was run:\n" + "\n".join(f"  - {e}" for e in errors)


# ---------------------------------------------------------------- run folders
def read_table(path: Path) -> dict[str, np.ndarray]:
    """A diagnostics.csv as float columns; a row cut short by a kill (wrong number of fields,
    unparsable) is left out. Empty columns for a missing or empty file."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.reader(fh))
    except OSError:
        return {}
    if not rows:
        return {}
    head, good = rows[0], []
    for r in rows[1:]:
        if len(r) != len(head):
            continue
        try:
            good.append([float(x) if x != "" else math.nan for x in r])
        except ValueError:
            continue
    a = np.array(good, dtype=float).reshape(len(good), len(head))
    return {h: a[:, j] for j, h in enumerate(head)}


_START = re.compile(r" INFO femvesicle run(:| --resume)")
_DONE = re.compile(r" INFO done: ")
_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) ")


def _log_lines(run_dir: Path) -> list[str]:
    try:
        return (run_dir / "run.log").read_text(errors="replace").splitlines()
    except OSError:
        return []


def run_finished(run_dir: Path, t_end: float) -> bool:
    """The run in ``run_dir`` is complete: diagnostics.csv reaches ``t_end`` and the last run
    or resume recorded in run.log ended with "done"."""
    d = read_table(run_dir / "diagnostics.csv")
    t = d.get("t")
    if t is None or not len(t) or not t[-1] >= t_end - 1e-9 * max(1.0, abs(t_end)):
        return False
    state = None
    for line in _log_lines(run_dir):
        if _START.search(line):
            state = "started"
        elif _DONE.search(line):
            state = "done"
    return state == "done"


def log_wall_time(run_dir: Path) -> float:
    """Seconds the run spent, from run.log: the sum over its attempts (a start or resume line
    to the last time stamp before the next one)."""
    total, first, last = 0.0, None, None
    for line in _log_lines(run_dir):
        m = _STAMP.match(line)
        if not m:
            continue
        ts = time.mktime(time.strptime(m.group(1), "%Y-%m-%d %H:%M:%S")) + int(m.group(2)) / 1000
        if _START.search(line):
            if first is not None:
                total += last - first
            first = ts
        last = ts
    if first is not None:
        total += last - first
    return total if first is not None else math.nan


def config_diff(old_text: str, cfg) -> list[tuple[str | None, Any, Any]]:
    """What differs between a run folder's config.toml and the configuration ``cfg`` the sweep
    would run (empty: the same): (key, folder value, sweep value) triples; (None, reason, None)
    when the folder's config.toml does not load."""
    if old_text == cfg.to_toml():
        return []
    try:
        old = _config.from_dict(tomllib.loads(old_text)).to_dict()
    except (tomllib.TOMLDecodeError, _config.ConfigError) as e:
        return [(None, f"its config.toml does not load any more ({e})", None)]
    new = cfg.to_dict()
    return [(f"{sec}.{k}", old.get(sec, {}).get(k), v) for sec, kv in new.items() for k, v in kv.items()
            if old.get(sec, {}).get(k) != v]


def diff_text(diffs) -> str:
    return "; ".join(o if k is None else f"{k}: {o!r} (folder) -> {n!r} (sweep)" for k, o, n in diffs)


def resumable(key: str | None) -> bool:
    """``key`` is one that ``femvesicle run --resume --set`` may change (femvesicle.run.RESUME_KEYS:
    the end time, the output, the solver settings)."""
    if key is None:
        return False
    from femvesicle.run import RESUME_KEYS

    return any(key == a or (a.endswith(".*") and key.startswith(a[:-1])) for a in RESUME_KEYS)


def _has_checkpoint(run_dir: Path) -> bool:
    ck = run_dir / "checkpoints"
    return ck.is_dir() and any(ck.glob("checkpoint_*.h5"))


def _has_run_files(run_dir: Path) -> bool:
    return run_dir.is_dir() and any(run_dir.iterdir())


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _write_atomic(path: Path, data: bytes | str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    os.replace(tmp, path)


def _group_alive(pgid) -> bool:
    """Some femvesicle or mpirun process of process group ``pgid`` is still running."""
    if not pgid:
        return False
    try:
        os.killpg(int(pgid), 0)
    except (ProcessLookupError, PermissionError, OSError):
        return False
    for p in Path("/proc").glob("[0-9]*"):
        try:
            stat = (p / "stat").read_text()
            if int(stat.rsplit(")", 1)[1].split()[2]) != int(pgid):
                continue
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue
        if "femvesicle" in cmd or "mpirun" in cmd or "orterun" in cmd:
            return True
    return False


@dataclass
class Plan:
    """What the sweep does with a point: skip (finished), new, restart (a folder without a
    checkpoint: run again with --overwrite), resume (femvesicle run --resume, with ``sets``: the
    ``--set`` of an --extend), failed (failed earlier; kept unless --retry-failed), busy (another
    sweep runs it), changed (refused: ``diffs``)."""
    point: Point
    action: str
    note: str = ""
    diffs: list = field(default_factory=list)
    sets: list[str] = field(default_factory=list)


def plan_point(out: Path, p: Point, retry_failed: bool = False, extend: bool = False) -> Plan:
    """The plan for point ``p`` from its run folder in ``out``. A folder whose config.toml
    differs from the point's is refused ("changed"), unless ``extend`` and every difference is
    a key a resume may change (:func:`resumable`: time.t_end, output.*, solver settings): then it
    is continued with ``femvesicle run --resume DIR --set ...`` (restarted when it has no
    checkpoint)."""
    run_dir = out / p.name
    cfg_file = run_dir / "config.toml"
    diffs = config_diff(cfg_file.read_text(), p.cfg) if cfg_file.is_file() else []
    if diffs and not (extend and all(resumable(k) for k, _, _ in diffs)):
        return Plan(p, "changed", diffs=diffs)
    side = _read_json(out / LOGS / f"{p.name}.json")
    if not diffs and run_finished(run_dir, p.t_end):
        return Plan(p, "skip", "finished earlier")
    if side.get("status") == "running" and _group_alive(side.get("pgid")):
        return Plan(p, "busy", f"an earlier attempt is still running (process group {side['pgid']})")
    if side.get("status") == "failed" and not retry_failed:
        return Plan(p, "failed", side.get("error", ""))
    if diffs:
        if _has_checkpoint(run_dir):
            return Plan(p, "resume", f"--extend: {diff_text(diffs)}", diffs=diffs,
                        sets=[f"{k}={toml_value(n)}" for k, _, n in diffs])
        return Plan(p, "restart", f"--extend without a checkpoint to continue from: from t = 0 ({diff_text(diffs)})",
                    diffs=diffs)
    if cfg_file.is_file() and _has_checkpoint(run_dir):
        return Plan(p, "resume", "from its newest checkpoint")
    if _has_run_files(run_dir):
        return Plan(p, "restart", "interrupted before its first checkpoint: run again from t = 0")
    return Plan(p, "new")


def changed_message(plans: list[Plan], out: Path) -> str:
    bad = [pl for pl in plans if pl.action == "changed"]
    lines = [f"refused: {len(bad)} point(s) of this sweep already have a run folder in {out} made with a "
             f"different configuration (nothing was run):"]
    for pl in bad:
        hint = " [only keys a resume may change: --extend continues it]" if all(
            resumable(k) for k, _, _ in pl.diffs) else ""
        lines.append(f"  - point {pl.point.name}: {diff_text(pl.diffs)}{hint}")
    lines.append("  Keep those results under another --out, or move the folders away to rerun them.")
    return "\n".join(lines)


# ---------------------------------------------------------------- results
def theta_stats(t, theta_deg, t_from: float | None = None) -> dict[str, float]:
    """Mean θ, swinging amplitude and period over t ≥ t_from (None, or fewer than 3 rows
    there: the second half of the record). θ is unwrapped and its least-squares line removed;
    the sign changes of the rest, with hysteresis max(A/2, 3 × noise) as in femvesicle.regimes,
    give the period (median time between changes in the same direction; NaN below 3 changes).
    The amplitude is half the peak-to-peak of θ minus its trend: the least-squares line, or,
    when a period is found, the running mean over one period."""
    from femvesicle.analysis import unwrap_axis_deg

    nan = {"theta_mean_deg": math.nan, "swing_amplitude_deg": math.nan, "swing_period": math.nan}
    t, th = np.asarray(t, dtype=float), np.asarray(theta_deg, dtype=float)
    ok = np.isfinite(th) & np.isfinite(t)
    if ok.sum() < 3:
        return nan
    t, th = t[ok], th[ok]
    w = t >= t_from if t_from is not None and math.isfinite(t_from) else np.zeros_like(t, dtype=bool)
    if w.sum() < 3:
        w = t >= t[0] + 0.5 * (t[-1] - t[0])
    if w.sum() < 3:
        return nan
    tw, thu = t[w], unwrap_axis_deg(th)[w]
    s = thu - np.polyval(np.polyfit(tw, thu, 1), tw)
    amp = float(np.ptp(s) / 2)
    period = _period(tw, s, amp)
    # a least-squares line through a few periods of an oscillation tilts with it (+16 % on the
    # amplitude and +5 % on the period over 3 periods): with a period, the trend is the running
    # mean over one period instead (exact for a linear drift), and the period is measured again
    for _ in range(3):
        if not (math.isfinite(period) and period < (tw[-1] - tw[0]) / 1.5):
            break
        tc, r = _minus_running_mean(tw, thu, period)
        amp = float(np.ptp(r) / 2)
        new = _period(tc, r, amp)
        if not math.isfinite(new) or abs(new - period) < 1e-3 * period:
            period = new if math.isfinite(new) else period
            break
        period = new
    return {"theta_mean_deg": float(np.mean(th[w])), "swing_amplitude_deg": amp, "swing_period": period}


def _period(t, s, amp) -> float:
    """Median time between sign changes of ``s`` in the same direction, with hysteresis
    max(amp/2, 3 × noise); NaN below 3 changes."""
    if not amp > 0 or len(s) < 4:
        return math.nan
    noise = float(np.std(np.diff(s, 2)) / math.sqrt(6))
    h = max(0.5 * amp, 3 * noise)
    f = hysteresis_flips(t, s, h)
    return float(np.median(f[2:] - f[:-2])) if len(f) >= 3 else math.nan


def _minus_running_mean(t, x, period):
    """(times, x minus its running mean over one period) on a uniform resampling of x(t), where
    the running mean is defined (half a period in from each end)."""
    n = max(len(t), 400)
    tu = np.linspace(t[0], t[-1], n)
    xu = np.interp(tu, t, x)
    dt = tu[1] - tu[0]
    m = max(1, int(round(period / dt)))
    c = np.cumsum(np.r_[0.0, xu])
    trend = (c[m:] - c[:-m]) / m
    centre = tu[:n - m + 1] + 0.5 * (m - 1) * dt
    return centre, np.interp(centre, tu, xu) - trend


def point_results(run_dir: Path) -> dict[str, Any]:
    """Regime (femvesicle.regimes.classify), θ statistics, final energies and wall time of a
    run folder; empty values where it has no rows."""
    r: dict[str, Any] = {}
    d = read_table(run_dir / "diagnostics.csv")
    if not d or not len(d.get("t", ())):
        return r
    window = None
    try:
        from femvesicle.regimes import classify

        c = classify(run_dir)
        r.update(regime=c.regime, regime_name=c.name, confidence=c.confidence, undecided=c.undecided,
                 undecided_reason=c.reason)
        window = c.window[0]
    except Exception as e:  # a classifier failure must not stop the sweep: recorded instead
        r.update(regime="", undecided_reason=f"classify failed: {type(e).__name__}: {e}")
    if "theta_deg" in d:
        r.update(theta_stats(d["t"], d["theta_deg"], window))
    r["t_last"] = float(d["t"][-1])
    for k in ("E_bend", "E_line", "E_surf", "E_total"):
        if k in d:
            r[k] = float(d[k][-1])
    r["wall_time_s"] = log_wall_time(run_dir)
    return r


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, (list, tuple)):
        return toml_value(list(v))
    return str(v)


def write_csv(path: Path, keys, rows: list[dict]) -> None:
    cols = ["name", *keys, *RESULT_COLUMNS]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    _write_atomic(path, buf.getvalue())


def read_sweep_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """(swept keys, rows) of a sweep.csv: the keys are the columns between name and status."""
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        head = rd.fieldnames or []
        rows = list(rd)
    keys = head[1:head.index("status")] if "status" in head else []
    return keys, rows


# ---------------------------------------------------------------- the phase diagram
#: (colour, marker) per regime, in legend order; failed and unfinished points last
REGIME_STYLE = {
    "I": ("#1f77b4", "o"), "II": ("#ff7f0e", "s"), "III": ("#2ca02c", "^"), "IV": ("#d62728", "v"),
    "Va": ("#9467bd", "D"), "Vb": ("#8c564b", "P"), "Vc": ("#e377c2", "X"), "VI": ("#17becf", "*"),
    "VII": ("#bcbd22", "h"), "VIII": ("#393b79", "p"),
    "tank treading": ("#2ca02c", "o"), "swinging": ("#ff7f0e", "d"), "tumbling": ("#393b79", "<"),
    "fission": ("#e6550d", "8"),
    "undecided": ("#9e9e9e", "o"), "failed": ("#000000", "x"), "not finished": ("#bdbdbd", "o"),
}
LOG_KEYS = {"Ca", "Re", "Pe", "Pe_Gamma", "M_s", "xi", "dt", "dt_min", "dt_max", "tol", "mu_ratio"}
LABELS = {"physics.kappa_B": r"$\kappa_B$", "physics.Ca": r"$Ca$", "physics.sigma_S": r"$\sigma_S$",
          "composition.a_ld": r"$a_{l_d}$", "physics.Cn": r"$Cn_\Gamma$", "physics.Cs": r"$Cs_\Gamma$",
          "physics.Pe_Gamma": r"$Pe_\Gamma$", "physics.Pe": r"$Pe$", "physics.Re": r"$Re$",
          "physics.M_s": r"$\mathcal{M}_S$", "physics.mu_ratio": r"$\mu_{in}/\mu_{out}$",
          "physics.gamma": r"$\gamma$", "interface.eps_phi": r"$\varepsilon_\phi$",
          "interface.eps_c": r"$\varepsilon_c$"}


def _category(row: dict) -> str:
    st = row.get("status", "")
    if st == "done":
        return row.get("regime") or "undecided"
    return "failed" if st == "failed" else "not finished"


def _parse(v: str):
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


class _Axis:
    """Positions of one swept key's values: numeric (log for Ca-like keys or a wide positive
    range) or categorical."""

    def __init__(self, key: str, values: list):
        self.key = key
        vals = [_parse(v) for v in values]
        self.numeric = all(isinstance(v, float) and math.isfinite(v) for v in vals)
        uniq = sorted(set(vals), key=lambda v: (not isinstance(v, float), v if isinstance(v, float) else str(v)))
        self.cats = [] if self.numeric else [str(v) for v in dict.fromkeys(values)]
        pos = [v for v in uniq if isinstance(v, float)]
        self.log = self.numeric and all(v > 0 for v in pos) and (
            key.split(".")[-1] in LOG_KEYS or (len(pos) > 2 and max(pos) / min(pos) >= 30))
        self.uniq = uniq

    def pos(self, v: str) -> float:
        return float(v) if self.numeric else float(self.cats.index(v))

    def setup(self, ax, which: str) -> None:
        set_scale = ax.set_xscale if which == "x" else ax.set_yscale
        set_label = ax.set_xlabel if which == "x" else ax.set_ylabel
        set_label(LABELS.get(self.key, self.key))
        if self.log:
            set_scale("log")
        if not self.numeric:
            (ax.set_xticks if which == "x" else ax.set_yticks)(range(len(self.cats)))
            (ax.set_xticklabels if which == "x" else ax.set_yticklabels)(self.cats)
            (ax.set_xlim if which == "x" else ax.set_ylim)(-0.5, len(self.cats) - 0.5)
        elif len(self.uniq) <= 8:
            ticks = [v for v in self.uniq if isinstance(v, float)]
            (ax.set_xticks if which == "x" else ax.set_yticks)(ticks)
            (ax.set_xticklabels if which == "x" else ax.set_yticklabels)([f"{v:g}" for v in ticks])
            if which == "x" and self.log and len(ticks) > 4:  # close values on a log axis: slanted labels
                ax.tick_params(axis="x", labelrotation=45)
            if self.log:
                getattr(ax, f"{which}axis").set_minor_formatter(_null_formatter())
        if self.numeric and len(self.uniq) == 1:
            v = self.uniq[0]
            lo, hi = (v / 2, v * 2) if self.log else (v - 0.5 * (abs(v) or 1), v + 0.5 * (abs(v) or 1))
            (ax.set_xlim if which == "x" else ax.set_ylim)(lo, hi)


def _null_formatter():
    from matplotlib.ticker import NullFormatter

    return NullFormatter()


def _axes_keys(keys: list[str], rows: list[dict]) -> list[str]:
    """The swept keys that vary, Ca first (the paper's diagrams put Ca on the x axis)."""
    vary = [k for k in keys if len({r.get(k) for r in rows}) > 1] or keys[:1]
    vary.sort(key=lambda k: 0 if k.split(".")[-1] == "Ca" else 1)
    return vary


def _paper_style():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.family": "serif", "mathtext.fontset": "cm", "font.size": 10,
                         "axes.linewidth": 0.8, "xtick.direction": "in", "ytick.direction": "in",
                         "xtick.top": True, "ytick.right": True, "legend.frameon": False})
    return plt


def plot_phase_diagram(sweep_dir: str | Path, png: str | Path | None = None, title: str | None = None) -> Path:
    """DIR/phase_diagram.png from DIR/sweep.csv: each point a marker coloured by its regime
    (failed and unfinished points marked as such) on the two swept axes (the first varying key
    named Ca on x, log scale for Ca-like keys), a legend of the regimes present. One swept key:
    a strip; more than two: one panel per combination of the others."""
    sweep_dir = Path(sweep_dir)
    keys, rows = read_sweep_csv(sweep_dir / "sweep.csv")
    png = Path(png) if png is not None else sweep_dir / "phase_diagram.png"
    plt = _paper_style()
    axes_keys = _axes_keys(keys, rows) if keys else []
    xk = axes_keys[0] if axes_keys else None
    yk = axes_keys[1] if len(axes_keys) > 1 else None
    rest = axes_keys[2:]
    facets = sorted({tuple(r.get(k) for k in rest) for r in rows},
                    key=lambda c: tuple((0, _parse(v), "") if isinstance(_parse(v), float) else (1, 0.0, str(v))
                                        for v in c)) if rest else [()]
    n = len(facets)
    ncols = min(3, n)
    nrows = math.ceil(n / ncols)
    strip = yk is None
    w, h = (6.4, 1.5) if strip else (4.6, 3.6)
    fig, axs = plt.subplots(nrows, ncols, figsize=(w * ncols if n > 1 else w, h * nrows), squeeze=False)
    xa = _Axis(xk, [r.get(xk) for r in rows]) if xk else None
    ya = _Axis(yk, [r.get(yk) for r in rows]) if yk else None
    present: list[str] = []
    for i, combo in enumerate(facets):
        ax = axs[i // ncols][i % ncols]
        sel = [r for r in rows if tuple(r.get(k) for k in rest) == combo]
        for r in sel:
            cat = _category(r)
            colour, marker = REGIME_STYLE.get(cat, ("#555555", "o"))
            if cat not in present:
                present.append(cat)
            x = xa.pos(r.get(xk)) if xa else 0.0
            y = ya.pos(r.get(yk)) if ya else 0.0
            hollow = cat in ("undecided", "not finished")
            if marker in "x+":  # unfilled markers take the face colour only
                ax.scatter([x], [y], s=60, marker=marker, c=colour, linewidths=1.4, zorder=3)
            else:
                ax.scatter([x], [y], s=70, marker=marker, c="none" if hollow else colour, edgecolors=colour,
                           linewidths=1.3 if hollow else 0.6, zorder=3)
            if cat in REGIME_STYLE and len(cat) <= 4:  # the paper's roman numerals beside the markers
                ax.annotate(cat, (x, y), xytext=(5, 5), textcoords="offset points", fontsize=7, color="#333333")
        if xa:
            xa.setup(ax, "x")
        if ya:
            ya.setup(ax, "y")
        else:  # a strip: the markers on the axis line
            ax.set_yticks([])
            ax.set_ylim(-1, 1)
            for s in ("left", "right", "top"):
                ax.spines[s].set_visible(False)
            ax.spines["bottom"].set_position(("data", 0))
            ax.tick_params(top=False, right=False, direction="inout", length=6)
        ax.margins(0.12)
        if rest:
            ax.set_title(", ".join(f"{LABELS.get(k, k)} = {v}" for k, v in zip(rest, combo)), fontsize=9)
    for j in range(n, nrows * ncols):
        axs[j // ncols][j % ncols].set_visible(False)
    from femvesicle.regimes import REGIMES

    order = list(REGIME_STYLE)
    present.sort(key=lambda c: order.index(c) if c in order else len(order))
    handles = []
    for cat in present:
        colour, marker = REGIME_STYLE.get(cat, ("#555555", "o"))
        hollow = cat in ("undecided", "not finished")
        text = f"{cat}: {REGIMES[cat]}" if cat in REGIMES and REGIMES[cat] != cat and len(cat) <= 4 else cat
        text = text.replace("l_d", "$l_d$")
        handles.append(plt.Line2D([], [], ls="", marker=marker, markersize=7, markerfacecolor="none" if hollow
                                  else colour, markeredgecolor=colour, label=text))
    if handles:
        fig.legend(handles=handles, loc="center left", bbox_to_anchor=(1.0, 0.5), fontsize=8, handletextpad=0.3)
    fig.suptitle(title or f"{sweep_dir.name}: {len(rows)} point(s)", fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=130, bbox_inches="tight")
    plt.close(fig)
    _write_atomic(png, buf.getvalue())
    return png


# ---------------------------------------------------------------- the sweep page
def is_sweep_dir(path: str | Path) -> bool:
    """``path`` is a sweep folder (it has the sweep.csv that ``femvesicle sweep`` writes), not a
    run folder: for ``femvesicle report`` to choose between the two pages."""
    p = Path(path)
    if not (p / "sweep.csv").is_file():
        return False
    with open(p / "sweep.csv", newline="") as fh:
        head = next(csv.reader(fh), [])
    return bool(head) and head[0] == "name" and "status" in head
def _thumbnail(run_dir: Path, colour: str) -> str | None:
    """A θ(t) mini-plot of a run folder's diagnostics.csv as a base64 PNG (None: no rows)."""
    d = read_table(run_dir / "diagnostics.csv")
    if not d or "theta_deg" not in d or not len(d["t"]):
        return None
    plt = _paper_style()
    fig, ax = plt.subplots(figsize=(2.6, 1.6))
    ax.plot(d["t"], d["theta_deg"], color=colour, lw=1.2)
    ax.set_xlabel("t", fontsize=8, labelpad=1)
    ax.set_ylabel(r"$\theta$ (deg)", fontsize=8, labelpad=1)
    ax.tick_params(labelsize=7)
    fig.tight_layout(pad=0.3)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def write_sweep_report(sweep_dir: str | Path) -> Path:
    """DIR/report.html, one self-contained page (images inlined as base64): the phase diagram,
    the results table of sweep.csv, a θ(t) thumbnail of every point (laid out on the two swept
    axes when there are two) and the sweep file. Reads only DIR (sweep.csv, sweep.toml, the run
    folders): works on a finished, interrupted or copied sweep."""
    sweep_dir = Path(sweep_dir)
    keys, rows = read_sweep_csv(sweep_dir / "sweep.csv")
    png = sweep_dir / "phase_diagram.png"
    if not png.is_file():
        plot_phase_diagram(sweep_dir)
    diagram = base64.b64encode(png.read_bytes()).decode()
    e = html.escape
    counts = {}
    for r in rows:
        counts[r.get("status", "")] = counts.get(r.get("status", ""), 0) + 1

    def card(r):
        cat = _category(r)
        colour = REGIME_STYLE.get(cat, ("#555555", "o"))[0]
        img = _thumbnail(sweep_dir / r["name"], colour)
        conf = f", {float(r['confidence']):.2f}" if r.get("confidence") not in (None, "") else ""
        why = r.get("undecided_reason") or r.get("error") or ""
        pic = f'<img src="data:image/png;base64,{img}" alt="theta(t)">' if img else '<div class="none">no rows</div>'
        return (f'<figure style="border-color:{colour}" title="{e(why)}">{pic}<figcaption><b>{e(r["name"])}</b>'
                f'<br>{e(r.get("regime") or "–")}{e(conf)} · {e(r.get("status", ""))}</figcaption></figure>')

    axes_keys = _axes_keys(keys, rows) if keys else []
    if len(axes_keys) == 2:
        xk, yk = axes_keys
        xa, ya = _Axis(xk, [r[xk] for r in rows]), _Axis(yk, [r[yk] for r in rows])
        xs = sorted(dict.fromkeys(r[xk] for r in rows), key=xa.pos)
        ys = sorted(dict.fromkeys(r[yk] for r in rows), key=ya.pos, reverse=True)
        grid = ["<table class='grid'><tr><th>" + e(yk) + " \\ " + e(xk) + "</th>"
                + "".join(f"<th>{e(x)}</th>" for x in xs) + "</tr>"]
        for y in ys:
            grid.append(f"<tr><th>{e(y)}</th>")
            for x in xs:
                sel = [r for r in rows if r[xk] == x and r[yk] == y]
                grid.append("<td>" + "".join(card(r) for r in sel) + "</td>")
            grid.append("</tr>")
        grid.append("</table>")
        thumbs = "".join(grid)
    else:
        thumbs = "<div class='flow'>" + "".join(card(r) for r in rows) + "</div>"
    show = ["name", *keys, "status", "regime", "confidence", "theta_mean_deg", "swing_amplitude_deg",
            "swing_period", "t_last", "E_bend", "E_line", "E_surf", "E_total", "wall_time_s", "error"]

    def fmt(c, v):
        if v in (None, ""):
            return ""
        if c in keys or c in ("name", "status", "regime", "error"):
            return e(v)
        try:
            return f"{float(v):.4g}"
        except ValueError:
            return e(v)

    table = ["<table class='res'><tr>" + "".join(f"<th>{e(c)}</th>" for c in show) + "</tr>"]
    for r in rows:
        table.append("<tr>" + "".join(f"<td>{fmt(c, r.get(c))}</td>" for c in show) + "</tr>")
    table.append("</table>")
    spec = (sweep_dir / "sweep.toml").read_text() if (sweep_dir / "sweep.toml").is_file() else ""
    summary = ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))
    page = f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>sweep {e(sweep_dir.name)}</title>
<style>
body {{ font-family: Georgia, serif; margin: 1.5em; color: #222; }}
h1 {{ font-size: 1.4em; }} h2 {{ font-size: 1.1em; margin-top: 1.5em; }}
table.res {{ border-collapse: collapse; font-size: 0.8em; }}
table.res td, table.res th {{ border: 1px solid #ccc; padding: 2px 6px; text-align: right; }}
table.grid td, table.grid th {{ vertical-align: top; padding: 2px; font-size: 0.85em; }}
figure {{ display: inline-block; margin: 3px; border: 2px solid #ccc; border-radius: 4px; padding: 2px;
         background: #fff; }}
figcaption {{ font-size: 0.72em; text-align: center; max-width: 210px; overflow-wrap: anywhere; }}
.flow {{ display: flex; flex-wrap: wrap; }} .none {{ width: 208px; height: 128px; color: #999; }}
pre {{ background: #f6f6f6; padding: 0.6em; font-size: 0.8em; }}
</style></head><body>
<h1>Sweep {e(sweep_dir.name)}</h1>
<p>{len(rows)} point(s): {e(summary)}. Written {e(time.strftime('%Y-%m-%d %H:%M:%S'))} from {e(str(sweep_dir))}.</p>
<h2>Phase diagram</h2>
<img src="data:image/png;base64,{diagram}" alt="phase diagram" style="max-width: 100%">
<h2>θ(t) of every point</h2>
{thumbs}
<h2>Results (sweep.csv)</h2>
<div style="overflow-x: auto">{''.join(table)}</div>
<h2>Sweep file</h2>
<pre>{e(spec)}</pre>
</body></html>
"""
    out = sweep_dir / "report.html"
    _write_atomic(out, page)
    return out


# ---------------------------------------------------------------- running the points
class _Progress:
    """One line for the whole sweep: rewritten in place on a terminal, one line per event
    otherwise."""

    def __init__(self, label: str, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.label, self.t0, self._last = label, time.monotonic(), 0.0

    def line(self, counts: dict[str, int], total: int) -> str:
        el = int(time.monotonic() - self.t0)
        return (f"sweep {self.label}: {counts.get('done', 0)}/{total} done, {counts.get('running', 0)} running, "
                f"{counts.get('failed', 0)} failed, {counts.get('pending', 0)} to run, "
                f"elapsed {el // 3600}:{el // 60 % 60:02d}:{el % 60:02d}")

    def event(self, text: str, counts, total, keep: bool = False) -> None:
        """``keep``: on a terminal, also leave the event as a line of its own above the progress
        line (failures)."""
        if self.tty:
            if keep:
                self.stream.write("\r\033[K" + text + "\n")
            self._write(self.line(counts, total) + f" | {text}")
        else:
            print(f"{self.line(counts, total)} | {text}", file=self.stream, flush=True)

    def tick(self, counts, total) -> None:
        if self.tty and time.monotonic() - self._last >= 1.0:
            self._write(self.line(counts, total))

    def _write(self, s: str) -> None:
        width = shutil.get_terminal_size((120, 20)).columns
        self.stream.write("\r" + s[:width - 1] + "\033[K")
        self.stream.flush()
        self._last = time.monotonic()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _child_setup(parent: int) -> None:
    """In the child before exec: its own process group (a Ctrl-C reaches the sweep only, which
    stops the points with SIGUSR1), and SIGKILL when the sweep dies (Linux prctl
    PR_SET_PDEATHSIG), so that no point runs on unsupervised."""
    os.setpgid(0, 0)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:
        os._exit(1)


def mpi_prefix(k: int | None, jobs: int = 1) -> list[str]:
    """``mpirun -n K --oversubscribe`` (``--allow-run-as-root`` as root; ``--bind-to none`` when
    several points run side by side: Open MPI binds every job's rank i to the same core i)."""
    if not k:
        return []
    exe = shutil.which("mpirun")
    if exe is None:
        raise SweepError("--mpi: mpirun not found on PATH")
    root = ["--allow-run-as-root"] if hasattr(os, "geteuid") and os.geteuid() == 0 else []
    bind = ["--bind-to", "none"] if jobs > 1 else []
    return [exe, "-n", str(k), "--oversubscribe", *bind, *root]


def point_command(sweep: Sweep, plan: Plan, out: Path, mpi: int | None = None, force: bool = False,
                  jobs: int = 1) -> list[str]:
    """The femvesicle command that runs (new, restart) or continues (resume) a point."""
    run_dir = str((out / plan.point.name).resolve())
    cmd = [*mpi_prefix(mpi, jobs), sys.executable, "-m", "femvesicle.cli", "run"]
    if plan.action == "resume":
        cmd += ["--resume", run_dir]
        for o in plan.sets:
            cmd += ["--set", o]
    else:
        cmd += [str(sweep.base)]
        for o in plan.point.overrides:
            cmd += ["--set", o]
        cmd += ["--out", run_dir]
        if plan.action == "restart":
            cmd.append("--overwrite")
    cmd.append("--quiet")
    if force and plan.action != "resume":
        cmd.append("--force")
    return cmd


@dataclass
class _Running:
    plan: Plan
    proc: subprocess.Popen
    log: Any
    log_start: int
    started: float
    lock: Any


#: the lock file (in LOGS) that serializes sweep.csv's writers across processes
CSV_LOCK = "sweep.csv.lock"


def _lock(path: Path):
    """An exclusive lock on ``path`` (the open file) or None when another process holds it."""
    fh = open(path, "a")
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        return None
    return fh


def _child_error(log_path: Path, start: int, rc: int) -> str:
    """The reason a point stopped, from its log (its femvesicle: lines) and exit code."""
    try:
        with open(log_path, "rb") as fh:
            fh.seek(start)
            text = fh.read().decode(errors="replace")
    except OSError:
        text = ""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    msgs = [ln[len("femvesicle: "):] for ln in lines if ln.startswith("femvesicle: ")]
    msg = msgs[-1] if msgs else (lines[-1] if lines else "")
    why = f"killed by {signal.Signals(-rc).name}" if rc < 0 else f"exit code {rc}"
    return (f"{why}: {msg}" if msg else why)[:500]


class SweepRunner:
    """Runs the planned points (``jobs`` at a time), records each one's outcome, keeps sweep.csv
    current; SIGINT, SIGTERM and SIGUSR1 stop it (forwarded to the points as SIGUSR1; a second
    SIGINT kills them)."""

    def __init__(self, sweep: Sweep, out: Path, plans: list[Plan], jobs: int = 1, mpi: int | None = None,
                 force: bool = False, stream=None):
        self.sweep, self.out, self.plans = sweep, out, plans
        self.jobs, self.mpi, self.force = max(1, jobs), mpi, force
        self.logs = out / LOGS
        self.progress = _Progress(sweep.path.stem, stream)
        self.running: dict[str, _Running] = {}
        self.status: dict[str, str] = {}
        self.action: dict[str, str] = {}
        self.exit_code: dict[str, int] = {}
        self.rows: dict[str, dict] = {}
        self.stop_signal = 0
        self.hard_stop = False
        self._forwarded = False

    # -------------------------------------------------------- bookkeeping
    def _side(self, name: str) -> Path:
        return self.logs / f"{name}.json"

    def _set_side(self, name: str, **kv) -> None:
        d = _read_json(self._side(name))
        d.update(kv)
        _write_atomic(self._side(name), json.dumps(d, indent=1))

    def counts(self) -> dict[str, int]:
        c = {"done": 0, "running": 0, "failed": 0, "pending": 0}
        for pl in self.plans:
            s = self.status.get(pl.point.name, "pending")
            c[s if s in c else "pending"] += 1
        return c

    def row(self, p: Point) -> dict:
        run_dir = self.out / p.name
        name = p.name
        side = _read_json(self._side(name))
        status = self.status.get(name)
        if status is None:
            if run_finished(run_dir, p.t_end):
                status = "done"
            elif side.get("status") == "running":
                status = "running" if _group_alive(side.get("pgid")) else "interrupted"
            elif side.get("status") in ("failed", "interrupted"):
                status = side["status"]
            elif (run_dir / "config.toml").is_file():
                status = "interrupted"
            else:
                status = "pending"
        r = {"name": name, **{k: p.value(k) for k in self.sweep.keys}, "status": status, "t_end": p.t_end,
             "action": self.action.get(name, ""), "exit_code": self.exit_code.get(name, side.get("exit_code")),
             "error": side.get("error", "") if status in ("failed", "interrupted") else ""}
        if status != "running":
            r.update(point_results(run_dir))
        return r

    def write_csv(self, names: set[str] | None = None) -> None:
        """Recompute the rows of ``names`` (all: None) and of every point this runner does not
        run, from the folders, and write sweep.csv, under CSV_LOCK: two ``--point`` runs on one
        sweep folder (one batch job each) would otherwise interleave, and the last writer could
        record a point the other has just finished as still running."""
        lock = self.logs / CSV_LOCK
        lock.parent.mkdir(parents=True, exist_ok=True)
        with open(lock, "a") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)  # blocks: a write takes milliseconds
            for pl in self.sweep_plans():
                # not pl.action: a point another process may run, read afresh every time
                if names is None or pl.point.name in names or pl.point.name not in self.rows or not pl.action:
                    self.rows[pl.point.name] = self.row(pl.point)
            write_csv(self.out / "sweep.csv", self.sweep.keys, [self.rows[p.name] for p in self.sweep.points])

    def sweep_plans(self):
        mine = {pl.point.name: pl for pl in self.plans}
        return [mine.get(p.name) or Plan(p, "") for p in self.sweep.points]

    # -------------------------------------------------------- signals
    def _on_signal(self, signum, frame):
        if self.stop_signal and signum == signal.SIGINT:
            self.hard_stop = True
        self.stop_signal = self.stop_signal or signum

    def _forward(self) -> None:
        for r in self.running.values():
            try:
                if self.hard_stop:
                    os.killpg(r.proc.pid, signal.SIGKILL)
                elif not self._forwarded:
                    os.kill(r.proc.pid, signal.SIGUSR1)
            except ProcessLookupError:
                pass
        self._forwarded = True

    # -------------------------------------------------------- the loop
    def _start(self, pl: Plan) -> None:
        p = pl.point
        lock = _lock(self.logs / f"{p.name}.lock")
        if lock is None:
            self.status[p.name] = "running"
            self.action[p.name] = "busy"
            self.progress.event(f"{p.name}: running in another sweep process, left alone", self.counts(),
                                len(self.plans))
            return
        cmd = point_command(self.sweep, pl, self.out, self.mpi, self.force, self.jobs)
        log_path = self.logs / f"{p.name}.log"
        log = open(log_path, "ab")
        log.write(f"=== {time.strftime('%Y-%m-%d %H:%M:%S')} {pl.action}: {shlex.join(cmd)}\n".encode())
        log.flush()
        start = log.tell()
        env = dict(os.environ)
        env.setdefault("OMP_NUM_THREADS", "1")
        parent = os.getpid()
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, env=env,
                                preexec_fn=lambda: _child_setup(parent), close_fds=True)
        self.running[p.name] = _Running(pl, proc, log, start, time.monotonic(), lock)
        self.status[p.name] = "running"
        self.action[p.name] = {"new": "new", "restart": "restarted", "resume": "resumed"}[pl.action]
        self._set_side(p.name, status="running", pgid=proc.pid, action=pl.action, command=cmd,
                       started=time.strftime("%Y-%m-%d %H:%M:%S"), error="", exit_code=None)
        self.progress.event(f"started {p.name} ({self.action[p.name]}{', ' + pl.note if pl.note else ''})",
                            self.counts(), len(self.plans))

    def _finish(self, name: str, r: _Running) -> None:
        rc = r.proc.returncode
        r.log.close()
        p = r.plan.point
        secs = time.monotonic() - r.started
        self.exit_code[name] = rc
        stopped = self.stop_signal and rc in (4, 1, -signal.SIGUSR1, -signal.SIGKILL, -signal.SIGTERM,
                                              -signal.SIGINT)
        if rc == 0 and run_finished(self.out / name, p.t_end):
            status, err = "done", ""
        elif rc == 0:
            status, err = "failed", ("exit code 0, but diagnostics.csv does not reach time.t_end or run.log has "
                                     "no 'done'")
        elif rc == 4 or stopped:
            status, err = "interrupted", _child_error(self.logs / f"{name}.log", r.log_start, rc)
        else:
            status, err = "failed", _child_error(self.logs / f"{name}.log", r.log_start, rc)
        self.status[name] = status
        self._set_side(name, status=status, exit_code=rc, error=err, ended=time.strftime("%Y-%m-%d %H:%M:%S"),
                       seconds=round(secs, 3))
        r.lock.close()
        word = {"done": "done", "failed": "FAILED", "interrupted": "interrupted"}[status]
        self.progress.event(f"{word} {name} in {secs:.0f} s" + (f": {err}" if err else ""), self.counts(),
                            len(self.plans), keep=status != "done")
        self.write_csv({name})

    def run(self) -> int:
        todo = [pl for pl in self.plans if pl.action in ("new", "restart", "resume")]
        for pl in self.plans:
            if pl.action == "skip":
                self.status[pl.point.name], self.action[pl.point.name] = "done", "skipped"
            elif pl.action == "failed":
                self.status[pl.point.name], self.action[pl.point.name] = "failed", "kept (failed earlier)"
            elif pl.action == "busy":
                self.status[pl.point.name], self.action[pl.point.name] = "running", "busy"
        handlers = {}
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1):
            handlers[sig] = signal.signal(sig, self._on_signal)
        try:
            summary = {a: sum(pl.action == a for pl in self.plans) for a in ("skip", "new", "restart", "resume",
                                                                               "failed", "busy")}
            self.progress.event(", ".join(f"{n} {a}" for a, n in summary.items() if n) or "nothing to do",
                                self.counts(), len(self.plans))
            self.write_csv()
            while todo or self.running:
                if self.stop_signal:
                    todo = []
                    self._forward()
                while todo and len(self.running) < self.jobs:
                    self._start(todo.pop(0))
                for name, r in list(self.running.items()):
                    if r.proc.poll() is not None:
                        del self.running[name]
                        self._finish(name, r)
                self.progress.tick(self.counts(), len(self.plans))
                time.sleep(0.2)
        finally:
            for sig, h in handlers.items():
                signal.signal(sig, h if h is not None else signal.SIG_DFL)
            for r in self.running.values():  # only on an exception in the loop itself
                try:
                    os.killpg(r.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self.write_csv()
        c = self.counts()
        self.progress.close()
        if self.stop_signal:
            return EXIT_INTERRUPTED
        return EXIT_FAILED if c["failed"] else EXIT_OK


# ---------------------------------------------------------------- the command
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="femvesicle sweep", description="Run a parameter sweep: one run folder "
                                 "per point, resumable (docs/sweeps.md).")
    ap.add_argument("sweep", help="sweep file (TOML: base, [set], [grid] or [[point]])")
    ap.add_argument("--out", help="sweep folder (default runs/<sweep file name>)")
    ap.add_argument("--jobs", type=int, default=1, metavar="N", help="points run side by side (default 1)")
    ap.add_argument("--mpi", type=int, default=None, metavar="K", help="run each point under mpirun -n K")
    ap.add_argument("--point", action="append", default=[], metavar="NAME|INDEX",
                    help="run only this point (its folder name or 0-based index, as --dry-run lists them; "
                         "repeatable): one point per batch job; sweep.csv still lists every point")
    ap.add_argument("--retry-failed", action="store_true", help="run the points that failed earlier again "
                    "(from their checkpoint when they have one)")
    ap.add_argument("--extend", action="store_true", help="continue points whose run folder differs from the "
                    "sweep file only in keys a resume may change (time.t_end, output.*, solver settings) with "
                    "femvesicle run --resume --set ...; without it such points are refused like any change")
    ap.add_argument("--force", action="store_true", help="pass --force to femvesicle run (size guard)")
    ap.add_argument("--dry-run", action="store_true", help="check everything, list the points and what would "
                    "be done with each, run nothing")
    return ap


def _select(sweep: Sweep, wanted: list[str]) -> list[Point]:
    if not wanted:
        return list(sweep.points)
    by_name = {p.name: p for p in sweep.points}
    out, bad = [], []
    for w in wanted:
        if w in by_name:
            out.append(by_name[w])
        elif w.isdigit() and int(w) < len(sweep.points):
            out.append(sweep.points[int(w)])
        else:
            bad.append(w)
    if bad:
        raise SweepError(f"--point {', '.join(bad)}: no such point (0..{len(sweep.points) - 1} or a folder name; "
                         f"--dry-run lists them)")
    return list({p.name: p for p in out}.values())


def sweep_command(argv: list[str] | None = None) -> int:
    """``femvesicle sweep SWEEP.toml --out DIR [--jobs N] [--mpi K] [--point P] [--retry-failed]
    [--extend] [--force] [--dry-run]`` (argv: the arguments after ``sweep``). Returns the exit code."""
    args = _parser().parse_args(argv)

    def say(msg: str) -> None:
        print(f"femvesicle sweep: {msg}", file=sys.stderr, flush=True)

    try:
        if args.jobs < 1 or (args.mpi is not None and args.mpi < 1):
            raise SweepError("--jobs and --mpi must be at least 1")
        sweep = load_sweep(args.sweep)
        out = Path(args.out) if args.out else Path("runs") / Path(args.sweep).stem
        if out.exists() and not out.is_dir():
            raise SweepError(f"--out {out} exists and is not a folder")
        selected = _select(sweep, args.point)
        plans = [plan_point(out, p, args.retry_failed, args.extend) for p in selected]
        if any(pl.action == "changed" for pl in plans):
            raise SweepError(changed_message(plans, out))
        mpi_prefix(args.mpi)  # mpirun is there
    except SweepError as e:
        say(f"error: {e}")
        return EXIT_REFUSED
    if args.dry_run:
        print(f"sweep {sweep.path} -> {out}: {len(sweep.points)} point(s), base {sweep.base}"
              + (f"; {sweep.checkpoint_note}" if sweep.checkpoint_note else ""))
        print(f"{'#':>3}  {'action':8} name")
        sel = {pl.point.name: pl for pl in plans}
        for p in sweep.points:
            pl = sel.get(p.name)
            print(f"{p.index:>3}  {pl.action if pl else '-':8} {p.name}" + (f"  ({pl.note})" if pl and pl.note else ""))
        for pl in plans:
            if pl.action in ("new", "restart", "resume"):
                print("  $ " + shlex.join(point_command(sweep, pl, out, args.mpi, args.force, args.jobs)))
        return EXIT_OK
    (out / LOGS).mkdir(parents=True, exist_ok=True)
    spec = out / "sweep.toml"
    if spec.is_file() and spec.read_text() != sweep.text:
        say(f"note: {spec} differs from {sweep.path} (an edited sweep file; every existing point was checked "
            f"against its run folder); it is replaced")
    _write_atomic(spec, sweep.text)
    if sweep.checkpoint_note:
        say(f"note: {sweep.checkpoint_note}")
    runner = SweepRunner(sweep, out, plans, jobs=args.jobs, mpi=args.mpi, force=args.force)
    rc = runner.run()
    try:
        png = plot_phase_diagram(out, title=f"{sweep.path.stem} ({sweep.base.name})")
        page = write_sweep_report(out)
        say(f"results: {out / 'sweep.csv'}, {png}, {page}")
    except Exception as e:  # drawing must not hide the sweep's outcome
        say(f"could not draw the phase diagram or the report: {type(e).__name__}: {e}")
    if rc == EXIT_INTERRUPTED:
        say(f"stopped by {signal.Signals(runner.stop_signal).name}: rerun the same command to continue")
    elif rc == EXIT_FAILED:
        say("some points failed (see the error column of sweep.csv and logs/); --retry-failed runs them again")
    return rc


def main() -> None:
    sys.exit(sweep_command(sys.argv[1:]))


if __name__ == "__main__":
    main()
