# Sourced by the scripts in tests/vm: where the VM's files are kept, and how the scripts speak.

# Kernel, modules and initramfs are kept here between runs (a cold set-up downloads ≈ 90 MB).
VM_CACHE=${HILCTL_VM_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/hilctl-vcan-vm}

# Exit codes of the scripts besides the guest command's own (pytest's are 0-5).
EXIT_TIMEOUT=124      # the VM ran out of time
EXIT_UNAVAILABLE=125  # the VM cannot be set up or started on this machine: nothing was tested

# A busybox that runs without the host's libraries: the initramfs's, and the guest's power switch.
static_busybox() {
  local b
  for b in /bin/busybox /usr/bin/busybox; do
    if [ -x "$b" ] && ! ldd "$b" >/dev/null 2>&1; then echo "$b"; return 0; fi
  done
  return 1
}

say() { printf 'vcan-vm: %s\n' "$*" >&2; }

# Loud on purpose: a CI log must never make "the VM did not run" look like "the tests passed".
banner() {  # TITLE LINE...
  {
    printf '\n%s\n' "########################################################################"
    printf '# vcan-vm: %s\n' "$1"
    shift
    local line
    for line in "$@"; do printf '# %s\n' "$line"; done
    printf '%s\n\n' "########################################################################"
  } >&2
}

unavailable() {
  banner "THE SOCKETCAN (vcan) TESTS DID NOT RUN" "$@"
  exit "$EXIT_UNAVAILABLE"
}
