#!/usr/bin/env bash
# Installs Debian's OpenBLAS (pthread build, runtime kernel selection incl. AVX-512) for the
# optional `openblas` feature of policy-service:
#   policy-service/scripts/install-openblas.sh
#   cargo build --release -p policy-service --features openblas
set -euo pipefail
if [ -e /usr/lib/x86_64-linux-gnu/libopenblas.so ] || ldconfig -p 2>/dev/null | grep -q 'libopenblas\.so '; then
  echo "libopenblas already installed"
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then SUDO="sudo"; fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libopenblas-dev
