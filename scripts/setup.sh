#!/usr/bin/env bash
# Set up refnlos on a fresh Debian/Ubuntu machine: LLVM >= 17 for Dr.Jit, then the package with
# its test and validation extras. Idempotent; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}

# 1. Dr.Jit 1.5 aborts on LLVM <= 16: make sure a libLLVM >= 17 exists (Debian: libllvm19).
if ! "$PY" -c "import runpy,sys; sys.exit(0 if runpy.run_path('refnlos/runtime/backend.py')['find_libllvm']() else 1)"; then
  echo "setup: no libLLVM >= 17 found; installing Debian's libllvm19"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libllvm19
fi

# 2. The package, editable, with tests (dev) and the peer tools for validation.
"$PY" -m pip install -q --disable-pip-version-check -e ".[dev,validation]"
"$PY" -c "import refnlos.runtime.backend as b; print('setup: Dr.Jit LLVM =', b.configure_llvm())"
echo "setup: done"
