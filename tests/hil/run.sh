#!/usr/bin/env bash
# One command for the hardware-in-loop tests on SocketCAN vcan0/vcan1 (and the V4L2 camera
# tests on the kernel's vivid driver, which the QEMU guest loads):
#
#   tests/hil/run.sh [ARGS FOR cargo test...]      e.g. tests/hil/run.sh -- --nocapture
#
# - direct mode: the host kernel has SocketCAN (vcan0 and vcan1 exist, or root can create
#   them): `cargo test -p markcell-tests --test hil` runs on the host.
# - qemu mode: otherwise; installs the runner's packages if missing (tests/hil/install-deps.sh)
#   and runs the same test binary inside a throw-away QEMU guest (tests/hil/qemu-runner.sh).
# MARKCELL_HIL_MODE=direct|qemu forces a mode. MARKCELL_HIL_REQUIRED=1 is set for the tests:
# a missing bus fails them instead of skipping. Exit status: that of cargo test.
set -euo pipefail

here=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd -- "$here/../.." && pwd)
cd -- "$repo"

say() { echo "hil: $*" >&2; }
die() { echo "hil: $*" >&2; exit 2; }

command -v cargo >/dev/null || die "cargo not found"

# Interfaces this script created on the host, removed again at exit.
created=()
cleanup() {
    local i
    for i in "${created[@]-}"; do
        if [[ -n "$i" ]]; then ip link del dev "$i" 2>/dev/null || true; fi
    done
}
trap cleanup EXIT

is_vcan() { [[ -d "/sys/class/net/$1" ]] && ip -d link show dev "$1" 2>/dev/null | grep -qw vcan; }

# Can the host run the tests itself? If not, host_can_reason says why.
host_can_reason=
host_has_can() {
    command -v ip >/dev/null || { host_can_reason="no ip(8) on the host"; return 1; }
    if is_vcan vcan0 && is_vcan vcan1; then
        return 0
    fi
    if ((EUID != 0)); then
        host_can_reason="vcan0/vcan1 do not exist and only root may create them"
        return 1
    fi
    modprobe vcan 2>/dev/null || true
    local probe="hilprobe$$"
    probe=${probe:0:15}
    local err
    if ! err=$(ip link add dev "$probe" type vcan 2>&1); then
        err=${err#Error: }
        host_can_reason="the host kernel $(uname -r) cannot create vcan devices: ${err%.}"
        return 1
    fi
    ip link del dev "$probe" 2>/dev/null || true
    local i
    for i in vcan0 vcan1; do
        if [[ ! -d "/sys/class/net/$i" ]]; then
            ip link add dev "$i" type vcan || { host_can_reason="cannot create $i"; return 1; }
            created+=("$i")
        fi
        is_vcan "$i" || { host_can_reason="$i exists but is not a vcan device"; return 1; }
        ip link set dev "$i" up || { host_can_reason="cannot bring $i up"; return 1; }
    done
    return 0
}

mode=${MARKCELL_HIL_MODE:-}
case "$mode" in
    "")
        if host_has_can; then mode=direct; else mode=qemu; fi
        ;;
    direct)
        host_has_can || die "MARKCELL_HIL_MODE=direct, but $host_can_reason"
        ;;
    qemu) ;;
    *) die "MARKCELL_HIL_MODE must be direct or qemu, got '$mode'" ;;
esac

cargo_test=(cargo test -p markcell-tests --test hil)
export MARKCELL_HIL_REQUIRED=1
# Arguments before a "--" are cargo's (also used for the build), the rest the test binary's.
cargo_args=()
while (($#)) && [[ "$1" != -- ]]; do cargo_args+=("$1"); shift; done

start=$(date +%s%N)
if [[ "$mode" == direct ]]; then
    say "mode: direct (the host kernel has SocketCAN; running on the host's vcan0 and vcan1)"
    set +e
    "${cargo_test[@]}" "${cargo_args[@]}" "$@"
    rc=$?
    set -e
else
    say "mode: qemu (${host_can_reason:-forced by MARKCELL_HIL_MODE=qemu}; running the tests in a QEMU guest with vcan0 and vcan1)"
    [[ "$(uname -m)" == x86_64 ]] || die "qemu mode supports x86_64 hosts only (this is $(uname -m))"
    "$here/install-deps.sh"
    # Build first, without the runner, so a compile error reads as one.
    "${cargo_test[@]}" "${cargo_args[@]}" --no-run
    set +e
    # The runner applies to this invocation only (env var scoped to the command).
    CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER="$here/qemu-runner.sh" "${cargo_test[@]}" "${cargo_args[@]}" "$@"
    rc=$?
    set -e
fi
ms=$((($(date +%s%N) - start) / 1000000))
say "mode $mode: cargo test exited with status $rc after $((ms / 1000)).$((ms % 1000 / 100)) s"
exit "$rc"
