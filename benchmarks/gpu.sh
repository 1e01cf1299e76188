#!/usr/bin/env bash
# The GPU figures in one short run (a few minutes on an H100): what one GPU box can serve.
#
#   bash benchmarks/gpu.sh                 # after `make setup`; installs nothing
#   PY=/path/to/python bash benchmarks/gpu.sh
#
# 1. the driver: nvidia-smi (driver and the CUDA version it supports), then whether this venv's torch can use it;
#    the torch wheels `make setup` installs are CUDA 13 builds, so a driver older than CUDA 13 needs a torch build
#    for its CUDA (the README's "GPU" section says how); the script says so and stops with status 3;
# 2. `python -m benchmarks gpu`: CLIP ViT-B-32 fp16 at N = 8, 16, 32 (batched and one crop at a time), one call on
#    8 robots' frames, OWL-ViT base on the band (benchmarks/bench_gpu.py);
# 3. `python -m benchmarks pipeline` with the scorers on the GPU (REFLEXNAV_BENCH_DEVICE=cuda): capture to command
#    by stage, over zenoh.
# Tables on stdout and JSON under benchmarks/results/ (gpu.json, pipeline.json); BENCH_QUICK=1 for fewer repeats.
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
QUICK=${BENCH_QUICK:+--quick}
SECONDS=0

echo "== nvidia-smi =="
if ! command -v nvidia-smi >/dev/null 2>&1; then
    echo "gpu.sh: no nvidia-smi: no NVIDIA driver on this machine, nothing to measure" >&2
    exit 2
fi
nvidia-smi || { echo "gpu.sh: nvidia-smi failed: the driver is not usable" >&2; exit 2; }
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv
driver_cuda=$(nvidia-smi | sed -n 's/.*CUDA Version: *\([0-9.]*\).*/\1/p' | head -1)

echo "== torch =="
"$PY" - "$driver_cuda" <<'EOF'
import sys

import torch

driver_cuda = sys.argv[1] or "unknown"
built = torch.version.cuda or "none (a CPU build)"
print(f"torch {torch.__version__}, built for CUDA {built}; the driver supports CUDA {driver_cuda}")
if not torch.cuda.is_available():
    def major_minor(v):
        try:
            return tuple(int(x) for x in v.split(".")[:2])
        except ValueError:
            return None
    old = major_minor(driver_cuda) and torch.version.cuda and major_minor(driver_cuda) < major_minor(torch.version.cuda)
    if old:
        tag = "cu" + driver_cuda.replace(".", "")[:3]
        print(
            f"gpu.sh: this driver runs CUDA {driver_cuda} but torch was built for CUDA {torch.version.cuda}: install a torch "
            f"build for the driver, e.g. {sys.executable} -m pip install torch==2.14.1 torchvision==0.29.1 "
            f"--index-url https://download.pytorch.org/whl/{tag} (README, 'On a GPU'), or update the driver",
            file=sys.stderr,
        )
    else:
        print("gpu.sh: torch sees no CUDA device (a CPU build of torch, or CUDA_VISIBLE_DEVICES hides it)", file=sys.stderr)
    sys.exit(3)
print(f"device 0: {torch.cuda.get_device_name(0)}, capability {torch.cuda.get_device_capability(0)}")
EOF
status=$?
[ $status -eq 0 ] || exit $status

echo "== scorers on the GPU =="
"$PY" -m benchmarks gpu $QUICK || exit 1
echo "== pipeline, scorers on the GPU =="
REFLEXNAV_BENCH_DEVICE=cuda "$PY" -m benchmarks pipeline $QUICK || exit 1
echo "gpu.sh: done in ${SECONDS} s"
