#!/usr/bin/env bash
# The default MOISST run of benchmarks/accuracy.py, timed on a CUDA machine lent through the `device` tool.
#
# That machine has torch, numpy, scipy, click, rich, pyyaml, pillow and matplotlib but no open3d / trimesh (so it
# cannot render a synthetic scene) and no network. So the scene is made here and travels with the working tree:
#
#   benchmarks/moisst_cuda.sh prepare            # here: converts the scene into .cuda-scenes/ (in .gitignore)
#   device run, carry [".cuda-scenes"]:  benchmarks/moisst_cuda.sh run [--set KEY=VALUE ...]
#
# `run` prints the GPU, the accuracy table row and the per-stage wall times, and leaves the results file
# (accuracy.json) in $OUT (the device tool brings that folder back). Arguments after `run` go to accuracy.py, e.g.
# `--set calibration.iterations=3000` or `--budget short`. PRESET / SEED / LEVEL / DEVICE pick another scene or
# device (`PRESET=tiny DEVICE=cpu benchmarks/moisst_cuda.sh run --budget short` tries the script on a CPU machine).
set -euo pipefail
cd "$(dirname "$0")/.."
PRESET=${PRESET:-default}
SEED=${SEED:-0}
LEVEL=${LEVEL:-2:0.2}
DEVICE=${DEVICE:-cuda}
SCENES=.cuda-scenes
OUT=${OUT:-$SCENES/out}

case "${1:-}" in
  prepare)
    ${PYTHON:-.venv/bin/python} benchmarks/accuracy.py --work "$SCENES" --preset "$PRESET" --seeds "$SEED" \
        --levels "$LEVEL" --scenes-only
    git rev-parse HEAD > "$SCENES/COMMIT"
    du -sh "$SCENES"
    ;;
  run)
    shift
    [ -f "$SCENES/COMMIT" ] || {
      echo "moisst_cuda.sh: no prepared scene in $SCENES; run 'benchmarks/moisst_cuda.sh prepare' here first" \
           "and carry .cuda-scenes" >&2; exit 2; }
    PY=${PYTHON:-python3}
    mkdir -p "$OUT"
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
    # drivepose runs from the checkout, uninstalled: its packages on the path, the optimizer named to the registry
    export PYTHONPATH=$PWD:$PWD/adapters:$PWD/metrics:$PWD/optimizers PYTHONUNBUFFERED=1
    export DRIVEPOSE_PLUGINS="optimizer:moisst=drivepose_optimizers.moisst:MoisstOptimizer"
    DRIVEPOSE_COMMIT=$(cat "$SCENES/COMMIT")
    export DRIVEPOSE_COMMIT
    "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"
    "$PY" benchmarks/accuracy.py --work "$SCENES" --preset "$PRESET" --seeds "$SEED" --levels "$LEVEL" \
        --methods moisst --device "$DEVICE" --out "$OUT/accuracy.json" "$@" 2>&1 | tee "$OUT/log.txt"
    "$PY" - "$OUT/accuracy.json" <<'EOF'
import json, sys
for e in json.load(open(sys.argv[1]))["entries"]:
    n = e["numbers"]
    if n.get("status") == "failed":
        print("failed:", n["failure"])
        continue
    print("device", n["device"], "gpu", e["machine"]["gpu"], "wall_s", n["wall_s"], "peak MB", n["peak_memory_mb"])
    print("stage wall s:", n["stage_wall_s"])
EOF
    ;;
  *)
    echo "usage: benchmarks/moisst_cuda.sh prepare|run [accuracy.py options]   (see the comment at the top)" >&2
    exit 2 ;;
esac
