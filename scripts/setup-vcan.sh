#!/usr/bin/env bash
# Create and bring up a virtual SocketCAN interface (default vcan0). Idempotent.
#
#   scripts/setup-vcan.sh [DEV]
#
# Needs root (uses sudo when not root) and a kernel with the vcan module. Where the
# kernel has none (containers, these build machines), run the SocketCAN tier inside
# user-mode Linux instead (scripts/uml-vcan.sh CMD...) or use the loopback bridge
# (-i remote -c ws://127.0.0.1:PORT/, see runtime/bus.py RemoteBridge).
set -euo pipefail

dev="${1:-vcan0}"
sudo=""
if [ "$(id -u)" -ne 0 ]; then
    sudo="sudo"
fi
me="setup-vcan.sh"
way_out="use scripts/uml-vcan.sh CMD... or the loopback bridge (-i remote -c ws://127.0.0.1:PORT/)"

if ! command -v ip >/dev/null 2>&1; then
    echo "$me: 'ip' not found; install iproute2" >&2
    exit 1
fi

if ip link show "$dev" >/dev/null 2>&1; then
    if ! ip -details link show "$dev" | grep -qw vcan; then
        echo "$me: $dev exists but is not a vcan interface; name another one" >&2
        exit 1
    fi
else
    # The module may be built in, or modprobe may be absent in a container: try, then judge by 'ip'.
    $sudo modprobe vcan 2>/dev/null || true
    if ! err=$($sudo ip link add dev "$dev" type vcan 2>&1); then
        echo "$me: cannot create $dev: ${err:-unknown error}; this kernel has no vcan support; $way_out" >&2
        exit 1
    fi
fi
$sudo ip link set up "$dev"
echo "$me: $dev is up"
