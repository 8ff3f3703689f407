#!/usr/bin/env bash
# The default test run (README's test command runs this after set-up). Slow tests: add `-m slow`.
# Tests run in TEST_WORKERS processes (pytest-xdist; default 2, the cores of the machines we test on),
# each on one torch thread: two processes of two OpenMP threads on two cores slow each other down.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
exec .venv/bin/python -m pytest --numprocesses="${TEST_WORKERS:-2}" "$@"
