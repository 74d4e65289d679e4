#!/usr/bin/env bash
# Hardware-path tests on a real Linux CAN and I2C stack: the build machines' kernel has no CAN, so
# this boots a Debian kernel in QEMU (TCG software emulation), with vcan and i2c-stub loaded, and
# runs the test binaries inside it — all of them in one boot. Installs what it needs from Debian's
# packages (qemu-system-x86, busybox-static, cpio, the kernel package) when they are missing.
#
# On a developer machine without qemu (and no root/apt to install it) it skips with a message;
# with CI=true a VM that cannot be installed or booted is a failure.
#
#   tests/vm/run.sh            build, boot, run everything, exit with the tests' status
#   OSL_VM_ACCEL=kvm ...       use KVM where it works (not on the development VM: nested PVM hangs)
#   OSL_VM_SKIP="a b" ...      leave these tests out (names, space-separated)
#   OSL_VM_CPU=max ...         the emulated CPU model under TCG (default qemu64)
#   OSL_VM_ENV="K=V ..."       environment for the tests in the guest
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=$PWD
WORK=$ROOT/target/vm
mkdir -p "$WORK"
CI=${CI:-false}
ACCEL=${OSL_VM_ACCEL:-tcg}
BOOT_TIMEOUT_S=${OSL_VM_TIMEOUT_S:-330}

say() { echo "vm: $*"; }
fail() { echo "vm: FAILED: $*" >&2; exit 1; }
skip_or_fail() {
  if [ "$CI" = "true" ]; then fail "$*"; fi
  say "SKIPPED: $* (set CI=true to make this a failure)"
  exit 0
}

# --- packages -------------------------------------------------------------------------------
installed() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q 'ok installed'; }
missing=()
command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
# The static build: it is copied into the guest alone, without libraries.
installed busybox-static || missing+=(busybox-static)
command -v cpio >/dev/null || missing+=(cpio)
apt_updated=false
apt_update() {
  if [ "$apt_updated" = false ]; then
    say "apt-get update"
    DEBIAN_FRONTEND=noninteractive apt-get update -qq >/dev/null
    apt_updated=true
  fi
}
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt_update
    say "installing ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
      || skip_or_fail "cannot install ${missing[*]}"
  else
    skip_or_fail "missing ${missing[*]} and no root apt-get to install them"
  fi
fi
BUSYBOX=$(dpkg -L busybox-static | grep -m1 '/bin/busybox$')

# --- kernel ---------------------------------------------------------------------------------
KDIR=$WORK/kernel
if ! ls "$KDIR"/boot/vmlinuz-* >/dev/null 2>&1; then
  command -v apt-get >/dev/null || skip_or_fail "no apt-get to download a Debian kernel"
  pkg=$(apt-cache depends linux-image-amd64 2>/dev/null | sed -n 's/.*Depends: \(linux-image-[0-9].*\)/\1/p' | head -1)
  if [ -z "$pkg" ]; then
    apt_update
    pkg=$(apt-cache depends linux-image-amd64 | sed -n 's/.*Depends: \(linux-image-[0-9].*\)/\1/p' | head -1)
  fi
  [ -n "$pkg" ] || skip_or_fail "no Debian linux-image-amd64 package found"
  say "downloading $pkg"
  rm -rf "$KDIR.tmp" && mkdir -p "$KDIR.tmp"
  (cd "$KDIR.tmp" && apt-get download -qq "$pkg" 2>/dev/null) || skip_or_fail "cannot download $pkg"
  dpkg-deb --fsys-tarfile "$KDIR.tmp"/*.deb | tar -x -C "$KDIR.tmp" ./boot ./lib/modules
  rm -f "$KDIR.tmp"/*.deb
  rm -rf "$KDIR" && mv "$KDIR.tmp" "$KDIR"
fi
VMLINUZ=$(ls "$KDIR"/boot/vmlinuz-* | head -1)
KVER=${VMLINUZ##*/vmlinuz-}
MODS=$KDIR/lib/modules/$KVER/kernel

# --- binaries -------------------------------------------------------------------------------
say "building test binaries"
# The README's target selection (whole workspace, all targets): it reuses what the test step
# built. A `-p` or `--bins` selection resolves features differently and recompiles tract and burn.
cargo build --release --workspace --all-targets -q
ARTIFACTS=$(cargo test --release --workspace --no-run --message-format=json -q 2>/dev/null)
test_exes() { # $1 = package, $2 = integration test target: prints its executable
  printf '%s\n' "$ARTIFACTS" | python3 -c '
import json, sys
pkg, name = sys.argv[1], sys.argv[2]
for line in sys.stdin:
    try:
        m = json.loads(line)
    except ValueError:
        continue
    t = m.get("target") or {}
    if (m.get("reason") == "compiler-artifact" and m.get("executable")
            and t.get("name") == name and "test" in t.get("kind", [])
            and ("#" + pkg + "@") in m.get("package_id", "")):
        print(m["executable"])
' "$1" "$2"
}
VM_TESTS=()
for spec in "osl-can vcan" "osl-sensors i2c_stub" "osl-system-tests can_vm" "osl-system-tests no_alloc_can" \
            "osl-system-tests dephy_vm"; do
  set -- $spec
  exe=$(test_exes "$1" "$2") || fail "building $1 --test $2"
  [ -n "$exe" ] || fail "no test executable for $1 --test $2"
  VM_TESTS+=("$2:$exe")
done

