#!/bin/sh
# /init of the VM's initramfs (static busybox, PID 1). It mounts the host's / read-only over 9p, puts a
# RAM overlay on /tmp, mounts the job folder and the -w folders read-write at their host paths, then
# switch_roots into the host's root and runs the job's start.sh, which powers the VM off when done.
# Anything that fails here powers off at once: the host finds no exit status and reports the VM failed.
/bin/busybox --install -s /bin
export PATH=/bin
fail() { echo "vcan-vm guest: $*"; sync; echo o > /proc/sysrq-trigger; sleep 30; }

mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
while read -r module; do
  insmod "/modules/$module" || fail "insmod $module failed"
done < /modules/order

JOB= RW=
for word in $(cat /proc/cmdline); do
  case $word in
    vmjob=*) JOB=${word#vmjob=} ;;
    vmrw=*) RW=${word#vmrw=} ;;
  esac
done
[ -n "$JOB" ] || fail "no vmjob= on the kernel command line"

P9=trans=virtio,version=9p2000.L,msize=512000
mkdir -p /newroot
# cache=loose: the read-only root is read a lot (python imports) and never changes under the guest.
mount -t 9p -o ro,$P9,cache=loose hostroot /newroot || fail "cannot mount the host's / over 9p"
mount -t proc proc /newroot/proc
mount -t sysfs sys /newroot/sys
mount -t devtmpfs dev /newroot/dev
mkdir -p /newroot/dev/pts /newroot/dev/shm
mount -t devpts devpts /newroot/dev/pts
mount -t tmpfs tmpfs /newroot/dev/shm
mount -t tmpfs tmpfs /newroot/run
# /tmp: the host's /tmp as a read-only lower layer, the guest's writes in RAM (lost at power-off).
mkdir -p /overlay
mount -t tmpfs tmpfs /overlay
mkdir -p /overlay/upper /overlay/work
mount -t overlay -o lowerdir=/newroot/tmp,upperdir=/overlay/upper,workdir=/overlay/work overlay /newroot/tmp \
  || fail "cannot put an overlay on /tmp"
# Read-write folders: no cache, so that what the guest writes is on the host when the VM stops.
mount -t 9p -o $P9 job "/newroot$JOB" || fail "cannot mount the job folder $JOB"
i=0
for dir in $(echo "$RW" | tr ':' ' '); do
  mount -t 9p -o $P9 "rw$i" "/newroot$dir" || fail "cannot mount the read-write folder $dir"
  i=$((i + 1))
done
# The kernel loads modules on demand (AF_CAN, vcan, qdiscs) through this helper: the job's modprobe,
# which reads the modules of the unpacked kernel package rather than the host's /lib/modules.
echo "$JOB/bin/modprobe" > /proc/sys/kernel/modprobe
# switch_root, not chroot: the kernel's usermode helpers (module loading) must run in the new root.
exec switch_root /newroot /bin/sh "$JOB/start.sh"
