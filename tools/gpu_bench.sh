#!/usr/bin/env bash
# The paper-size three-camera benchmark on a GPU machine with no network, in one command:
#   tools/gpu_bench.sh [--wheels DIR] [--out FILE] [--device SPEC] [--tiny]
#
# 1. Python: uses $PYTHON (default python3) if it already has numpy, scipy and pyopencl;
#    otherwise makes a venv ($GPU_BENCH_VENV, default /tmp/flame_tomo_gpu_venv) and installs
#    them offline from the wheels in DIR (default build/wheels), fetched beforehand on a
#    machine with network for CPython 3.12 manylinux x86_64 with:
#      python -m pip download --only-binary=:all: --python-version 3.12 --implementation cp \
#        --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux_2_28_x86_64 \
#        -d build/wheels "numpy<2" scipy pyopencl tqdm
#    (52 MB; matplotlib and OpenImageIO are not needed by this benchmark).
# 2. Driver: lists /etc/OpenCL/vendors, clinfo and nvidia-smi where present; where no .icd
#    names NVIDIA's library but libnvidia-opencl.so.1 is installed, registers it through
#    OCL_ICD_VENDORS (pyopencl's bundled ICD loader reads it).  Refuses, with the reason, when
#    no OpenCL device matches --device.
# 3. Runs tools/gpu_bench.py (build the three models, forward+adjoint of each, one FISTA
#    iteration, then the kernels' roofline of the 40³ set-up and of the paper plenoptic camera)
#    and writes one JSON (default out/gpu_bench.json).
# --tiny: the set-up at 12³ voxels, e.g. `tools/gpu_bench.sh --tiny --device cpu` on any CPU.
set -euo pipefail

ROOT=$(cd "$(dirname "$0")/.." && pwd)
WHEELS="$ROOT/build/wheels"
OUT="$ROOT/out/gpu_bench.json"
DEVICE=gpu
TINY=()
PY=${PYTHON:-python3}
VENV=${GPU_BENCH_VENV:-/tmp/flame_tomo_gpu_venv}

while [ $# -gt 0 ]; do
    case "$1" in
        --wheels) WHEELS=$2; shift 2 ;;
        --out) OUT=$2; shift 2 ;;
        --device) DEVICE=$2; shift 2 ;;
        --tiny) TINY=(--tiny); shift ;;
        -h|--help) sed -n '2,20p' "$0"; exit 0 ;;
        *) echo "error: gpu_bench.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
done

echo "== python"
if "$PY" -c "import numpy, scipy, pyopencl" 2>/dev/null; then
    echo "using $("$PY" -c 'import sys; print(sys.executable)') (numpy, scipy, pyopencl present)"
else
    if ! ls "$WHEELS"/*.whl >/dev/null 2>&1; then
        echo "error: $PY lacks numpy/scipy/pyopencl and there are no wheels in $WHEELS;" \
             "fetch them with the pip download command at the top of this script" >&2
        exit 2
    fi
    "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --no-index --find-links "$WHEELS" "numpy<2" scipy pyopencl tqdm
    PY="$VENV/bin/python"
    echo "installed from $WHEELS into $VENV"
fi
"$PY" --version

echo "== OpenCL driver"
ls -l /etc/OpenCL/vendors 2>/dev/null || echo "(no /etc/OpenCL/vendors)"
command -v nvidia-smi >/dev/null && nvidia-smi -L || echo "(no nvidia-smi)"
if ! grep -qsi nvidia /etc/OpenCL/vendors/*.icd 2>/dev/null; then
    lib=$(ldconfig -p 2>/dev/null | awk '/libnvidia-opencl\.so\.1/ {print $NF; exit}')
    if [ -n "${lib:-}" ]; then
        icd=$(mktemp -d)
        echo "$lib" > "$icd/nvidia.icd"
        export OCL_ICD_VENDORS="$icd"
        echo "registered $lib through OCL_ICD_VENDORS=$icd"
    fi
fi
command -v clinfo >/dev/null && clinfo -l || echo "(no clinfo)"
"$PY" - "$DEVICE" <<'EOF'
import sys
import pyopencl as cl
try:
    platforms = cl.get_platforms()
except cl.LogicError:
    platforms = []
devices = [(p.name.strip(), d) for p in platforms for d in p.get_devices()]
for p, d in devices:
    print(f"{p}: {d.name.strip()} ({cl.device_type.to_string(d.type)}, {d.global_mem_size / 2**30:.1f} GiB, "
          f"driver {d.driver_version})")
spec = sys.argv[1].lower()
kinds = {"gpu": cl.device_type.GPU, "cpu": cl.device_type.CPU}
ok = [d for _, d in devices if (d.type & kinds[spec]) if spec in kinds] if spec in kinds else \
     [d for _, d in devices if spec.isdigit() or spec in d.name.lower()]
if not ok:
    sys.exit(f"error: no OpenCL device matches {sys.argv[1]!r} (install the vendor's OpenCL driver: "
             "NVIDIA's ships libnvidia-opencl.so.1 and /etc/OpenCL/vendors/nvidia.icd)")
EOF

echo "== benchmark"
PP=$(mktemp -d)
ln -s "$ROOT" "$PP/flame_tomography"
mkdir -p "$(dirname "$OUT")"
cd "$ROOT"
PYTHONPATH="$PP" FLAME_TOMO_DEVICE="$DEVICE" "$PY" "$ROOT/tools/gpu_bench.py" --device "$DEVICE" --json "$OUT" "${TINY[@]}"