# --- initramfs ------------------------------------------------------------------------------
R=$WORK/root
rm -rf "$R" && mkdir -p "$R"/{bin,dev,proc,sys,tmp,run,mods,t/deps}
cp "$BUSYBOX" "$R/bin/busybox"
for app in sh ip insmod mount mkdir poweroff cat echo sleep i2cset i2cget i2cdetect ls uname; do
  ln -s busybox "$R/bin/$app"
done
for m in net/can/can.ko net/can/can-raw.ko drivers/net/can/dev/can-dev.ko drivers/net/can/vcan.ko \
         drivers/i2c/i2c-dev.ko drivers/i2c/i2c-stub.ko; do
  [ -f "$MODS/$m" ] || fail "kernel $KVER has no $m"
  cp "$MODS/$m" "$R/mods/"
done
copy_with_libs() { # $1 = binary, $2 = destination path inside the root
  cp "$1" "$R$2"
  strip --strip-debug "$R$2" 2>/dev/null || true
  ldd "$1" 2>/dev/null | grep -o '/[^ ]*' | while read -r lib; do
    [ -e "$R$lib" ] || { mkdir -p "$R$(dirname "$lib")"; cp -L "$lib" "$R$lib"; }
  done
}
for t in "${VM_TESTS[@]}"; do
  copy_with_libs "${t#*:}" "/t/deps/${t%%:*}"
done
# The binaries of the same build as the tests (CARGO_TARGET_DIR when a shared cache is used).
BIN_DIR="${CARGO_TARGET_DIR:-target}/release"
for b in osl-hwio osl-ak-sim osl-actpack-sim osl-supervisor osl-infer osl-logger; do
  [ -x "$BIN_DIR/$b" ] || fail "$BIN_DIR/$b not built"
  copy_with_libs "$BIN_DIR/$b" "/t/$b"
done
# The Dephy library double beside them, where the tests' bin_dir() finds it (osl-hwio loads it).
[ -f "$BIN_DIR/libfx_double.so" ] || fail "$BIN_DIR/libfx_double.so not built"
copy_with_libs "$BIN_DIR/libfx_double.so" "/t/libfx_double.so"
skip=""
for t in ${OSL_VM_SKIP-}; do skip="$skip --skip $t"; done
{
  echo '#!/bin/sh'
  echo 'mount -t proc proc /proc; mount -t sysfs sys /sys; mount -t devtmpfs dev /dev'
  echo 'mkdir -p /dev/shm; mount -t tmpfs tmp /tmp; mount -t tmpfs shm /dev/shm'
  echo 'mkdir -p /dev/pts; mount -t devpts -o ptmxmode=0666 devpts /dev/pts'
  echo 'for m in can can-raw can-dev vcan i2c-dev; do insmod /mods/$m.ko || echo "insmod $m failed"; done'
  # Register files where the leg's I2C devices sit: IMUs 0x28/0x29, encoders 0x40-0x42, strain
  # amplifier 0x66.
  echo 'insmod /mods/i2c-stub.ko chip_addr=0x28,0x29,0x40,0x41,0x42,0x66 || echo "insmod i2c-stub failed"'
  echo 'export PATH=/bin HOME=/tmp RUST_BACKTRACE=1'
  for kv in ${OSL_VM_ENV-}; do echo "export $kv"; done
  echo 'rc=0'
  for t in "${VM_TESTS[@]}"; do
    n=${t%%:*}
    echo "echo \"=== vm test $n\""
    echo "/t/deps/$n --ignored --test-threads=1 --nocapture $skip || rc=1"
  done
  echo 'echo "OSL-VM-EXIT=$rc"'
  echo 'poweroff -f'
} > "$R/init"
chmod +x "$R/init"
(cd "$R" && find . | cpio -o -H newc --quiet | gzip -1) > "$WORK/initrd.gz"
say "initramfs $(du -h "$WORK/initrd.gz" | cut -f1), kernel $KVER"

# --- boot -----------------------------------------------------------------------------------
LOG=$WORK/console.log
say "booting ($ACCEL)"
start=$(date +%s)
set +e
if [ "$ACCEL" = kvm ]; then accel=(-enable-kvm -cpu host); else accel=(-accel tcg -cpu "${OSL_VM_CPU:-qemu64}"); fi
# Two vCPUs: the paper leg's supervised run has the simulated ActPacks' 1 ms steps beside the
# whole stack, more than one emulated CPU gives them in time.
timeout "$BOOT_TIMEOUT_S" qemu-system-x86_64 "${accel[@]}" -m 1024 -smp 2 \
  -kernel "$VMLINUZ" -initrd "$WORK/initrd.gz" \
  -append "console=ttyS0 rdinit=/init panic=-1 quiet" \
  -nographic -no-reboot -monitor none -serial stdio </dev/null >"$LOG" 2>&1
qrc=$?
set -e
secs=$(( $(date +%s) - start ))
# The guest's test output, without the kernel's boot chatter.
sed -n '/=== vm test/,$p' "$LOG" | tr -d '\r'
rc=$(tr -d '\r' <"$LOG" | sed -n 's/^OSL-VM-EXIT=\([0-9]*\)$/\1/p' | tail -1)
if [ -z "$rc" ]; then
  tail -30 "$LOG" >&2
  fail "the VM did not finish (qemu exit $qrc after ${secs}s; full console log in target/vm/console.log)"
fi
say "VM run took ${secs}s, tests exit $rc"
exit "$rc"
