"""Run driver: config → mesh → initial state → steps → run folder.

    run(cfg, out="runs/x")      # from Python
    femvesicle run CONFIG.toml --set time.t_end=1 --out runs/x   # from the shell
    resume("runs/x")            # femvesicle run --resume runs/x

Modes (chosen from the config, stated in the log):
- ``time.t_end = 0``: set up the vesicle and write its diagnostics and fields;
- ``physics.fix_membrane = true``: composition only, φ held, u ≡ 0 (section 3.1);
- ``physics.flow = "none"``: membrane and composition steps with u ≡ 0;
- ``physics.flow = "shear"`` or ``"quiescent"``: the coupled stepper (Steps 1–4),
  walls moving at ±γH or at rest.

Long runs (README, "Long runs").
- Size guard: before anything is written or built, ``meshes.box.size_guard`` compares the
  estimated memory with the machine's; too large is refused (MeshTooLarge) unless ``force``.
- Checkpoints (``output.checkpoint_every`` steps, and at the end of the run) go to
  ``RUN_DIR/checkpoints/`` (femvesicle.checkpoint: atomic, the newest two kept): the State,
  the stepper's ``history()`` Functions, its scalar ``tau_S`` and its first-iterate
  predictor (implicit coupling: ImplicitCoupled.predictor_state), the Δt
  controller (StepControl.state_dict and its predictor history as Functions), the loop's
  step k, time t and next output index j, the re-mesh count, the diagnostics.csv rows and
  field files written, and the resolved configuration. The field file is closed before
  each checkpoint (io.RunWriter.seal) and every lagged preconditioner is rebuilt after it
  (stepper.fresh_preconditioners), so a run resumed from it repeats the unbroken run's
  steps: on one rank bitwise (the restored mesh is the original one, checkpoint.py), except
  for the split scheme's velocity matrix, assembled once from μ(φ) = (1+φ)/2 μ_r + (1−φ)/2,
  which is 1 only to round-off: resumed, it is assembled from the current φ (1e-13 relative
  in the diagnostics).
- :func:`resume` continues from the newest checkpoint that verifies (a corrupt one is put
  aside and the previous one used), with the run folder's config.toml; ``--set`` may change
  only :data:`RESUME_KEYS`.
- SIGTERM, SIGINT and SIGUSR1 (agreed over the ranks after every step and every rejected
  attempt) stop the run after the current step with a checkpoint: :class:`Interrupted`. The
  coupled step's nonlinear iterations also check once an iteration (one allreduce): a signal
  during a step abandons it, the State untouched, and the checkpoint is of the step before,
  so a 3D step of minutes does not keep a batch system's SIGTERM waiting. A second SIGINT
  aborts at once.
  (Open MPI's mpirun forwards SIGUSR1 to the ranks as it is; SIGTERM it forwards with a
  SIGKILL 1 s later, odls_base_sigkill_timeout, and then exits with 1.)
- A solver failure or non-finite fields: the last good State (before the failed step) is
  checkpointed, then SolverError (with ``time.dt = "auto"`` the step is first retried with
  smaller Δt down to time.dt_min).
- A checkpoint that cannot be written (disk full): logged as an error, the earlier ones
  stay valid and the run goes on; at a stop (signal, failure) :class:`CheckpointError`.
"""
from __future__ import annotations

import math
import signal
import threading
import time as _time
import tomllib
from dataclasses import dataclass
from pathlib import Path

from mpi4py import MPI

from femvesicle import config as _config
from femvesicle.checkpoint import CheckpointError, list_checkpoints
from femvesicle.diagnostics import Diagnostics
from femvesicle.initial import initial_state
from femvesicle.io import CHECKPOINT_DIR, Resume, RunWriter, check_output_dir, fields_name, logger, setup_logging
from femvesicle.progress import Progress
from femvesicle import solvers as _solvers
from femvesicle.solvers import SolverError, StepInterrupted
from femvesicle.timestep import Snapshot, StepControl

