#!/usr/bin/env bash
# Installs what the QEMU vcan runner (tests/hil/qemu-runner.sh) and the HIL test build need on
# Debian 12. Idempotent: installs nothing when every tool is already there.
#   qemu-system-x86  the emulator (TCG; no KVM needed)
#   busybox-static   the guest's init, shell, insmod, ip, mount, cpio (static: no host libs in the initramfs)
#   xz-utils         xz, to unpack vmlinux out of vmlinuz and .ko.xz modules
#   libclang1, libclang-common-N-dev
#                    libclang and its compiler headers, for bindgen: the `v4l` crate (the camera's
#                    V4L2 bindings, built into the HIL tests) generates them from linux/videodev2.h
#                    (linux-libc-dev, which libc6-dev brings). N is the version libclang1 depends on
#                    (14 on Debian 12); `libclang-dev` works too but pulls ~240 MB more.
#   coreutils (timeout), dpkg (dpkg-deb), apt (apt-get download) are part of every Debian base system.
# Usage: tests/hil/install-deps.sh [--check]   (--check: report what is missing, install nothing)
set -euo pipefail

check_only=0
[[ "${1:-}" == "--check" ]] && check_only=1

# package -> a file that proves it is installed
declare -A probe=(
    [qemu-system-x86]=/usr/bin/qemu-system-x86_64
    [busybox-static]=/bin/busybox
    [xz-utils]=/usr/bin/xz
)

missing=()
for pkg in qemu-system-x86 busybox-static xz-utils; do
    f=${probe[$pkg]}
    if [[ ! -x "$f" ]]; then
        missing+=("$pkg")
    elif [[ "$pkg" == busybox-static ]] && ! file -L "$f" 2>/dev/null | grep -q 'statically linked' \
            && ! dpkg-query -W -f='${Status}' busybox-static 2>/dev/null | grep -q 'ok installed'; then
        # /bin/busybox from the dynamic "busybox" package cannot run in the initramfs.
        missing+=("$pkg")
    fi
done
# libclang for bindgen: the shared library and the compiler's own headers (stddef.h).
if ! compgen -G '/usr/lib/llvm-*/lib/libclang*.so*' >/dev/null \
        || ! compgen -G '/usr/lib/llvm-*/lib/clang/*/include/stddef.h' >/dev/null; then
    if [[ -n "${LIBCLANG_PATH:-}" ]]; then
        : # the caller points bindgen at a libclang of its own
    else
        clang_ver=$(apt-cache depends libclang1 2>/dev/null | sed -n 's/.*Depends: libclang1-\([0-9][0-9]*\).*/\1/p' | head -n1)
        missing+=(libclang1 "libclang-common-${clang_ver:-14}-dev")
    fi
fi
for tool in apt-get dpkg-deb timeout; do
    command -v "$tool" >/dev/null || { echo "install-deps: '$tool' is missing; this script expects a Debian base system" >&2; exit 1; }
done

# The runner looks the guest kernel up with apt-cache and fetches it with apt-get download:
# without package lists (a freshly cleaned image) that finds nothing.
lists_missing=0
compgen -G '/var/lib/apt/lists/*_Packages*' >/dev/null || lists_missing=1

if ((${#missing[@]} == 0 && lists_missing == 0)); then
    echo "install-deps: qemu-system-x86, busybox-static, xz-utils, libclang already installed"
    exit 0
fi
if ((check_only)); then
    ((${#missing[@]} == 0)) || echo "install-deps: missing: ${missing[*]} (run tests/hil/install-deps.sh as root)" >&2
    ((lists_missing == 0)) || echo "install-deps: no apt package lists (run apt-get update)" >&2
    exit 1
fi

sudo=()
if ((EUID != 0)); then
    command -v sudo >/dev/null || { echo "install-deps: need root (or sudo) to install: ${missing[*]}" >&2; exit 1; }
    sudo=(sudo)
fi
export DEBIAN_FRONTEND=noninteractive
# Refresh the package lists when they are absent or older than a day (a fresh CI box may have none).
if [[ -z "$(find /var/lib/apt/lists -maxdepth 1 -name '*_Packages*' -mtime -1 -print -quit 2>/dev/null)" ]]; then
    echo "install-deps: apt-get update"
    "${sudo[@]}" apt-get update -qq
fi
if ((${#missing[@]})); then
    echo "install-deps: installing ${missing[*]}"
    "${sudo[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
echo "install-deps: done"
