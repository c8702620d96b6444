#!/usr/bin/env bash
# run-in-vm.sh [-t SECONDS] [-w DIR]... -- COMMAND
# Runs the shell command COMMAND as root in a fresh QEMU VM booted from what tests/vm/setup.sh cached
# (Debian's kernel: CAN, can-raw and vcan as modules; run setup.sh first). The guest sees the host's /
# read-only (9p), so the repository and its .venv are where they are on the host; /tmp is the host's
# /tmp under a RAM overlay (writes are lost); each -w DIR (absolute, no spaces or colons) is mounted
# read-write, for what must come back (logs, reports). The command starts in the current directory.
# Guest output arrives on stdout. Exit status: the command's; 124 when the VM ran out of time
# (-t, default 900 s); 125 when the VM could not be started or did not finish its job.
# Env: HILCTL_VM_CPUS (2), HILCTL_VM_MEMORY (2G).
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
# shellcheck source=tests/vm/common.sh
. "$HERE/common.sh"

timeout_s=900
rw_dirs=()
while [ $# -gt 0 ]; do
  case $1 in
    -t) timeout_s=$2; shift 2 ;;
    -w) rw_dirs+=("$(cd "$2" && pwd)"); shift 2 ;;
    --) shift; break ;;
    *) break ;;
  esac
done
[ $# -gt 0 ] || { echo "usage: run-in-vm.sh [-t SECONDS] [-w DIR]... -- COMMAND" >&2; exit 2; }

command -v qemu-system-x86_64 >/dev/null && static_busybox >/dev/null \
  || unavailable "QEMU or a static busybox is missing: run tests/vm/setup.sh"
kroot=$VM_CACHE/current-kernel
initrd=$VM_CACHE/current-initramfs
[ -e "$kroot/.complete" ] && [ -e "$initrd" ] || unavailable "no VM kernel in $VM_CACHE: run tests/vm/setup.sh"
kroot=$(cd "$kroot" && pwd -P)  # resolved once: a set-up running meanwhile may switch the links
initrd=$(readlink -f "$initrd")
kernel_version=$(basename "$kroot")

mkdir -p "$VM_CACHE/jobs"
job=$(mktemp -d "$VM_CACHE/jobs/job.XXXXXX")
trap 'rm -rf "$job"' EXIT
mkdir "$job/bin"
# The guest's modprobe (for the kernel's on-demand loading, and for the command): the host's kmod,
# reading the modules of the unpacked kernel package.
printf '#!/bin/sh\nexec %q -d %q "$@"\n' "$(command -v modprobe)" "$kroot" > "$job/bin/modprobe"
chmod 755 "$job/bin/modprobe"
printf '%s\n' "$*" > "$job/command.sh"
{
  echo "# run by /init in the guest, after switch_root into the host's root"
  printf 'export PATH=%q HOME=/tmp LANG=C.UTF-8 TERM=dumb\n' "$job/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
  printf 'cd %q || exit 1\n' "$PWD"
  printf '/bin/sh %q </dev/null\n' "$job/command.sh"
  printf 'echo $? > %q\n' "$job/rc"
  echo "sync"
  # Power off (QEMU exits): busybox's reboot(2) quietly, else sysrq; then no file access until it goes.
  printf '%q poweroff -f 2>/dev/null\n' "$(static_busybox)"
  echo "echo o > /proc/sysrq-trigger"
  echo "while :; do :; done"
} > "$job/start.sh"

virtfs=(-virtfs "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap"
        -virtfs "local,path=$job,mount_tag=job,security_model=none")
rw_list=
for i in "${!rw_dirs[@]}"; do
  virtfs+=(-virtfs "local,path=${rw_dirs[$i]},mount_tag=rw$i,security_model=none")
  rw_list+=${rw_list:+:}${rw_dirs[$i]}
done

# Always TCG: the /dev/kvm of some CI hosts is a paravirtual KVM on which stock kernels hang.
set +e
timeout -k 10 "$timeout_s" qemu-system-x86_64 -accel tcg -cpu max -smp "${HILCTL_VM_CPUS:-2}" \
  -m "${HILCTL_VM_MEMORY:-2G}" -nodefaults -no-reboot -display none -monitor none -serial stdio \
  -kernel "$kroot/boot/vmlinuz-$kernel_version" -initrd "$initrd" \
  -append "console=ttyS0 quiet loglevel=0 panic=-1 tsc=reliable clocksource=tsc mitigations=off vmjob=$job${rw_list:+ vmrw=$rw_list}" \
  "${virtfs[@]}" </dev/null | cat
qemu_status=${PIPESTATUS[0]}
set -e
if [ "$qemu_status" = 124 ] || [ "$qemu_status" = 137 ]; then
  say "the VM did not finish within $timeout_s s"
  exit "$EXIT_TIMEOUT"
fi
if [ ! -s "$job/rc" ]; then
  unavailable "the VM stopped without running its job (QEMU exit status $qemu_status)"
fi
exit "$(cat "$job/rc")"
