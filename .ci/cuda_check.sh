#!/usr/bin/env bash
# The CUDA checks of issues 16 and 12 (pixels), for a machine with an NVIDIA GPU and a CUDA build of torch in .venv
# (this project's set-up installs the CPU build; on a GPU machine install a CUDA one first).
# Without a GPU it says so and exits 0. About 5 minutes on one GPU.
set -euo pipefail
cd "$(dirname "$0")/.."
export MUJOCO_GL="${MUJOCO_GL:-egl}"
PY=.venv/bin/python
if ! "$PY" -c 'import torch, sys; sys.exit(0 if torch.cuda.is_available() else 1)'; then
  echo "no CUDA device (or a CPU build of torch): the CUDA checks are skipped"
  exit 0
fi
"$PY" -c 'import torch; print("torch", torch.__version__, "on", torch.cuda.get_device_name(0),
  "capability", torch.cuda.get_device_capability(0))'
# The unit tests of the CUDA path (BC, training, save on CUDA then load on CPU), and the precision tests.
"$PY" -m pytest -q -p no:warnings tests/test_precision.py
# One short training run end to end on the GPU, then its model evaluated on the CPU.
out="$(mktemp -d)/run"
.venv/bin/koi-sb3 train --protocol fixed-variation --steps 2000 --bc-steps 500 --eval-every 1000 \
  --eval-episodes 1 --set device=cuda --set precision=auto --set learning_starts=500 --out "$out"
grep -E '"resolved_(device|precision)"' "$out/config.json"
CUDA_VISIBLE_DEVICES="" .venv/bin/koi-sb3 evaluate "$out/final_model.zip" --episodes 2
# Pixels: the pixel tests, then the pixel cost benchmark with its training part on the GPU.
"$PY" -m pytest -q -p no:warnings tests/test_pixels.py
"$PY" benchmarks/pixels.py --device cuda --train-steps 3000 --learning-starts 1000 --out "$(dirname "$out")/pixels.json"
