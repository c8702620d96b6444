#!/usr/bin/env bash
# Prepares what tests/vm/run-in-vm.sh boots, for hosts whose kernel has no CAN support:
#  - host tools from Debian packages: QEMU (qemu-system-x86), a static busybox for the initramfs
#    (busybox-static), kmod (modprobe/depmod for the guest's modules), cpio; installed with apt-get
#    when run as root, otherwise named so that you can install them;
#  - Debian's stock kernel (linux-image-amd64: CAN, can-raw, vcan, 9p, virtio and overlay as modules),
#    downloaded and unpacked into the cache, never installed on the host;
#  - a small initramfs (tests/vm/guest-init.sh as /init).
# Idempotent: with everything cached it only checks. HILCTL_VM_KERNEL_DEB=/path/to/linux-image-*.deb
# uses that kernel package instead of asking apt (e.g. on a distribution other than Debian).
# Exit status: 0 ready; 125 cannot be set up here (the message says why).
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
# shellcheck source=tests/vm/common.sh
. "$HERE/common.sh"

missing_packages() {
  command -v qemu-system-x86_64 >/dev/null || echo qemu-system-x86
  static_busybox >/dev/null || echo busybox-static
  { command -v depmod && command -v modprobe; } >/dev/null || echo kmod
  command -v cpio >/dev/null || echo cpio
  command -v ip >/dev/null || echo iproute2
}

apt_update_done=
apt_update() {
  [ -n "$apt_update_done" ] && return 0
  apt_update_done=1
  apt-get update -qq -o DPkg::Lock::Timeout=300
}

mapfile -t missing < <(missing_packages)
if [ "${#missing[@]}" -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    say "installing ${missing[*]} (apt-get)"
    apt_update || unavailable "apt-get update failed: cannot install ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      -o DPkg::Lock::Timeout=300 "${missing[@]}" >/dev/null \
      || unavailable "apt-get install ${missing[*]} failed"
  else
    unavailable "missing on this machine: ${missing[*]}" \
      "install them (Debian/Ubuntu: sudo apt-get install --no-install-recommends ${missing[*]})" \
      "and run this again"
  fi
  mapfile -t missing < <(missing_packages)
  [ "${#missing[@]}" = 0 ] || unavailable "still missing after apt-get install: ${missing[*]}"
fi

mkdir -p "$VM_CACHE/kernel"
# One set-up at a time per cache (CI runs may overlap on one machine); VMs already running are never
# disturbed: a kernel or initramfs, once complete, is not changed or removed.
exec 9>"$VM_CACHE/setup.lock"
flock 9

# The kernel package: the one linux-image-amd64 points to now, else the newest one already cached.
unpack_kernel() {  # DEB -> prints the kernel version, after unpacking the package into the cache
  local deb=$1 version dest
  version=$(dpkg-deb -f "$deb" Package)
  version=${version#linux-image-}
  version=${version%-unsigned}
  dest=$VM_CACHE/kernel/$version
  if [ ! -f "$dest/.complete" ]; then
    rm -rf "$dest"
    dpkg-deb -x "$deb" "$dest"
    depmod -b "$dest" "$version"
    touch "$dest/.complete"
  fi
  echo "$version"
}

kernel_version=
if [ -n "${HILCTL_VM_KERNEL_DEB:-}" ]; then
  [ -f "$HILCTL_VM_KERNEL_DEB" ] || unavailable "HILCTL_VM_KERNEL_DEB=$HILCTL_VM_KERNEL_DEB: no such file"
  kernel_version=$(unpack_kernel "$HILCTL_VM_KERNEL_DEB")
elif command -v apt-cache >/dev/null; then
  wanted() { apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}'; }
  package=$(wanted || true)
  if [ -z "$package" ] && [ "$(id -u)" = 0 ]; then
    apt_update || true
    package=$(wanted || true)
  fi
  if [ -n "$package" ] && [ -f "$VM_CACHE/kernel/${package#linux-image-}/.complete" ]; then
    kernel_version=${package#linux-image-}
  elif [ -n "$package" ]; then
    say "downloading $package (≈ 70 MB, once)"
    download=$(mktemp -d "$VM_CACHE/download.XXXXXX")
    if (cd "$download" && apt-get download -qq "$package" 2>&1 | grep -v "unsandboxed" >&2 || true) \
        && ls "$download"/*.deb >/dev/null 2>&1; then
      kernel_version=$(unpack_kernel "$download"/*.deb)
    else
      say "apt-get download $package failed"
    fi
    rm -rf "$download"
  fi
fi
if [ -z "$kernel_version" ]; then  # offline or no apt: any kernel unpacked earlier will do
  kernel_version=$(find "$VM_CACHE/kernel" -mindepth 2 -maxdepth 2 -name .complete -printf '%h\n' 2>/dev/null \
                   | xargs -r -n1 basename | sort -V | tail -1)
fi
[ -n "$kernel_version" ] || unavailable "no kernel for the VM: apt cannot find linux-image-amd64 here" \
  "(set HILCTL_VM_KERNEL_DEB to a Debian linux-image .deb)"
kroot=$VM_CACHE/kernel/$kernel_version
[ -f "$kroot/boot/vmlinuz-$kernel_version" ] || unavailable "$kroot has no boot/vmlinuz-$kernel_version"

# The initramfs, rebuilt whenever guest-init.sh or the kernel changes.
init_sum=$(cat "$HERE/guest-init.sh" "$0" | sha256sum | cut -c1-12)
initrd=$VM_CACHE/initramfs-$kernel_version-$init_sum.cpio.gz
if [ ! -f "$initrd" ]; then
  build=$(mktemp -d)
  trap 'rm -rf "$build"' EXIT
  mkdir -p "$build"/{bin,dev,proc,sys,modules}
  cp "$(static_busybox)" "$build/bin/busybox"
  ln -s busybox "$build/bin/sh"  # /init's interpreter; /init installs the other applets itself
  cp "$HERE/guest-init.sh" "$build/init"
  chmod 755 "$build/init"
  # What the guest needs before it can see the host's root: virtio PCI, 9p over virtio, overlayfs.
  for module in virtio_pci 9pnet_virtio 9p overlay; do
    modprobe -d "$kroot" -S "$kernel_version" --show-depends "$module"
  done | awk '$1 == "insmod" && !seen[$2]++ {print $2}' > "$build/modules/paths"
  while read -r path; do
    name=$(basename "$path")
    name=${name%.xz}
    name=${name%.zst}
    case $path in
      *.ko) cp "$path" "$build/modules/$name" ;;
      *.ko.xz) xz -dc "$path" > "$build/modules/$name" ;;
      *.ko.zst) zstd -qdc "$path" > "$build/modules/$name" ;;
      *) unavailable "unexpected module file $path" ;;
    esac
    echo "$name" >> "$build/modules/order"
  done < "$build/modules/paths"
  rm "$build/modules/paths"
  (cd "$build" && find . | cpio -o -H newc --quiet | gzip -1) > "$initrd.part"
  mv "$initrd.part" "$initrd"
fi

# Switched atomically (rename), for a VM starting meanwhile.
ln -sfn "kernel/$kernel_version" "$VM_CACHE/.current-kernel" && mv -Tf "$VM_CACHE/.current-kernel" "$VM_CACHE/current-kernel"
ln -sfn "$(basename "$initrd")" "$VM_CACHE/.current-initramfs" \
  && mv -Tf "$VM_CACHE/.current-initramfs" "$VM_CACHE/current-initramfs"
say "ready: kernel $kernel_version, cache $VM_CACHE"
