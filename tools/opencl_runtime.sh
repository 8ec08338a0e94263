#!/usr/bin/env bash
# Make sure this machine has an OpenCL device that builds the project's kernels (make setup).
#   tools/opencl_runtime.sh PYTHON
# Probes with `flame-tomography devices --require`; when no device works (for example the PoCL
# bundled with pyopencl on a processor its LLVM does not know), installs a CPU runtime:
#   OPENCL_RUNTIME=distro  Debian/Ubuntu's PoCL (apt-get install pocl-opencl-icd; needs root)
#   OPENCL_RUNTIME=intel   Intel's CPU runtime from PyPI into the venv (pip install .[intel-cpu], ~0.9 GB)
#   OPENCL_RUNTIME=none    install nothing: the host path is used
# Default (auto): the distribution's PoCL where apt-get can be run as root, else Intel's runtime.
# Where nothing works afterwards, says that the host path will be used; never fails the setup.
set -u
PY=${1:?usage: tools/opencl_runtime.sh PYTHON}
choice=${OPENCL_RUNTIME:-auto}

probe() { "$PY" -m flame_tomography devices --require --no-timing; }

if probe; then exit 0; fi
echo "opencl: no OpenCL device builds the project's kernels (OPENCL_RUNTIME=$choice)"
if [ "$choice" = auto ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then choice=distro; else choice=intel; fi
fi
case "$choice" in
    distro)
        echo "opencl: installing the distribution's PoCL (pocl-opencl-icd)"
        log=$(mktemp)
        { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq pocl-opencl-icd; } >"$log" 2>&1 \
            || { tail -n 5 "$log"; echo "opencl: apt-get could not install pocl-opencl-icd"; }
        rm -f "$log" ;;
    intel)
        echo "opencl: installing Intel's OpenCL CPU runtime into the venv (pip install .[intel-cpu])"
        "$PY" -m pip install --quiet -e ".[intel-cpu]" || echo "opencl: pip could not install the Intel runtime" ;;
    none) ;;
    *) echo "opencl: OPENCL_RUNTIME=$choice: expected auto, distro, intel or none"; exit 2 ;;
esac
if probe; then exit 0; fi
echo "opencl: still no working OpenCL device: every command runs on the host (assembled matrices on the" \
     "host's threads; docs/getting-started.md, \"OpenCL devices\")"
exit 0
