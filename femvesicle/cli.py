"""Command line: ``femvesicle run [CONFIG.toml] [--set section.key=value ...] [--out DIR]``,
``femvesicle run --resume RUN_DIR [--set ...]``, ``femvesicle config [CONFIG.toml] [--set ...]``,
``femvesicle classify RUN_DIR``, ``femvesicle report RUN_DIR|SWEEP_DIR``,
``femvesicle sweep SWEEP.toml --out DIR ...`` (docs/sweeps.md).

Exit codes (README, "Long runs"):
  0  done (or, with --resume, nothing left to do)
  2  refused before anything was written: a bad configuration, an unusable run folder, a mesh
     too large for the machine (--force builds it anyway), a --resume --set that changes
     more than RESUME_KEYS, no checkpoint to resume from
  3  a solver failed or the fields became non-finite; the rows written so far are kept and a
     checkpoint of the last good state is in RUN_DIR/checkpoints/
  4  interrupted by SIGTERM, SIGINT or SIGUSR1: the current step was finished (a coupled step
     is abandoned within one iteration) and a checkpoint written;
     continue with ``femvesicle run --resume RUN_DIR``
  5  an output or checkpoint file could not be written or read (disk full, every checkpoint
     corrupt, ...); the message names it; earlier checkpoints stay valid
"""
from __future__ import annotations

import argparse
import sys

EXIT_OK, EXIT_REFUSED, EXIT_SOLVER, EXIT_INTERRUPTED, EXIT_IO = 0, 2, 3, 4, 5


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="femvesicle", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a configuration (no CONFIG: the built-in default)")
    r.add_argument("config", nargs="?", help="TOML configuration file (default: the built-in femvesicle/configs/default.toml)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one key (repeatable); VALUE is read as TOML")
    r.add_argument("--out", help="run folder (default runs/run-<time>)")
    r.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")
    r.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    r.add_argument("--force", action="store_true", help="build the mesh even if the size estimate exceeds the "
                   "available memory")
    r.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its newest good "
                   "checkpoint, with its config.toml (--set may change only the end time, output and solver "
                   "settings)")
    c = sub.add_parser("config", help="print the resolved configuration (validated) and the size estimate, and exit")
    c.add_argument("config", nargs="?")
    c.add_argument("--set", dest="overrides", action="append", default=[])
    k = sub.add_parser("classify", help="name the regime of a run (tank treading, swinging, tumbling, "
                       "phase treading, ...) from its diagnostics.csv, with the evidence (docs/regimes.md)")
    k.add_argument("run_dir", metavar="RUN_DIR")
    h = sub.add_parser("report", help="write RUN_DIR/report.html (one run) or the sweep page of a sweep "
                       "folder, and print its path (docs/report.md)")
    h.add_argument("run_dir", metavar="RUN_DIR|SWEEP_DIR")
    h.add_argument("--out", help="HTML file (default RUN_DIR/report.html)")
    s = sub.add_parser("sweep", add_help=False, help="run a parameter sweep, resumable "
                       "(femvesicle sweep --help; docs/sweeps.md)")
    s.add_argument("args", nargs=argparse.REMAINDER)
    return ap


def _classify(run_dir: str) -> int:
    from pathlib import Path

    from femvesicle.regimes import classify, format_classification

    if not (Path(run_dir) / "diagnostics.csv").is_file():
        print(f"femvesicle classify: {run_dir} has no diagnostics.csv", file=sys.stderr)
        return EXIT_REFUSED
    print(format_classification(classify(run_dir)))
    return EXIT_OK


def _report(run_dir: str, out: str | None) -> int:
    from femvesicle.sweep import is_sweep_dir, write_sweep_report

    if is_sweep_dir(run_dir):
        if out is not None:
            print("femvesicle report: --out is for one run; a sweep page is SWEEP_DIR/report.html",
                  file=sys.stderr)
            return EXIT_REFUSED
        print(write_sweep_report(run_dir))
        return EXIT_OK
    from femvesicle.report import report_command

    return report_command(run_dir, out)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["sweep"]:  # its own parser (femvesicle sweep --help)
        from femvesicle.sweep import sweep_command

        return sweep_command(argv[1:])
    args = _parser().parse_args(argv)
    # These read files only: no MPI, no JIT.
    if args.cmd == "classify":
        return _classify(args.run_dir)
    if args.cmd == "report":
        return _report(args.run_dir, args.out)
    from mpi4py import MPI

    from femvesicle.io import quiet_jit_logging

    quiet_jit_logging()

    from femvesicle.checkpoint import CheckpointError
    from femvesicle.config import ConfigError, load
    from femvesicle.io import OutputError
    from femvesicle.meshes.box import MeshError
    from femvesicle.run import Interrupted
    from femvesicle.solvers import SolverError

    comm = MPI.COMM_WORLD

    def say(msg: str) -> None:
        if comm.rank == 0:
            print(f"femvesicle: {msg}", file=sys.stderr, flush=True)

    try:
        from femvesicle.config import DEFAULT_RUN

        if args.cmd == "run" and args.resume is not None:
            if args.config is not None or args.out is not None or args.overwrite:
                raise ConfigError("--resume RUN_DIR takes the configuration and the folder from RUN_DIR: "
                                  "give no CONFIG, --out or --overwrite (changes: --set)")
            from femvesicle.run import resume

            resume(args.resume, args.overrides, quiet=args.quiet, comm=comm)
            return EXIT_OK
        path = args.config if args.config is not None or args.cmd == "config" else DEFAULT_RUN
        cfg = load(path, args.overrides)
        if args.cmd == "config":
            from femvesicle.meshes.box import estimate_line, size_guard

            est = size_guard(cfg, comm, force=True)
            if comm.rank == 0:
                avail = est["available_bytes"]
                print(cfg.to_toml())
                print(f"# {estimate_line(est)}; available: "
                      f"{'?' if avail is None else f'{avail / 1e9:.3g} GB'} ({est['available_source']})")
            return EXIT_OK
        from femvesicle.run import run

        run(cfg, out=args.out, quiet=args.quiet, overwrite=args.overwrite, comm=comm, force=args.force)
    except (ConfigError, OutputError, MeshError) as e:
        say(f"error: {e}")
        return EXIT_REFUSED
    except Interrupted as e:
        say(str(e))
        return EXIT_INTERRUPTED
    except SolverError as e:
        say(f"solver failed: {e} (rows written so far are kept)")
        return EXIT_SOLVER
    except CheckpointError as e:
        say(f"checkpoint error: {e}")
        return EXIT_IO
    except OSError as e:
        say(f"I/O error: {e}")
        return EXIT_IO
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
