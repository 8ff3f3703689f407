#!/usr/bin/env bash
# The default test run (README's test command runs this after set-up). Slow tests: add `-m slow`.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
exec .venv/bin/python -m pytest "$@"
