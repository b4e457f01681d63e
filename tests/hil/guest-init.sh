#!/bin/busybox sh
# /init of the throw-away QEMU guest built by tests/hil/qemu-runner.sh (busybox ash, PID 1).
#
# 1. loads the kernel modules listed in /modules/order (dependency order, from the runner),
#    each with its parameters from /modules/params (`NAME.ko PARAM=VALUE ...` lines), vivid
#    among them: /dev/video0 appears when the chroot's devtmpfs is mounted
# 2. creates vcan0 and vcan1
# 3. mounts the host's / (9p, read-only) under a tmpfs overlay and prepares a chroot with
#    fresh /proc /sys /dev /dev/shm /dev/pts /tmp /run
# 4. runs the job the runner wrote (cwd, environment, test binary and its args) in the chroot
# 5. writes the job's exit status to the second serial port (/dev/ttyS1 -> host file) and
#    quits QEMU at once through isa-debug-exit (port 0xf4)
#
# The job directory (on the host, seen through the 9p share) comes on the kernel command line
# as hil_job=<dir>: <dir>/init.conf (settings for this script) and <dir>/job.sh (run in the
# chroot: cwd, environment, exec of the test binary).
# Anything that goes wrong here is reported with exit status 125 (distinct from a test failure)
# and a line starting with "hil-init:".

PATH=/bin
export PATH

/bin/busybox mount -t proc proc /proc
/bin/busybox mount -t sysfs sysfs /sys
/bin/busybox mount -t devtmpfs devtmpfs /dev 2>/dev/null
# The serial driver turns \n into \r\n; the host terminal (or a log file) does that itself.
stty -F /dev/console -onlcr 2>/dev/null
stty -F /dev/ttyS1 raw -echo -onlcr 2>/dev/null

verbose=0
job=
for arg in $(cat /proc/cmdline); do
    case "$arg" in
        hil_job=*) job=${arg#hil_job=} ;;
        hil_verbose=1) verbose=1 ;;
    esac
done

say() { [ "$verbose" = 1 ] && echo "hil-init: $*"; }

# Report $1 to the host and leave. Closing /dev/ttyS1 and stty (tcsetattr TCSADRAIN) on the
# console wait until both UARTs have sent everything, so no output is lost at the exit.
report() {
    echo "$1" > /dev/ttyS1
    stty -F /dev/ttyS1 -onlcr 2>/dev/null
    stty -F /dev/console -onlcr 2>/dev/null
    # isa-debug-exit: QEMU exits as soon as a byte lands on port 0xf4.
    printf '\000' | dd of=/dev/port bs=1 seek=244 count=1 conv=notrunc 2>/dev/null
    # Fallbacks if that device is missing: reboot (-no-reboot makes QEMU exit), then panic.
    reboot -f
    sleep 5
    exit 1
}

fail() {
    echo "hil-init: $*"
    report 125
}

[ -n "$job" ] || fail "no hil_job=<dir> on the kernel command line"

say "loading modules"
while read -r mod; do
    [ -n "$mod" ] || continue
    params=
    if [ -r /modules/params ]; then
        params=$(sed -n "s/^$mod //p" /modules/params)
    fi
    # shellcheck disable=SC2086 # the parameters are separate words
    insmod "/modules/$mod" $params || fail "insmod $mod $params failed"
done < /modules/order

ip link set lo up || fail "cannot bring up lo"
for ifc in vcan0 vcan1; do
    ip link add dev "$ifc" type vcan || fail "ip link add dev $ifc type vcan failed"
    ip link set "$ifc" up || fail "ip link set $ifc up failed"
done
say "vcan0 and vcan1 up"

mkdir -p /mnt/lower /mnt/rw /newroot
mount -t 9p -o ro,trans=virtio,version=9p2000.L,msize=262144,cache=loose hostroot /mnt/lower \
    || fail "cannot mount the host's / over 9p (mount_tag hostroot)"
[ -r "/mnt/lower$job/job.sh" ] || fail "job $job/job.sh not visible through the 9p share"
hil_stdout_tty=0 hil_keep='' hil_mkdirs=''
# init.conf sets: hil_stdout_tty (0|1), hil_keep (directories under /tmp to keep visible),
# hil_mkdirs (directories to create in the fresh /tmp).
# shellcheck disable=SC1090
. "/mnt/lower$job/init.conf" || fail "cannot read $job/init.conf"

mount -t tmpfs -o mode=0755 tmpfs /mnt/rw || fail "cannot mount tmpfs for the overlay"
mkdir -p /mnt/rw/upper /mnt/rw/work
mount -t overlay -o lowerdir=/mnt/lower,upperdir=/mnt/rw/upper,workdir=/mnt/rw/work overlay /newroot \
    || fail "cannot mount the overlay over the host's /"

R=/newroot
mount -t proc proc $R/proc || fail "mount $R/proc"
mount -t sysfs sysfs $R/sys || fail "mount $R/sys"
mount -t devtmpfs devtmpfs $R/dev || fail "mount $R/dev"
mkdir -p $R/dev/shm $R/dev/pts
mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs $R/dev/shm || fail "mount $R/dev/shm"
mount -t devpts -o newinstance,ptmxmode=0666 devpts $R/dev/pts 2>/dev/null

# /tmp and /run: fresh and empty (the host's stale files, e.g. iceoryx2 state in /tmp, stay
# out), except the directories under /tmp that the test binary or its cwd live in.
mkdir -p /mnt/keep
n=0
for k in $hil_keep; do
    n=$((n + 1))
    mkdir -p /mnt/keep/$n
    mount --bind "$R$k" /mnt/keep/$n || fail "cannot keep $k visible"
done
mount -t tmpfs -o mode=1777,nosuid,nodev tmpfs $R/tmp || fail "mount $R/tmp"
mount -t tmpfs -o mode=0755,nosuid,nodev tmpfs $R/run || fail "mount $R/run"
n=0
for k in $hil_keep; do
    n=$((n + 1))
    mkdir -p "$R$k"
    mount --move /mnt/keep/$n "$R$k" || fail "cannot keep $k visible"
done
for d in $hil_mkdirs; do
    mkdir -p "$R$d"
done

H=$R/.markcell-hil
mkdir -p $H
cp /bin/busybox $H/busybox || fail "cannot copy busybox into the chroot"
cp "/mnt/lower$job/job.sh" $H/job.sh || fail "cannot copy the job into the chroot"

say "running the job"
# The job's processes are told apart from init's by their root directory.
kill_leftovers() {
    for p in /proc/[0-9]*; do
        [ "$(readlink "$p/root" 2>/dev/null)" = "$R" ] && kill -9 "${p#/proc/}" 2>/dev/null
    done
}
if [ "$hil_stdout_tty" = 1 ]; then
    chroot $R /.markcell-hil/busybox sh /.markcell-hil/job.sh < /dev/null > /dev/console 2>&1 &
    jobpid=$!
    wait $jobpid
    rc=$?
    kill_leftovers
else
    # The host's stdout is not a terminal: give the test a pipe too, so it prints no colours.
    mkfifo /mnt/out
    cat /mnt/out &
    catpid=$!
    chroot $R /.markcell-hil/busybox sh /.markcell-hil/job.sh < /dev/null > /mnt/out 2>&1 &
    jobpid=$!
    wait $jobpid
    rc=$?
    # A process the test left behind would keep the pipe open: end it, then drain the pipe.
    kill_leftovers
    wait $catpid
fi
say "job exited with status $rc"
report "$rc"
