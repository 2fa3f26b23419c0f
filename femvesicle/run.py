"""Run driver: config → mesh → initial state → steps → run folder.

    run(cfg, out="runs/x")      # from Python
    femvesicle run CONFIG.toml --set time.t_end=1 --out runs/x   # from the shell

Modes (chosen from the config, stated in the log):
- ``time.t_end = 0``: set up the vesicle and write its diagnostics and fields;
- ``physics.fix_membrane = true``: composition only, φ held, u ≡ 0 (section 3.1);
- ``physics.flow = "none"``: membrane and composition steps with u ≡ 0;
- ``physics.flow = "shear"`` or ``"quiescent"``: the coupled stepper (Steps 1–4),
  walls moving at ±γH or at rest.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass
from pathlib import Path

from mpi4py import MPI

from femvesicle import config as _config
from femvesicle.diagnostics import Diagnostics
from femvesicle.initial import initial_state
from femvesicle.io import RunWriter, check_output_dir, logger, setup_logging
from femvesicle.progress import Progress
from femvesicle.solvers import SolverError
from femvesicle.timestep import StepControl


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
    rows: list[dict]
    state: object


def run(cfg=None, out: str | Path | None = None, quiet: bool = False, overwrite: bool = False,
        comm=MPI.COMM_WORLD) -> RunResult:
    """Run one configuration (default: the built-in one) into the folder ``out``."""
    cfg = cfg if cfg is not None else _config.load()
    out = Path(out) if out is not None else Path(comm.bcast(str(default_out()) if comm.rank == 0 else None))
    check_output_dir(comm, out, overwrite)
    setup_logging(comm, quiet, out / "run.log" if comm.rank == 0 else None)
    logger.info("femvesicle run: mode %s, output %s, %d rank(s)", run_mode(cfg), out, comm.size)

    from femvesicle.meshes.box import mesh_from_config

    mesh, _, facet_tags = mesh_from_config(comm, cfg)
    run = _Run(initial_state(mesh, facet_tags, cfg), cfg)
    with RunWriter(comm, out, cfg, mesh, overwrite=overwrite, xdmf=cfg.output.xdmf) as writer:
        row = run.output(writer)
        logger.info("t = 0: volume %.6g, area %.6g, reduced volume %.4f, theta %.2f deg, a_ld %.4f, "
                    "E_total %.6g", row["volume"], row["area"], row["reduced_volume"], row["theta_deg"],
                    row["a_ld"], row["E_total"])
        if run_mode(cfg) != "setup":
            run.start()
            with Progress(comm, cfg.time.t_end, quiet) as bar:
                run.loop(writer, bar)
    logger.info("done: %d output rows in %s", len(run.rows), out)
    return RunResult(out=out, rows=run.rows, state=run.state)


class _Run:
    """What a run rebuilds after re-meshing: the state, its steps and diagnostics."""

    def __init__(self, state, cfg):
        self.state, self.cfg, self.rows = state, cfg, []
        self.diag = Diagnostics(state, cfg)
        self.steps = self.control = None
        self.policy = None
        if cfg.mesh.adapt:
            from femvesicle.adapt import RemeshPolicy

            self.policy = RemeshPolicy(cfg, every=cfg.mesh.remesh_every or None)

    def start(self) -> None:
        self.steps = make_stepper(self.state, self.cfg)
        self.control = StepControl(self.state, self.cfg)
        self.control.start()

    def loop(self, writer, bar) -> None:
        """Steps to time.t_end. Fixed Δt: n = ⌈t_end/Δt⌉ steps, output every output.every.
        time.dt = "auto": StepControl chooses Δt and rejects steps; the steps up to the
        next output time k·output.interval (or t_end) are evened out to land on it."""
        cfg, ctrl = self.cfg, self.control
        t_end, auto, interval = cfg.time.t_end, cfg.time.auto, cfg.output.interval
        n = None if auto else max(1, math.ceil(t_end / cfg.time.dt - 1e-9))
        k, t, j = 0, 0.0, 1  # steps taken, time, index of the next output time (auto)
        while (t < t_end and t_end - t > 1e-12 * t_end) if auto else k < n:
            if auto:  # equal steps up to the next output time: no short step before it
                target = min(j * interval, t_end)
                dt = (target - t) / math.ceil((target - t) / ctrl.dt - 1e-9)
            else:
                dt = cfg.time.dt
            rec, rejected = ctrl.attempt(self.steps, dt)
            if rejected:
                continue
            state = self.state
            if not state.all_finite():  # steps refuse NaN solves; this guards the rest
                raise SolverError(f"non-finite fields after step {k + 1} (t = {t + dt:.6g}); "
                                  f"nothing of this step was written; reduce time.dt")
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
        if auto:
            logger.info("adaptive dt: %d steps accepted, %d rejected", ctrl.accepted, ctrl.rejected)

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
