#!/bin/sh
# Runs inside the VM, as root, from the repository (tests/vm/run-vcan-tests starts it):
# guest-vcan-tests.sh VENV RESULTS [PYTEST ARGS...]
# Brings vcan0 up, then runs the vcan tests once with the repository's venv. RESULTS is a read-write
# folder shared with the host: junit XML and the tests' temporary folders (logs of the runs) end up there.
set -eu
venv=$1 results=$2
shift 2
modprobe vcan
ip link add dev vcan0 type vcan
ip link set vcan0 mtu 72  # CAN FD frames too (canbus-fd); classic frames pass as before
ip link set up vcan0
echo "vcan-vm guest: $(uname -r), $(nproc) CPUs, vcan0 up (MTU $(cat /sys/class/net/vcan0/mtu))"
# The repository is read-only here: no bytecode, no pytest cache. A missing vcan0 must fail, not skip.
export PYTHONDONTWRITEBYTECODE=1 HILCTL_REQUIRE_VCAN=1
# The kernels the host compiled for a generic CPU (run-vcan-tests), so no process here compiles them.
export NUMBA_CACHE_DIR="$results/numba-cache" NUMBA_CPU_NAME=generic
exec "$venv/bin/python" -m pytest tests/test_vcan.py -m vcan -p no:cacheprovider -rfEs \
  --basetemp "$results/tmp" --junitxml "$results/junit.xml" "$@"