#: the keys a ``--set`` may change on resume ("section.*": every key of the section): the end
#: time, the output, the accuracy and bounds of the adaptive Δt, and how the linear and Newton
#: solves are done. Everything else (physics, mesh, vesicle, composition, interface, time.dt,
#: the scheme: solver.coupling, area, lam_update, pressure_update) is refused.
RESUME_KEYS = ("time.t_end", "time.dt_min", "time.dt_max", "time.tol", "output.*", "solver.membrane",
               "solver.composition", "solver.fluid", "solver.coupled", "solver.newton_max", "solver.newton_tol")

#: the checkpoints kept in RUN_DIR/checkpoints
KEEP = 2


def run_mode(cfg) -> str:
    if cfg.time.t_end == 0:
        return "setup"
    if cfg.physics.fix_membrane:
        return "fixed-membrane"
    if cfg.physics.flow == "none":
        return "no-flow"
    return "coupled"


def make_stepper(state, cfg):
    """The object whose ``advance(dt)`` moves the state one step in this run mode."""
    from femvesicle.stepper import make as make_steps

    return make_steps(state, cfg, run_mode(cfg))


def default_out() -> Path:
    return Path("runs") / _time.strftime("run-%Y%m%d-%H%M%S")


@dataclass
class RunResult:
    out: Path
    rows: list[dict]  # the rows this call wrote (after a resume: from the checkpoint on)
    state: object
    checkpoint: Path | None = None  # the last checkpoint written
    resumed_from: Path | None = None


class Interrupted(RuntimeError):
    """SIGTERM, SIGINT or SIGUSR1 stopped the run after a step; ``checkpoint`` holds it (the CLI
    exits with code 4)."""

    def __init__(self, message: str, signal_name: str, checkpoint: Path | None, step: int, t: float):
        super().__init__(message)
        self.signal_name, self.checkpoint, self.step, self.t = signal_name, checkpoint, step, t


