#!/usr/bin/env bash
# Installs what building and testing the project needs beyond the Rust toolchain.
# Idempotent; safe to run on a fresh Debian machine as root (CI) or with sudo.
set -euo pipefail

SUDO=""
if [ "$(id -u)" != 0 ] && command -v sudo >/dev/null; then SUDO=sudo; fi
ROOT="$(cd "$(dirname "$0")/.." && pwd)"

# Debian packages: iproute2 for the network-namespace deployment test.
need_apt=()
command -v ip >/dev/null || need_apt+=(iproute2)
command -v openssl >/dev/null || need_apt+=(openssl)
command -v python3 >/dev/null || need_apt+=(python3 python3-pip)
# libhdf5 for the RDT / ALOHA HDF5 export and import (the hdf5-metno crate links it).
[ -e /usr/include/hdf5/serial/hdf5.h ] || [ -e /usr/include/hdf5.h ] || need_apt+=(libhdf5-dev pkg-config)
if [ ${#need_apt[@]} -gt 0 ]; then
  $SUDO apt-get update -qq
  $SUDO apt-get install -y -qq "${need_apt[@]}"
fi

# Python packages for the independent MCAP reader test (the official mcap reader).
if ! python3 -c "import mcap, mcap_protobuf" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check mcap mcap-protobuf-support
fi

# The independent dataset readers of operator-console/tests/datasets.rs: pyarrow (parquet),
# PyAV (the MP4 videos), h5py (the HDF5 episodes).
if ! python3 -c "import pyarrow, av, h5py" 2>/dev/null; then
  python3 -m pip install --quiet --disable-pip-version-check pyarrow av h5py
fi

# The Python package (schemas/python) with its test extras, for tests/tests/python_interop.rs
# (which fails, never skips, without it). Reinstalled every run: the package is the work tree's.
python3 -m pip install --quiet --disable-pip-version-check "$ROOT/schemas/python[test]"
python3 -c "import rdt_schemas, zenoh, numpy, PIL, google.protobuf, pytest, grpc_tools, pyarrow, av, h5py"
echo "setup: dependencies present"
