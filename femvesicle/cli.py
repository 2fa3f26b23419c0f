"""Command line: ``femvesicle run [CONFIG.toml] [--set section.key=value ...] [--out DIR]``."""
from __future__ import annotations

import argparse
import sys


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="femvesicle", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run a configuration (no CONFIG: the built-in default)")
    r.add_argument("config", nargs="?", help="TOML configuration file (default: the built-in femvesicle/configs/default.toml)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one key (repeatable); VALUE is read as TOML")
    r.add_argument("--out", help="run folder (default runs/run-<time>)")
    r.add_argument("--overwrite", action="store_true", help="replace an earlier run in --out")
    r.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    c = sub.add_parser("config", help="print the resolved configuration (validated) and exit")
    c.add_argument("config", nargs="?")
    c.add_argument("--set", dest="overrides", action="append", default=[])
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from mpi4py import MPI

    from femvesicle.io import quiet_jit_logging

    quiet_jit_logging()

    from femvesicle.config import ConfigError, load
    from femvesicle.io import OutputError
    from femvesicle.meshes.box import MeshError
    from femvesicle.solvers import SolverError

    comm = MPI.COMM_WORLD
    try:
        from femvesicle.config import DEFAULT_RUN

        path = args.config if args.config is not None or args.cmd == "config" else DEFAULT_RUN
        cfg = load(path, args.overrides)
        if args.cmd == "config":
            if comm.rank == 0:
                print(cfg.to_toml())
            return 0
        from femvesicle.run import run

        run(cfg, out=args.out, quiet=args.quiet, overwrite=args.overwrite, comm=comm)
    except (ConfigError, OutputError, MeshError) as e:
        if comm.rank == 0:
            print(f"femvesicle: error: {e}", file=sys.stderr)
        return 2
    except SolverError as e:
        if comm.rank == 0:
            print(f"femvesicle: solver failed: {e} (rows written so far are kept)", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