class _Signals:
    """SIGTERM, SIGINT and SIGUSR1 set a flag that the loop reads (agreed over the ranks) after
    each step; the previous handlers come back on exit. Installed only in the main thread."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGUSR1)

    def __init__(self):
        self.received = 0
        self._old = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def rearm(self) -> None:
        """Install the handlers again where something replaced them. meshes.box keeps SIGINT
        across its gmsh import and ``gmsh.finalize()``; this also covers a gmsh imported
        elsewhere (gmsh sets SIGINT to SIG_DFL when imported, and puts its import-time handler
        back at every ``gmsh.finalize()``)."""
        for sig in self._old:
            if signal.getsignal(sig) is not self._handler:
                signal.signal(sig, self._handler)

    def _handler(self, signum, frame):
        if self.received and signum == signal.SIGINT:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now
        self.received = signum

    def agreed(self, comm) -> int:
        """The signal number any rank received (0: none), the same on every rank."""
        self.rearm()
        return comm.allreduce(int(self.received), op=MPI.MAX)

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old if old is not None else signal.SIG_DFL)
        return False


def run(cfg=None, out: str | Path | None = None, quiet: bool = False, overwrite: bool = False,
        comm=MPI.COMM_WORLD, force: bool = False) -> RunResult:
    """Run one configuration (default: the built-in one) into the folder ``out``.
    ``force``: build a mesh that the size guard would refuse."""
    from femvesicle.meshes.box import estimate_line, size_guard

    cfg = cfg if cfg is not None else _config.load()
    est = size_guard(cfg, comm, force=force)  # before anything is written or built
    out = Path(out) if out is not None else Path(comm.bcast(str(default_out()) if comm.rank == 0 else None))
    check_output_dir(comm, out, overwrite)
    setup_logging(comm, quiet, out / "run.log" if comm.rank == 0 else None)
    logger.info("femvesicle run: mode %s, output %s, %d rank(s)", run_mode(cfg), out, comm.size)
    for note in _config.applied_defaults(cfg):
        logger.info("default for mesh.dim = %d: %s", cfg.mesh.dim, note)
    avail = est["available_bytes"]
    logger.info("size %s; %s available (%s)", estimate_line(est),
                "?" if avail is None else f"{avail / 1e9:.3g} GB", est["available_source"])
    if force and avail is not None and max(est["memory_bytes"], est["mesh_build_bytes"]) > avail:
        logger.warning("--force: building a mesh estimated above the available memory")
    for note in _config.advisories(cfg):
        logger.warning(note)

    from femvesicle.meshes.box import mesh_from_config

    with _Signals() as signals:
        mesh, _, facet_tags = mesh_from_config(comm, cfg)
        signals.rearm()  # in case a gmsh imported elsewhere changed SIGINT
        run = _Run(initial_state(mesh, facet_tags, cfg), cfg, out)
        run.signals = signals
        with RunWriter(comm, out, cfg, mesh, overwrite=overwrite, xdmf=cfg.output.xdmf) as writer:
            row = run.output(writer)
            logger.info("t = 0: volume %.6g, area %.6g, reduced volume %.4f, theta %.2f deg, a_ld %.4f, "
                        "E_total %.6g", row["volume"], row["area"], row["reduced_volume"], row["theta_deg"],
                        row["a_ld"], row["E_total"])
            if run_mode(cfg) != "setup":
                run.start()
                with Progress(comm, cfg.time.t_end, quiet) as bar:
                    run.loop(writer, bar, signals)
    logger.info("done: %d output rows in %s", len(run.rows), out)
    return RunResult(out=out, rows=run.rows, state=run.state, checkpoint=run.last_path)


# ---------------------------------------------------------------- resume
def _flat(cfg) -> dict:
    return {f"{s}.{k}": v for s, kv in cfg.to_dict().items() for k, v in kv.items()}


def _allowed(key: str) -> bool:
    return any(key == a or (a.endswith(".*") and key.startswith(a[:-1])) for a in RESUME_KEYS)


def config_changes(old, new) -> tuple[list[str], list[str]]:
    """(allowed, refused) changes from config ``old`` to ``new`` as 'key: old -> new' texts."""
    a, b = _flat(old), _flat(new)
    ok, bad = [], []
    for k in a:
        if a[k] != b[k]:
            (ok if _allowed(k) else bad).append(f"{k}: {a[k]!r} -> {b[k]!r}")
    return ok, bad


def _refuse(bad: list[str], against: str) -> None:
    raise _config.ConfigError(
        f"--resume: refused to change {'; '.join(bad)} ({against}); a resumed run may change only "
        f"{', '.join(RESUME_KEYS)}: start a new run for other changes")


def resume(run_dir: str | Path, overrides=(), quiet: bool = False, comm=MPI.COMM_WORLD) -> RunResult:
    """Continue the run in ``run_dir`` from its newest good checkpoint (``femvesicle run --resume``),
    with its config.toml and the ``section.key=value`` ``overrides`` (only :data:`RESUME_KEYS`).
    diagnostics.csv is cut back to the checkpoint's rows and continued; the field series goes on
    in the next fields_<k>.xdmf (files begun after the checkpoint are removed). Nothing is written
    before the configuration and the folder are checked."""
    from femvesicle.checkpoint import load_latest

    out = Path(run_dir)
    check_output_dir(comm, out, overwrite=False, resume=True)
    base = _config.load(out / "config.toml")
    cfg = _config.load(out / "config.toml", list(overrides))
    changed, bad = config_changes(base, cfg)
    if bad:
        _refuse(bad, f"against {out / 'config.toml'}")
    ck_dir = out / CHECKPOINT_DIR
    if not comm.bcast(bool(list_checkpoints(ck_dir)) if comm.rank == 0 else None, root=0):
        from femvesicle.io import OutputError

        raise OutputError(f"--resume {out}: no checkpoint in {ck_dir} (set output.checkpoint_every; a run "
                          f"stopped by a signal or a solver failure writes one anyway)")
    setup_logging(comm, quiet, out / "run.log" if comm.rank == 0 else None)
    restored = load_latest(ck_dir, comm, degree=cfg.mesh.degree, velocity_degree=cfg.mesh.velocity_degree)
    meta = restored.meta
    ck_cfg = _config.from_dict(tomllib.loads(meta["config"]))
    _, bad = config_changes(ck_cfg, cfg)
    if bad:
        _refuse(bad, f"against the configuration stored in {restored.path.name}")
    state = restored.state
    loop = meta["loop"]
    info = state.extras["checkpoint"]
    for p, why in restored.skipped:
        logger.warning("resume: %s skipped: %s", p.name, why)
    logger.info("femvesicle run --resume %s: from %s/%s (step %d, t = %.9g, reason %s, written on %d rank(s)), "
                "continuing on %d rank(s) to t_end = %g%s", out, CHECKPOINT_DIR, restored.path.name, loop["k"],
                loop["t"], meta.get("reason", "?"), info["written_ranks"], comm.size, cfg.time.t_end,
                "; changed: " + "; ".join(changed) if changed else "")
    run = _Run(state, cfg, out)
    run.k, run.t, run.j = int(loop["k"]), float(loop["t"]), int(loop["j"])
    if cfg.output.interval != ck_cfg.output.interval:  # the next output index for the new interval
        run.j = 1
        while run.j * cfg.output.interval <= run.t + 1e-12 * max(1.0, run.t):
            run.j += 1
    run.remeshes = int(meta["remesh"]["count"])
    if run.policy is not None:
        run.policy.last_step = meta["remesh"]["last_step"]
    run.last_step, run.last_path = run.k, restored.path
    o = meta["output"]
    with _Signals() as signals, RunWriter(comm, out, cfg, overwrite=False, xdmf=cfg.output.xdmf,
                                          resume=Resume(int(o["csv_rows"]), int(o["xdmf_files"]))) as writer:
        logger.info("resume: diagnostics.csv continues after row %d (%d later row(s) dropped)%s%s", o["csv_rows"],
                    writer.dropped_rows, f"; fields continue in {fields_name(o['xdmf_files'])}"
                    if cfg.output.xdmf else "", f" (removed {', '.join(writer.removed_files)}, begun after "
                    f"the checkpoint)" if writer.removed_files else "")
        run.signals = signals
        if run_mode(cfg) == "setup" or run.finished():
            logger.info("resume: t = %.9g is already time.t_end = %g: nothing to do", run.t, cfg.time.t_end)
        else:
            run.start(meta, restored.extra)
            with Progress(comm, cfg.time.t_end, quiet) as bar:
                run.loop(writer, bar, signals)
    logger.info("done: %d output rows written after the resume, in %s", len(run.rows), out)
    return RunResult(out=out, rows=run.rows, state=run.state, checkpoint=run.last_path, resumed_from=restored.path)


# ---------------------------------------------------------------- the loop
class _Run:
    """What a run rebuilds after re-meshing: the state, its steps and diagnostics; and where
    its loop stands (k, t, j), which a checkpoint keeps."""

    def __init__(self, state, cfg, out: Path | None = None):
        self.state, self.cfg, self.rows = state, cfg, []
        self.diag = Diagnostics(state, cfg)
        self.steps = self.control = None
        self.policy = None
        self.k, self.t, self.j = 0, 0.0, 1  # steps taken, time, index of the next output time (auto)
        self.remeshes = 0
        self.ck_dir = Path(out) / CHECKPOINT_DIR if out is not None else None
        self.last_step, self.last_path = None, None  # the last checkpoint written (or resumed from)
        self.signals = None  # the run's _Signals (re-armed after each re-mesh: gmsh resets SIGINT)
        if cfg.mesh.adapt:
            from femvesicle.adapt import RemeshPolicy

            self.policy = RemeshPolicy(cfg, every=cfg.mesh.remesh_every or None)

    def start(self, meta: dict | None = None, extra: dict | None = None) -> None:
        """Build the stepper and the Δt controller; from a checkpoint's ``meta`` and ``extra``
        (resume) put their state back."""
        from femvesicle.stepper import restore_history

        self.steps = make_stepper(self.state, self.cfg)
        self.control = StepControl(self.state, self.cfg)
        self.control.start()
        if meta is None:
            return
        st = meta["stepper"]
        if st["class"] != type(self.steps).__name__:
            raise CheckpointError(f"checkpoint: written by a {st['class']} stepper, this run builds "
                                  f"{type(self.steps).__name__}")
        restore_history(self.steps, [extra[n] for n in st["history"]])
        if st.get("tau_S") is not None:
            self.steps.tau_S = float(st["tau_S"])
        if st.get("predictor_t") is not None:  # (a checkpoint from before the predictor has none)
            self.steps.load_predictor(extra, st["predictor_t"])
        self.control.load_state_dict(meta["control"], extra)

    def n_steps(self) -> int | None:
        t = self.cfg.time
        return None if t.auto else max(1, math.ceil(t.t_end / t.dt - 1e-9))

    def finished(self) -> bool:
        t_end = self.cfg.time.t_end
        if self.cfg.time.auto:
            return not (self.t < t_end and t_end - self.t > 1e-12 * t_end)
        return self.k >= self.n_steps()

    def loop(self, writer, bar, signals=None) -> None:
        """Steps to time.t_end from (k, t, j). Fixed Δt: n = ⌈t_end/Δt⌉ steps, output every
        output.every. time.dt = "auto": StepControl chooses Δt and rejects steps; the steps up
        to the next output time k·output.interval (or t_end) are evened out to land on it.
        After each step: output, re-mesh, checkpoint (output.checkpoint_every), signals; a
        signal during a step abandons it (the nonlinear iterations check for one), and the
        checkpoint is then of the step before."""
        self._signals(signals, writer)
        if signals is not None:  # a signal during a step abandons it (solvers.check_interrupt)
            # the State's communicator at each call: a re-mesh replaces the mesh (and frees its comm)
            _solvers.set_interrupt(lambda: signals.agreed(self.state.comm) != 0)
        try:
            self._steps(writer, bar, signals)
        finally:
            _solvers.set_interrupt(None)

    def _steps(self, writer, bar, signals) -> None:
        cfg, ctrl = self.cfg, self.control
        t_end, auto, interval = cfg.time.t_end, cfg.time.auto, cfg.output.interval
        n = self.n_steps()
        every_ck = cfg.output.checkpoint_every
        reinit = cfg.interface.reinit_every
        k, t, j = self.k, self.t, self.j
        while (t < t_end and t_end - t > 1e-12 * t_end) if auto else k < n:
            if auto:  # equal steps up to the next output time: no short step before it
                target = min(j * interval, t_end)
                dt = (target - t) / math.ceil((target - t) / ctrl.dt - 1e-9)
            else:
                dt = cfg.time.dt
            snap = None if auto else Snapshot(self.state, self.steps)  # auto: attempt() keeps its own
            try:
                rec, rejected = ctrl.attempt(self.steps, dt)
            except StepInterrupted as e:
                if snap is not None:
                    snap.restore()
                logger.warning("%s: step %d (t = %.9g → %.9g) abandoned", e, k + 1, t, t + dt)
                self._signals(signals, writer)  # the checkpoint of step k, then Interrupted
                raise
            except SolverError as e:
                if snap is not None:
                    snap.restore()
                self._fail(writer, e)
            if rejected:
                self._signals(signals, writer)  # also between the attempts of a rejection cascade
                continue
            state = self.state
            if not state.all_finite():  # steps refuse NaN solves; this guards the rest
                if snap is not None:
                    snap.restore()
                self._fail(writer, SolverError(f"non-finite fields after step {k + 1} (t = {t + dt:.6g}); "
                                               f"nothing of this step was written; reduce time.dt"))
            k += 1
            if auto:
                t = target if dt >= target - t - 1e-12 * max(1.0, t) else t + dt
                out = t >= j * interval - 1e-12 * max(1.0, t) or t >= t_end
                last = t_end - t <= 1e-12 * t_end
                while j * interval <= t + 1e-12 * max(1.0, t):
                    j += 1
            else:
                t = k * dt
                last = k == n
                out = k % cfg.output.every == 0 or last
            state.step, state.t = k, t
            self.k, self.t, self.j = k, t, j
            due = not last and self.policy is not None and self.policy.due(state)
            if out:
                bar.update(t, dt, self.output(writer, remesh_next=due))
            else:
                bar.update(t, dt)
            # after the output: a row describes the solved state, not the
            # transferred one (whose ω, g are interpolated until the next step)
            if due:
                self.remesh(writer)
                ctrl.rebuild(self.state)
            if reinit and math.floor(t / reinit + 1e-9) > math.floor((t - dt) / reinit + 1e-9):
                self.reinitialize()
            if every_ck and k % every_ck == 0:
                self.checkpoint(writer, "every", required=False)
            self._signals(signals, writer)
        if every_ck and self.last_step != self.k:
            self.checkpoint(writer, "end", required=False)
        if auto:
            logger.info("adaptive dt: %d steps accepted, %d rejected", ctrl.accepted, ctrl.rejected)
        if hasattr(self.steps, "summary"):
            logger.info("%s", self.steps.summary())

    # ------------------------------------------------------------ stops
    def _signals(self, signals, writer) -> None:
        """Agree on a received signal over the ranks; if any: checkpoint and raise Interrupted."""
        if signals is None:
            return
        sig = signals.agreed(self.state.comm)
        if not sig:
            return
        name = signal.Signals(sig).name
        logger.warning("%s received: stopping after step %d (t = %.9g) with a checkpoint", name, self.k, self.t)
        path = self.checkpoint(writer, name, required=True)
        raise Interrupted(f"interrupted by {name} after step {self.k} (t = {self.t:.6g}); checkpoint {path}; "
                          f"continue with: femvesicle run --resume {self.ck_dir.parent}", name, path, self.k, self.t)

    def _fail(self, writer, e: SolverError):
        """The State is the last good one (step self.k): checkpoint it, then re-raise."""
        logger.error("step %d failed: %s; writing a checkpoint of the last good state (step %d, t = %.9g)",
                     self.k + 1, e, self.k, self.t)
        try:
            path = self.checkpoint(writer, "failure", required=True)
            note = f"the last good state (step {self.k}, t = {self.t:.6g}) is in {path}"
        except CheckpointError as ce:
            note = f"the checkpoint of the last good state could not be written: {ce}"
        raise SolverError(f"{e}; {note}") from e

    def checkpoint(self, writer, reason: str, required: bool) -> Path | None:
        """Write a checkpoint of the current step (once per step). A failure to write it is
        logged and, unless ``required`` (a stop), the run goes on; the earlier checkpoints
        stay valid either way."""
        from femvesicle.checkpoint import config_hash, write_checkpoint
        from femvesicle.stepper import fresh_preconditioners, history

        if self.last_step == self.k and self.last_path is not None and self.last_path.exists():
            return self.last_path  # this step is checkpointed already
        files = writer.seal()
        hist = history(self.steps)
        names = [f"stepper_{i}_{f.name}" for i, f in enumerate(hist)]
        extra = dict(zip(names, hist))
        extra.update(self.control.history_functions())
        predictor_t = None
        if hasattr(self.steps, "predictor_state"):
            funcs, predictor_t = self.steps.predictor_state()
            if predictor_t is not None:
                extra.update(funcs)
        cfg = self.cfg
        meta = {"reason": reason, "mode": run_mode(cfg), "config": cfg.to_toml(), "config_hash": config_hash(cfg),
                "loop": {"k": self.k, "t": self.t, "j": self.j},
                "output": {"csv_rows": writer.csv_rows, "xdmf_files": files},
                "control": self.control.state_dict(),
                "stepper": {"class": type(self.steps).__name__, "history": names,
                            "tau_S": getattr(self.steps, "tau_S", None), "predictor_t": predictor_t},
                "remesh": {"count": self.remeshes,
                           "last_step": self.policy.last_step if self.policy is not None else None},
                "ranks": self.state.comm.size}
        self.state.step, self.state.t = self.k, self.t
        try:
            path = write_checkpoint(self.ck_dir, self.state, meta, keep=KEEP, extra=extra)
        except CheckpointError as e:
            good = self.last_path.name if self.last_path is not None and self.last_path.exists() else "none"
            logger.error("checkpoint at step %d failed: %s; the last good checkpoint (%s) stays valid%s", self.k, e,
                         good, "" if required else "; the run goes on")
            if required:
                raise
            return None
        finally:
            fresh_preconditioners(self.steps)
        self.last_step, self.last_path = self.k, path
        return path

    # ------------------------------------------------------------ output, re-meshing
    def output(self, writer, remesh_next: bool = False) -> dict:
        row = self.diag.row(self.state)
        self.rows.append(row)
        writer.write_row(row)
        writer.write_fields(self.state)
        if self.policy is not None:  # the band check, on record at every output
            self._log_band_check("at t = %g" % self.state.t, "; re-meshing now" if remesh_next else "")
        return row

    def _log_band_check(self, when: str, note: str = "") -> None:
        m = self.policy.monitor
        r = m.check(self.state)
        logger.info("band check %s: membrane cells (|phi| < %g) up to %.2f h_membrane "
                    "(limit %g), %d of %d coarser%s", when, m.phi_threshold,
                    r["max_cell_size_over_h"], m.size_factor, r["n_coarse_cells"],
                    r["n_membrane_cells"], note)

    def reinitialize(self) -> None:
        """Reset the tails of φ (interface.reinit_every, femvesicle/reinit.py)."""
        from femvesicle.reinit import reinitialize_tails
        n = self.state.V.dofmap.index_map.size_local
        before, c_before = self.state.phi.x.array.copy(), self.state.c.x.array.copy()
        res = reinitialize_tails(self.state, self.cfg)
        delta = self.state.phi.x.array - before
        self.control.shift(delta[:n], (self.state.c.x.array - c_before)[:n])
        if hasattr(self.steps, "shift_phi"):  # the coupled step's first-iterate predictor too
            self.steps.shift_phi(delta)
        logger.info("reinit at t = %g: max |Δφ| %.3e", self.state.t, res["max_change"])

    def remesh(self, writer) -> None:
        """Refine around the current membrane, move every field (∫φ, ∫ζ_φ c restored),
        rebuild the steps; the field output continues in fields_<k>.xdmf."""
        from femvesicle.adapt import remesh
        from femvesicle.transfer import divergence_norms

        # transfer's own divergence-free projection imposes Dirichlet values on every
        # wall: with periodic walls the new fluid step's projection (MPC) does the job.
        periodic = self.cfg.physics.boundary == "walls_periodic"
        fluid = run_mode(self.cfg) == "coupled" and self.cfg.solver.coupling == "split"
        old_div = divergence_norms(self.state.u) if periodic and fluid else None
        self.state = remesh(self.state, self.cfg, project_velocity=False if periodic else None)
        if self.signals is not None:
            self.signals.rearm()
        self.remeshes += 1
        self.diag = Diagnostics(self.state, self.cfg)
        self.steps = make_stepper(self.state, self.cfg)
        if old_div is not None:
            d = {"old": old_div, **self.steps.fluid.project()}
            self.state.extras["transfer"]["divergence"] = d
            logger.info("remesh: |div u|_L2 old %.3e, transferred %.3e, projected %.3e "
                        "(weak %.3e, transferred %.3e, projected %.3e)", d["old"]["div_L2"],
                        d["before"]["div_L2"], d["after"]["div_L2"], d["old"]["div_weak"],
                        d["before"]["div_weak"], d["after"]["div_weak"])
        writer.new_mesh(self.state.mesh)
        self._log_band_check("after re-meshing at t = %g" % self.state.t)
