#!/usr/bin/env bash
# Builds `neft` with candle's CUDA backend (`--features cuda`), on a machine
# with or without a GPU, without a system CUDA toolkit:
#   - installs NVIDIA's CUDA 13.0 toolkit wheels (nvcc, headers, the runtime,
#     cuBLAS, cuRAND, NVRTC; all pinned) into a virtual environment,
#     $CUDA_VENV (default: target/cuda-venv), once;
#   - adds the unversioned .so links the linker needs, and a link-time stub
#     of the driver library libcuda.so (lib/stubs, as in a CUDA toolkit);
#   - compiles the kernels for compute capability $CUDA_COMPUTE_CAP
#     (default 90: H100/H200) and runs
#     cargo build --release --locked -p pipeline --features cuda
#     (extra arguments are passed on to cargo).
# CUDA 13.0 needs an NVIDIA driver of CUDA 13.0 or newer where it runs.
# The binary links libcuda.so.1 (the NVIDIA driver) and the CUDA 13 libraries
# (libcudart, libcublas, libcublasLt, libcurand) dynamically, so it starts only
# where both are found, e.g. with LD_LIBRARY_PATH=<the lib dir printed below>
# on a machine with the driver installed; elsewhere use the default CPU build.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
VENV=${CUDA_VENV:-$PWD/target/cuda-venv}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}

PKGS=(
  nvidia-cuda-nvcc==13.0.88
  nvidia-cuda-crt==13.0.88
  nvidia-nvvm==13.0.88
  nvidia-cuda-runtime==13.0.96
  nvidia-cuda-cccl==13.0.85
  nvidia-cuda-nvrtc==13.0.88
  nvidia-cublas==13.0.2.14
  nvidia-curand==10.4.0.35
)

if [ ! -x "$VENV/bin/python" ]; then
  "$PY" -m venv "$VENV"
fi
have=$("$VENV/bin/python" -m pip freeze --disable-pip-version-check 2>/dev/null || true)
for p in "${PKGS[@]}"; do
  if ! grep -qxi "$p" <<<"$have"; then
    "$VENV/bin/python" -m pip install --disable-pip-version-check -q "${PKGS[@]}"
    break
  fi
done

CUDA=$("$VENV/bin/python" -c 'import os, nvidia; print(os.path.join(list(nvidia.__path__)[0], "cu13"))')
[ -x "$CUDA/bin/nvcc" ] || { echo "build-cuda.sh: no nvcc in $CUDA/bin" >&2; exit 1; }

# The wheels ship only versioned libraries (libcudart.so.13, ...); `-lcudart`
# needs libcudart.so.
for lib in cudart cublas cublasLt curand nvrtc; do
  real=$(cd "$CUDA/lib" && ls "lib$lib.so."* 2>/dev/null | grep -E "^lib$lib\.so\.[0-9]+$" | head -n1)
  [ -n "$real" ] || { echo "build-cuda.sh: lib$lib.so.* missing in $CUDA/lib" >&2; exit 1; }
  ln -sfn "$real" "$CUDA/lib/lib$lib.so"
done

# Link-time stand-in for the driver's libcuda.so.1 (soname kept, so the real
# driver library is loaded at run time): one function per driver API entry
# point declared in cuda.h, each returning CUDA_ERROR_STUB_LIBRARY (34).
stub="$CUDA/lib/stubs/libcuda.so"
if [ ! -f "$stub" ]; then
  mkdir -p "$CUDA/lib/stubs"
  tmp=$(mktemp -d)
  echo '#include <cuda.h>' | cc -E -P -I"$CUDA/include" -x c - \
    | grep -oE '\bcu[A-Z][A-Za-z0-9_]*[[:space:]]*\(' | tr -d '( \t' | sort -u \
    | awk '{ printf "int %s(void) { return 34; }\n", $1 }' >"$tmp/stub.c"
  cc -shared -fPIC -O1 -Wl,-soname,libcuda.so.1 -o "$tmp/libcuda.so" "$tmp/stub.c"
  mv "$tmp/libcuda.so" "$stub"
  rm -rf "$tmp"
fi

export PATH="$CUDA/bin:$PATH"
export CUDA_HOME="$CUDA" CUDA_PATH="$CUDA" CUDA_ROOT="$CUDA"
export NVCC="$CUDA/bin/nvcc"
export LIBRARY_PATH="$CUDA/lib:$CUDA/lib/stubs${LIBRARY_PATH:+:$LIBRARY_PATH}"
echo "build-cuda.sh: nvcc $("$NVCC" --version | sed -n 's/.*release \([0-9.]*\),.*/\1/p'), sm_$CUDA_COMPUTE_CAP, CUDA libraries in $CUDA/lib"

cargo build --release --locked -p pipeline --features cuda "$@"
echo "build-cuda.sh: run with LD_LIBRARY_PATH=$CUDA/lib"
