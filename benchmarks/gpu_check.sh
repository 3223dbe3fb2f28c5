#!/usr/bin/env bash
# GPU device check (issue 6): on a machine with an NVIDIA GPU, install what is missing, run the
# Warp-vs-CPU parity test on the GPU, measure env steps/s at 1024/4096/16384 envs (physics only and
# with PPO), train coffee/grasp_lift with the gpu preset for a few minutes, print a table.
# Budget: ~8 minutes once the packages are there. Usage:
#   benchmarks/gpu_check.sh [--train-minutes 4]
# Offline machines: put the wheels (mixline's dependencies, mujoco-warp, warp-lang) in $WHEELS.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if ! "$PY" -c "import mujoco_warp, mixline" 2>/dev/null; then
  if [ -n "${WHEELS:-}" ]; then
    "$PY" -m pip install -q --no-index --find-links "$WHEELS" -e ".[gpu]"
  else
    "$PY" -m pip install -q -e ".[gpu]"
  fi
fi
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
exec "$PY" benchmarks/gpu_check.py --out "${OUT:-.}/gpu_check.json" "$@"
