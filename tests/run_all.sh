#!/usr/bin/env bash
# The test command: the serial suite (not slow), then the MPI subset on 2 ranks.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
python -m pytest -q -m "not slow" --durations=15 "$@"
echo "[tests] MPI subset on 2 ranks"
mpirun -n 2 --oversubscribe python -m pytest -q --color=no -m "mpi and not slow" -p no:cacheprovider "$@"
