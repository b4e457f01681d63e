#!/usr/bin/env bash
# Runs one test binary inside a throw-away QEMU guest (Debian's own kernel, TCG) that has
# SocketCAN with vcan0 and vcan1 up and the V4L2 test driver vivid loaded (/dev/video0), and
# returns the binary's exit status.
#
#   tests/hil/qemu-runner.sh BINARY [ARGS...]
#   CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUNNER=tests/hil/qemu-runner.sh cargo test -p markcell-tests --test hil
#
# The guest sees the host's / read-only over 9p under a tmpfs overlay, chroots into it and runs
# BINARY at its own path with ARGS, the current directory and the environment (see
# hil_env_denied below), plus MARKCELL_HIL_GUEST=1, MARKCELL_HIL_REQUIRED=1 and (vivid loaded)
# MARKCELL_HIL_VIVID=1. Writes vanish when the guest ends; the guest has loopback, vcan0, vcan1
# and /dev/video0 only. Output (stdout and stderr merged) appears on stdout.
#
# Exit status: the binary's; 124 when the watchdog killed the guest; 125 when the guest could
# not be set up or reported nothing; 2 for a usage or host-side setup error.
# Environment: see tests/hil/README.md (MARKCELL_HIL_CACHE, MARKCELL_HIL_TIMEOUT, ...).
set -euo pipefail

here=$(cd -- "$(dirname -- "${BASH_SOURCE[0]}")" && pwd)
me=hil-runner

die() { echo "$me: $*" >&2; exit 2; }
note() { echo "$me: $*" >&2; }
verbose=${MARKCELL_HIL_VERBOSE:-0}
vnote() { [[ "$verbose" == 1 ]] && note "$@"; return 0; }

