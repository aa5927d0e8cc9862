#!/usr/bin/env bash
# The default MOISST run of benchmarks/moisst_accuracy.py, timed on a CUDA machine lent through the `device` tool.
#
# That machine has torch, numpy, scipy, click, rich, pyyaml, pillow and matplotlib but no open3d / trimesh (so it
# cannot render a synthetic scene) and no network. So the scene is made here and travels with the working tree:
#
#   benchmarks/moisst_cuda.sh prepare            # here: renders default-seed0 into .cuda-scenes/ (42 MB, in .gitignore)
#   device run, carry [".cuda-scenes"]:  benchmarks/moisst_cuda.sh run
#
# `run` prints the GPU, the accuracy table row and the per-stage wall times, and leaves the result JSON and the
# error-vs-time curve in $OUT (the device tool brings that folder back). PRESET / SEED / DEVICE pick another scene
# or device (e.g. `PRESET=tiny DEVICE=cpu benchmarks/moisst_cuda.sh run` to try the script on a CPU machine).
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${PRESET:-default}
SEED=${SEED:-0}
DEVICE=${DEVICE:-cuda}
SCENES=.cuda-scenes
OUT=${OUT:-/tmp/moisst-cuda}

case "${1:-}" in
  prepare)
    ${DRIVEPOSE:-.venv/bin/drivepose} convert synthetic --out "$SCENES/$PRESET-seed$SEED" --preset "$PRESET" --seed "$SEED"
    du -sh "$SCENES"
    ;;
  run)
    [ -f "$SCENES/$PRESET-seed$SEED/scene.json" ] || {
      echo "moisst_cuda.sh: no scene at $SCENES/$PRESET-seed$SEED; run 'benchmarks/moisst_cuda.sh prepare' here first" \
           "and carry .cuda-scenes" >&2; exit 2; }
    PY=${PYTHON:-python3}
    mkdir -p "$OUT"
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    # drivepose runs from the checkout (no install: its dependencies are already on that machine)
    export PYTHONPATH=$PWD:$PWD/adapters:$PWD/metrics:$PWD/optimizers PYTHONUNBUFFERED=1
    "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
    "$PY" benchmarks/moisst_accuracy.py --preset "$PRESET" --seeds "$SEED" --scenes "$SCENES" --out "$OUT" \
        --device "$DEVICE" --label "$DEVICE" 2>&1 | tee "$OUT/log.txt"
    "$PY" - "$OUT" <<'EOF'
import json, sys
from pathlib import Path
for f in sorted(Path(sys.argv[1]).glob("moisst_*.json")):
    for r in json.loads(f.read_text()):
        print(f.name, "device", r["device"], "wall_s", round(r["wall_s"], 1), "peak MB", r["peak_memory_mb"])
        print("stage wall s:", r["stage_wall_s"])
EOF
    ;;
  *)
    echo "usage: benchmarks/moisst_cuda.sh prepare|run   (see the comment at the top)" >&2; exit 2 ;;
esac
