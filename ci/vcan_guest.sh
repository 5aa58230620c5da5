#!/bin/sh
# init (PID 1) of the `make test-vcan` guest, started by ci/vcan_vm.sh inside User-Mode Linux.
# Environment from the boot line: VSTB_REPO, VSTB_VCAN_OUT (the only writable host folder),
# VSTB_UML_MODULES (the kernel's modules). Creates vcan0, runs the socketcan-marked tests, writes
# "exit <pytest status>" to $VSTB_VCAN_OUT/status and powers off.
PATH=/usr/sbin:/usr/bin:/sbin:/bin
export PATH

say() { echo "vcan-guest: $*"; }
finish() {
    echo "exit $1" > "$VSTB_VCAN_OUT/status"
    sync
    poweroff -f
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t tmpfs tmpfs /tmp
case "$VSTB_REPO" in /tmp/*)  # a checkout under /tmp (a CI clone): the tmpfs just hid it, show it again
    mkdir -p "$VSTB_REPO" && mount -r -t hostfs -o "$VSTB_REPO" none "$VSTB_REPO" \
        || { say "cannot mount $VSTB_REPO"; poweroff -f; } ;;
esac
mount -t tmpfs tmpfs /run
mkdir -p /dev/shm && mount -t tmpfs tmpfs /dev/shm
mount -t hostfs -o "$VSTB_VCAN_OUT" none "$VSTB_VCAN_OUT" || { say "cannot mount $VSTB_VCAN_OUT"; poweroff -f; }
echo "booted" > "$VSTB_VCAN_OUT/status"
say "kernel $(uname -r), up $(cut -d' ' -f1 /proc/uptime) s"

mkdir -p "/tmp/modules/lib/modules"
ln -s "$VSTB_UML_MODULES" "/tmp/modules/lib/modules/$(uname -r)"
modprobe -d /tmp/modules vcan && modprobe -d /tmp/modules can-raw || { say "modprobe vcan/can-raw failed"; finish 3; }
ip link set lo up
ip link add dev vcan0 type vcan && ip link set up vcan0 || { say "cannot create vcan0"; finish 3; }
say "$(ip -brief link show vcan0)"

cd "$VSTB_REPO" || finish 3
export HOME=/tmp MPLCONFIGDIR=/tmp/matplotlib PYTHONDONTWRITEBYTECODE=1 VSTB_VCAN_OUT
say "pytest -m socketcan"
.venv/bin/python -m pytest -m socketcan -p no:cacheprovider -rP \
    --junitxml="$VSTB_VCAN_OUT/junit.xml" tests
rc=$?
say "pytest exit $rc, up $(cut -d' ' -f1 /proc/uptime) s"
finish "$rc"
