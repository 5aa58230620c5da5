#!/usr/bin/env bash
# `make test-vcan`: the socketcan-marked tests on a real SocketCAN vcan0, inside a Linux kernel that has
# one. Our host kernel has no AF_CAN, so this boots Debian's User-Mode Linux kernel (package
# user-mode-linux: the same kernel, net/can and vcan code, run as a host process; no KVM needed, and
# unlike a TCG-emulated QEMU guest the Python stack runs at near host speed). The guest sees the host's
# filesystem read-only (hostfs), writes only into $VSTB_VCAN_OUT, and runs ci/vcan_guest.sh as init.
#
# Installs what is missing (apt: user-mode-linux, can-utils, kmod, iproute2) when root with apt-get; prints one
# "test-vcan: SKIPPED: <why>" line and exits 0 where no VM can be started; otherwise exits with the
# guest's pytest status. Results: $VSTB_VCAN_OUT (default out/vcan): console.log, junit.xml,
# interop.json, the campaign's reports and MCAPs, candump logs.
set -uo pipefail

REPO=$(cd "$(dirname "$0")/.." && pwd)
OUT=${VSTB_VCAN_OUT:-$REPO/out/vcan}
PY=$REPO/.venv/bin/python
GUEST_TIMEOUT_S=${VSTB_VCAN_TIMEOUT_S:-1500}
GUEST_MEM=${VSTB_VCAN_MEM:-2G}
# The guest is one CPU whose every system call is a few host context switches, so on a loaded host it
# stalls for seconds (a 5 s stall loses the conductor's command authority); a higher priority keeps
# it near one host core. It makes no difference on an idle CI machine.
GUEST_NICE=${VSTB_VCAN_NICE:--10}
START=$(date +%s)

skip() { echo "test-vcan: SKIPPED: $*; the socketcan tests did not run"; exit 0; }

[ "$(id -u)" = 0 ] || skip "not root (installing packages and booting the VM need root)"
[ -x "$PY" ] || { echo "test-vcan: no $PY; run make test-vcan (it installs the venv first)" >&2; exit 2; }

missing=()
command -v linux.uml >/dev/null || missing+=(user-mode-linux)
{ command -v candump && command -v canplayer; } >/dev/null || missing+=(can-utils)
command -v modprobe >/dev/null || missing+=(kmod)  # the guest loads vcan and can-raw with the host's modprobe
command -v ip >/dev/null || missing+=(iproute2)
if [ ${#missing[@]} -gt 0 ]; then
    command -v apt-get >/dev/null || skip "${missing[*]} missing and no apt-get to install them"
    echo "test-vcan: installing ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    apt-get install -y -q "${missing[@]}" >/dev/null \
        || { apt-get update -q >/dev/null && apt-get install -y -q "${missing[@]}" >/dev/null; } \
        || skip "apt-get could not install ${missing[*]}"
fi

KERNEL=$(command -v linux.uml)
RELEASE=$("$KERNEL" --version 2>/dev/null | head -n1)
MODULES=/usr/lib/uml/modules/$RELEASE
[ -f "$MODULES/modules.dep" ] || skip "no modules for the UML kernel $RELEASE in $MODULES"

rm -rf "$OUT" && mkdir -p "$OUT"
# The guest cannot write bytecode (read-only root): compile it here once.
"$PY" -m compileall -q -x '/\.venv/' "$REPO" >/dev/null
UML_DIR=$(mktemp -d /tmp/vstb-uml-XXXXXX)

echo "test-vcan: booting User-Mode Linux $RELEASE ($KERNEL, mem $GUEST_MEM, nice $GUEST_NICE);" \
     "console: $OUT/console.log"
# Unknown NAME=VALUE boot parameters reach init as its environment.
nice -n "$GUEST_NICE" timeout --kill-after=15 "$GUEST_TIMEOUT_S" "$KERNEL" \
    mem="$GUEST_MEM" root=/dev/root rootfstype=hostfs rootflags=/ ro quiet \
    init="$REPO/ci/vcan_guest.sh" uml_dir="$UML_DIR" umid="vstb-vcan-$$" con=null con0=null,fd:1 \
    VSTB_REPO="$REPO" VSTB_VCAN_OUT="$OUT" VSTB_UML_MODULES="$MODULES" \
    </dev/null 2>&1 | tee "$OUT/console.log"
uml_status=${PIPESTATUS[0]}
rm -rf "$UML_DIR"

status=$(cat "$OUT/status" 2>/dev/null || true)
elapsed=$(( $(date +%s) - START ))
case "$status" in
    "") skip "the UML kernel did not reach its init (exit $uml_status); see $OUT/console.log" ;;
    exit\ *) rc=${status#exit } ;;
    *) echo "test-vcan: FAILED: the guest stopped before it finished (last state '$status', exit $uml_status," \
            "timeout ${GUEST_TIMEOUT_S} s)"
       exit 1 ;;
esac
if [ -f "$OUT/interop.json" ]; then
    echo "--- candump vs MCAP, export and replay ($OUT/interop.json):"
    cat "$OUT/interop.json"
fi
echo "test-vcan: guest pytest exit $rc, ${elapsed} s wall (boot, tests, halt); results in $OUT"
exit "$rc"