(($# >= 1)) || die "usage: $0 TEST_BINARY [ARGS...]"

bin=$1
shift
if [[ "$bin" != */* ]]; then
    bin=$(command -v -- "$bin") || die "test binary '$1' not found"
fi
[[ "$bin" == /* ]] || bin="$PWD/$bin"
[[ -f "$bin" && -x "$bin" ]] || die "test binary '$bin' does not exist or is not executable"

qemu=${MARKCELL_HIL_QEMU:-qemu-system-x86_64}
command -v -- "$qemu" >/dev/null \
    || die "'$qemu' not found: the HIL tests need QEMU. Install it with tests/hil/install-deps.sh (Debian: apt-get install qemu-system-x86 busybox-static)"
busybox=${MARKCELL_HIL_BUSYBOX:-/bin/busybox}
[[ -x "$busybox" ]] || die "'$busybox' not found: install busybox-static (tests/hil/install-deps.sh)"
for tool in apt-get apt-cache dpkg-deb xz timeout flock sha256sum; do
    command -v "$tool" >/dev/null || die "'$tool' not found: run tests/hil/install-deps.sh"
done

default_cache=${XDG_CACHE_HOME:-${HOME:+$HOME/.cache}}
cache=${MARKCELL_HIL_CACHE:-${default_cache:-/tmp/markcell-hil-cache-$EUID}/markcell-hil}
timeout_s=${MARKCELL_HIL_TIMEOUT:-600}
mem=${MARKCELL_HIL_MEM:-256M}
smp=${MARKCELL_HIL_SMP:-1}
[[ "$timeout_s" =~ ^[0-9]+$ && "$timeout_s" -gt 0 ]] || die "MARKCELL_HIL_TIMEOUT must be a positive number of seconds, got '$timeout_s'"
[[ "$smp" =~ ^[1-9][0-9]*$ ]] || die "MARKCELL_HIL_SMP must be a positive integer, got '$smp'"

# Kernel modules wanted in the guest; their dependencies are added from each .ko's modinfo.
# vivid is the kernel's V4L2 test camera (with videodev, videobuf2, v4l2-tpg, cec, mc).
modules_wanted=(can-dev can can-raw can-bcm can-gw can-isotp vcan vxcan
    virtio_pci 9pnet_virtio 9p overlay vivid)
# Parameters insmod passes (packed into the initramfs as modules/params): one vivid instance
# with a video capture node only (the default also makes output, VBI, radio, SDR, touch and
# metadata nodes), so its capture device is /dev/video0.
declare -A module_params=([vivid]="n_devs=1 node_types=0x1 vid_cap_nr=0")
# The kernel cache holds the modules of this list; another list rebuilds it.
wanted_key="${modules_wanted[*]}"

mkdir -p -- "$cache" || die "cannot create the cache folder $cache (set MARKCELL_HIL_CACHE)"
exec 9>"$cache/lock" || die "cannot write to the cache folder $cache (set MARKCELL_HIL_CACHE)"

# Everything temporary goes into this list and is removed at exit, whatever the exit.
tmp_paths=()
cleanup() { ((${#tmp_paths[@]} == 0)) || rm -rf -- "${tmp_paths[@]}"; }
trap cleanup EXIT

# ---------------------------------------------------------------------------------------------
# Which kernel: the package linux-image-amd64 depends on (looked up each run, as its name
# changes over time). apt-cache takes ~0.5 s here, so the answer is remembered until the apt
# lists change.

lists_fingerprint() {
    # shellcheck disable=SC2012
    { ls -l --time-style=+%s /var/lib/apt/lists/*_Packages* 2>/dev/null || true; echo "${MARKCELL_HIL_KERNEL_PKG:-}"; } \
        | sha256sum | cut -c1-16
}

lookup_kernel() {
    local fp pkg ver line
    fp=$(lists_fingerprint)
    if [[ -r "$cache/lookup" ]] && read -r line pkg ver < "$cache/lookup" && [[ "$line" == "$fp" && -n "$ver" ]]; then
        echo "$pkg $ver"
        return 0
    fi
    if [[ -n "${MARKCELL_HIL_KERNEL_PKG:-}" ]]; then
        pkg=$MARKCELL_HIL_KERNEL_PKG
        ver=$(apt-cache show --no-all-versions "$pkg" 2>/dev/null | awk '/^Version:/ {print $2; exit}')
    else
        # "Depends: linux-image-6.1.0-58-amd64 (= 6.1.194-1)"
        read -r pkg ver < <(apt-cache show --no-all-versions linux-image-amd64 2>/dev/null \
            | sed -n 's/^Depends:.*\(linux-image-[0-9][^ ,]*\) (= \([^)]*\)).*/\1 \2/p' | head -n1) || true
    fi
    [[ -n "${pkg:-}" && -n "${ver:-}" ]] || return 1
    echo "$fp $pkg $ver" > "$cache/lookup.$$" && mv -f "$cache/lookup.$$" "$cache/lookup"
    echo "$pkg $ver"
}

newest_ready_kernel() {
    local d
    # shellcheck disable=SC2045 # newest first; the names are ours (no blanks)
    for d in $(ls -dt "$cache"/linux-image-*/ 2>/dev/null); do
        [[ -f "$d/ready" ]] && { echo "${d%/}"; return 0; }
    done
    return 1
}

use_cached_kernel() { # why
    kdir=$(newest_ready_kernel) || return 1
    note "$1; using the cached kernel $(basename -- "$kdir")"
    kpkg=${kdir##*/}
    kpkg=${kpkg%_*}
    kver=${kdir##*_}
}

if kv=$(lookup_kernel); then
    read -r kpkg kver <<< "$kv"
    kdir="$cache/${kpkg}_${kver}"
else
    # No apt lists: use the newest kernel already in the cache.
    use_cached_kernel "apt-cache found no kernel package ${MARKCELL_HIL_KERNEL_PKG:-for linux-image-amd64}" \
        || die "cannot find the kernel package (apt-cache show linux-image-amd64 found nothing): run 'apt-get update' (tests/hil/install-deps.sh does)"
fi

# ---------------------------------------------------------------------------------------------
# Kernel cache: vmlinux (uncompressed: boots ~2x faster under TCG than the bzImage) and the
# modules the guest needs, decompressed, with their load order. Built once per kernel version.

extract_vmlinux() { # vmlinuz out
    local z=$1 out=$2 off
    # The bzImage holds the compressed kernel at some offset: try each xz, zstd and gzip magic.
    for magic in '\xFD7zXZ\x00:xz -dc --single-stream' '\x28\xB5\x2F\xFD:zstd -dcq' '\x1F\x8B\x08:gzip -dcq'; do
        local pat=${magic%%:*} cmd=${magic#*:}
        command -v "${cmd%% *}" >/dev/null || continue
        while read -r off; do
            tail -c +$((off + 1)) -- "$z" | $cmd > "$out" 2>/dev/null || true
            if [[ "$(head -c 4 -- "$out" | od -An -tx1 | tr -d ' ')" == 7f454c46 ]]; then
                return 0
            fi
        done < <(LC_ALL=C grep -obUaP "$pat" -- "$z" | cut -d: -f1)
    done
    return 1
}

build_kernel_cache() {
    local tmp deb root release mdir
    tmp=$(mktemp -d "$cache/build.XXXXXX")
    tmp_paths+=("$tmp")
    note "first run for $kpkg $kver: downloading and unpacking the kernel (once per kernel version)"
    local aptopt=()
    ((EUID == 0)) && aptopt=(-o APT::Sandbox::User=root)
    download() { (cd -- "$tmp" && apt-get download -qq "${aptopt[@]}" "$kpkg=$kver" >/dev/null); }
    if ! download && ((EUID == 0)) && [[ "${MARKCELL_HIL_APT_UPDATE:-1}" == 1 ]]; then
        # Stale lists name a version the mirror has dropped: refresh them once and look again.
        note "apt-get download failed; running apt-get update once"
        rm -f -- "$cache/lookup"
        if apt-get update -qq >/dev/null 2>&1 && kv=$(lookup_kernel); then
            read -r kpkg kver <<< "$kv"
            kdir="$cache/${kpkg}_${kver}"
            kernel_cache_current && return 0
        fi
        download || true
    fi
    if ! compgen -G "$tmp/*.deb" >/dev/null; then
        # Offline, or the lists name a version the mirror no longer has: an older cached
        # kernel serves as well.
        use_cached_kernel "apt-get download $kpkg=$kver failed" && return 0
        die "apt-get download $kpkg=$kver failed (no network to the Debian mirror, or stale lists: run 'apt-get update')"
    fi
    deb=$(ls "$tmp"/*.deb)
    root="$tmp/root"
    dpkg-deb -x "$deb" "$root" || die "dpkg-deb -x $deb failed"
    rm -f -- "$deb"
    release=$(ls "$root/lib/modules" | head -n1)
    [[ -n "$release" && -f "$root/boot/vmlinuz-$release" ]] || die "$kpkg: no /boot/vmlinuz-* or /lib/modules/* inside the package"
    extract_vmlinux "$root/boot/vmlinuz-$release" "$tmp/vmlinux" \
        || die "cannot extract an uncompressed vmlinux from vmlinuz-$release"

    mdir="$tmp/modules"
    mkdir -p -- "$mdir"
    # index: module name (with '-' and '_' both normalised to '_') -> file
    declare -A file_of=()
    local f name
    while IFS= read -r -d '' f; do
        name=${f##*/}
        name=${name%%.ko*}
        file_of[${name//-/_}]=$f
    done < <(find "$root/lib/modules/$release" -name '*.ko' -print0 -o -name '*.ko.xz' -print0 \
        -o -name '*.ko.zst' -print0 -o -name '*.ko.gz' -print0)
    builtin=" $(sed -e 's#.*/##' -e 's#\.ko.*##' -e 's#-#_#g' "$root/lib/modules/$release/modules.builtin" 2>/dev/null | tr '\n' ' ') "

    declare -A state=()
    local order=()
    plain_ko() { # file -> decompressed .ko on stdout
        case "$1" in
            *.ko.xz) xz -dc -- "$1" ;;
            *.ko.zst) zstd -dcq -- "$1" ;;
            *.ko.gz) gzip -dc -- "$1" ;;
            *) cat -- "$1" ;;
        esac
    }
    visit() { # depth-first: dependencies before the module
        local n=${1//-/_} out deps d
        [[ "${state[$n]:-}" == "done" ]] && return 0
        [[ "${state[$n]:-}" == busy ]] && die "module dependency cycle at $n"
        if [[ -z "${file_of[$n]:-}" ]]; then
            [[ "$builtin" == *" $n "* ]] && { state[$n]="done"; return 0; }
            die "kernel $release has no module $n"
        fi
        state[$n]=busy
        out="$mdir/$n.ko"
        plain_ko "${file_of[$n]}" > "$out" || die "cannot decompress ${file_of[$n]}"
        deps=$(tr '\0' '\n' < "$out" | sed -n 's/^depends=//p' | head -n1)
        for d in ${deps//,/ }; do visit "$d"; done
        state[$n]="done"
        order+=("$n.ko")
    }
    local m
    for m in "${modules_wanted[@]}"; do visit "$m"; done
    printf '%s\n' "${order[@]}" > "$mdir/order"
    echo "$release" > "$tmp/release"

    rm -rf -- "$root"
    local final="$kdir"
    rm -rf -- "$final"
    mkdir -p -- "$final"
    mv -- "$tmp/vmlinux" "$tmp/release" "$mdir" "$final/"
    echo "$wanted_key" > "$final/wanted"
    touch -- "$final/ready"
    # Older kernels are of no further use.
    local old
    for old in "$cache"/linux-image-*; do
        [[ -d "$old" && "$old" != "$final" ]] && rm -rf -- "$old"
    done
    note "kernel $release cached in $final"
}

# The initramfs: busybox, /init (guest-init.sh) and the modules. Rebuilt when any of them changes.
build_initramfs() { # out
    local out=$1 tmp
    tmp=$(mktemp -d "$cache/initramfs.XXXXXX")
    tmp_paths+=("$tmp")
    mkdir -p "$tmp"/{bin,dev,proc,sys,mnt,newroot,modules}
    cp -- "$busybox" "$tmp/bin/busybox"
    local a
    for a in $("$busybox" --list); do
        [[ "$a" == busybox ]] || ln -s busybox "$tmp/bin/$a"
    done
    cp -- "$here/guest-init.sh" "$tmp/init"
    chmod 0755 "$tmp/init"
    cp -- "$kdir"/modules/* "$tmp/modules/"
    local m
    for m in "${!module_params[@]}"; do
        echo "${m//-/_}.ko ${module_params[$m]}"
    done > "$tmp/modules/params"
    tmp_paths+=("$out.tmp")
    (cd -- "$tmp" && find . -mindepth 1 | LC_ALL=C sort | "$busybox" cpio -o -H newc -R 0:0 2>/dev/null) > "$out.tmp" \
        || die "cannot build the initramfs"
    mv -f -- "$out.tmp" "$out"
    rm -rf -- "$tmp"
}

initramfs_key() {
    local m
    {
        sha256sum -- "$here/guest-init.sh" "$kdir/modules/order"
        stat -c '%s %Y' -- "$busybox"
        for m in "${!module_params[@]}"; do echo "$m ${module_params[$m]}"; done | LC_ALL=C sort
    } | sha256sum | cut -c1-16
}

# The kernel cache is there and holds the modules wanted now.
kernel_cache_current() {
    [[ -f "$kdir/ready" && "$(cat -- "$kdir/wanted" 2>/dev/null)" == "$wanted_key" ]]
}

flock 9
if ! kernel_cache_current; then
    [[ -f "$kdir/ready" ]] && note "the cached kernel lacks modules now wanted ($wanted_key): building its cache again"
    build_kernel_cache
fi
initrd="$kdir/initramfs-$(initramfs_key).cpio"
if [[ ! -f "$initrd" ]]; then
    rm -f -- "$kdir"/initramfs-*.cpio
    build_initramfs "$initrd"
    vnote "initramfs built: $initrd"
fi
flock -u 9
exec 9>&-
vmlinux="$kdir/vmlinux"

# ---------------------------------------------------------------------------------------------
# The job: what the guest runs, written where the guest sees it through the 9p share.

jobbase=${TMPDIR:-/tmp}
[[ "$jobbase" =~ ^/[A-Za-z0-9_./+-]*$ && -d "$jobbase" && -w "$jobbase" ]] || jobbase=/tmp
jobdir=$(mktemp -d "$jobbase/markcell-hil.XXXXXX")
tmp_paths+=("$jobdir")
jobdir=$(cd -- "$jobdir" && pwd -P)

q() { local s=${1//\'/\'\\\'\'}; printf "'%s'" "$s"; }

# Variables that describe the host's login session, or carry secrets, stay on the host.
hil_env_denied() {
    case "$1" in
        SSH_* | DISPLAY | WAYLAND_* | XAUTHORITY | XDG_RUNTIME_DIR | XDG_SESSION_* | DBUS_* | TMUX | TMUX_* | STY | WINDOW) return 0 ;;
        GPG_* | KRB5* | SHLVL | PWD | OLDPWD | _ | COLUMNS | LINES | BASH_FUNC_*) return 0 ;;
        *TOKEN* | *SECRET* | *PASSWORD* | *PASSWD* | *CREDENTIAL* | *_KEY | *_KEY_ID | *API_KEY*) return 0 ;;
    esac
    return 1
}

cwd=$(pwd -P)
envargs=()
while IFS= read -r -d '' kv; do
    name=${kv%%=*}
    [[ "$name" =~ ^[A-Za-z_][A-Za-z0-9_]*$ ]] || continue
    [[ "$name" == MARKCELL_HIL_GUEST || "$name" == MARKCELL_HIL_REQUIRED || "$name" == MARKCELL_HIL_HOST_CWD || "$name" == MARKCELL_HIL_VIVID ]] && continue
    hil_env_denied "$name" && continue
    envargs+=("$(q "$kv")")
done < <(env -0)
# The guest always has vcan0 and vcan1: a test that finds them missing must fail, not skip.
# MARKCELL_HIL_HOST_CWD lets a test check that it runs where it was started.
envargs+=("$(q MARKCELL_HIL_GUEST=1)" "$(q MARKCELL_HIL_REQUIRED=1)" "$(q "MARKCELL_HIL_HOST_CWD=$cwd")")
# The guest loads vivid when the kernel cache has it (an older cached kernel, used offline,
# may not): the camera tests fail without it only when this says it is there.
if grep -qx 'vivid.ko' -- "$kdir/modules/order"; then envargs+=("$(q MARKCELL_HIL_VIVID=1)"); fi

argv=("$(q "$bin")")
for a in "$@"; do argv+=("$(q "$a")"); done

# Directories under /tmp (which gets a fresh tmpfs in the guest) that must stay visible.
keep=() mkdirs=()
add_keep() {
    local p=$1 top
    [[ "$p" == /tmp/* ]] || return 0
    top=${p#/tmp/}
    top=/tmp/${top%%/*}
    [[ " ${keep[*]-} " == *" $top "* ]] || keep+=("$top")
}
add_keep "$bin"
add_keep "$cwd"
for p in ${MARKCELL_HIL_KEEP:-}; do add_keep "$p"; done
for k in "${keep[@]-}"; do
    [[ -z "$k" || "$k" =~ ^[A-Za-z0-9_./+-]+$ ]] || die "cannot keep '$k' visible in the guest: only [A-Za-z0-9_./+-] in paths under /tmp"
done
tmpdir_env=${TMPDIR:-}
if [[ "$tmpdir_env" == /tmp/* && "$tmpdir_env" =~ ^[A-Za-z0-9_./+-]+$ ]]; then mkdirs+=("$tmpdir_env"); fi

stdout_tty=0
[[ -t 1 ]] && stdout_tty=1

cat > "$jobdir/init.conf" <<EOF
hil_stdout_tty=$stdout_tty
hil_keep='${keep[*]-}'
hil_mkdirs='${mkdirs[*]-}'
EOF
{
    echo "# generated by tests/hil/qemu-runner.sh; runs in the guest's chroot"
    echo "cd -- $(q "$cwd") || { echo \"hil-init: cannot cd to $(q "$cwd") in the guest\"; exit 125; }"
    echo "exec /.markcell-hil/busybox env -i \\"
    for e in "${envargs[@]}"; do echo "    $e \\"; done
    echo "    ${argv[*]}"
} > "$jobdir/job.sh"
chmod -R a+rX -- "$jobdir"

# ---------------------------------------------------------------------------------------------
# Boot. Flags as measured reliable in shared/design/HIL-VCAN.md.

rcfile="$jobdir/rc"
: > "$rcfile"
append="console=ttyS0 panic=-1 tsc=reliable mitigations=off"
if [[ "$verbose" == 1 ]]; then
    append+=" loglevel=4 hil_verbose=1"
else
    append+=" loglevel=1 quiet"
fi
append+=" hil_job=$jobdir"

# shellcheck disable=SC2054 # the commas are QEMU option syntax
qemu_cmd=("$qemu" -M pc -accel tcg -cpu max -smp "$smp" -m "$mem"
    -nodefaults -no-user-config -display none -no-reboot
    -serial stdio -serial "file:$rcfile"
    -device isa-debug-exit,iobase=0xf4,iosize=4
    -kernel "$vmlinux" -initrd "$initrd" -append "$append"
    -virtfs "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap")
vnote "booting: ${qemu_cmd[*]}"

# The watchdog. --foreground: timeout stays in the caller's process group, so a Ctrl-C on the
# terminal reaches QEMU too. It runs in the background so that a signal to this script
# (Ctrl-C, or a test harness's TERM) is handled at once: passed on to timeout, which passes it
# on to QEMU.
interrupted=
set +e
timeout --foreground -k 10 "$timeout_s" "${qemu_cmd[@]}" < /dev/null &
tpid=$!
trap 'interrupted=1; kill -TERM "$tpid" 2>/dev/null' INT TERM HUP
while :; do
    wait "$tpid"
    qrc=$?
    kill -0 "$tpid" 2>/dev/null || break # still running: wait was cut short by a signal
done
set -e
trap - INT TERM HUP

if [[ -n "$interrupted" ]]; then
    note "interrupted: the guest was stopped"
    exit 130
fi

if ((qrc == 124 || qrc == 137)); then
    note "watchdog: the guest did not finish within ${timeout_s} s (MARKCELL_HIL_TIMEOUT) and was killed"
    exit 124
fi
rc=$(tr -dc '0-9' < "$rcfile")
if [[ -z "$rc" ]]; then
    note "the guest reported no exit status (QEMU exit status $qrc); rerun with MARKCELL_HIL_VERBOSE=1 to see the boot"
    exit 125
fi
((rc == 125)) && note "the guest could not set up or run the test (see the hil-init: line above)"
exit "$rc"
