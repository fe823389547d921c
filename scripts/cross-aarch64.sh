#!/usr/bin/env bash
# Cross-builds mowam-run for aarch64-unknown-linux-gnu (Jetson) with a glibc floor of 2.35
# (JetPack 6 / Ubuntu 22.04), checks the floor, runs what can run under qemu-aarch64, and
# builds and checks the arm64 .deb.
#
#   scripts/cross-aarch64.sh            # everything (what CI runs)
#   scripts/cross-aarch64.sh build      # only the binary + glibc check
#   MOWAM_ORT_API=24 scripts/cross-aarch64.sh   # for an ONNX Runtime 1.24 (23: 1.23) on the robot
#
# Installs what it needs, pinned: the Rust target, zig (PyPI `ziglang`) and cargo-zigbuild
# (PyPI `cargo-zigbuild`) into .cross/venv, and Debian's qemu-user,
# binutils-aarch64-linux-gnu (strip, for the package), and Debian's arm64 (multiarch) GStreamer
# libraries, which the `gstreamer` feature links against, with libc6:arm64 (the aarch64 loader
# and libc that qemu-aarch64 runs programs against).
# Output: target/aarch64-unknown-linux-gnu/release/mowam-run and target/deb/mowam_*_arm64.deb.
set -euo pipefail
cd "$(dirname "$0")/.."

ZIGLANG_VERSION=0.15.2
CARGO_ZIGBUILD_VERSION=0.24.1
GLIBC_FLOOR=2.35
TARGET=aarch64-unknown-linux-gnu
what=${1:-all}
# The Jetson build has the GStreamer camera source (CSI cameras come only through
# nvarguscamerasrc).
features=(--features gstreamer)
if [ -n "${MOWAM_ORT_API:-}" ]; then
    features=(--no-default-features --features "api-${MOWAM_ORT_API},gstreamer")
fi

step() { printf '\n== %s\n' "$*"; }

step "tools (zig ${ZIGLANG_VERSION}, cargo-zigbuild ${CARGO_ZIGBUILD_VERSION}, qemu-user)"
rustup target add "$TARGET" >/dev/null 2>&1 || rustup target add "$TARGET"
venv=.cross/venv
if ! "$venv/bin/python" -c "import ziglang" 2>/dev/null \
    || [ "$("$venv/bin/cargo-zigbuild" --version 2>/dev/null | awk '{print $2}')" != "$CARGO_ZIGBUILD_VERSION" ]; then
    python3 -m venv "$venv"
    "$venv/bin/pip" install -q "ziglang==${ZIGLANG_VERSION}" "cargo-zigbuild==${CARGO_ZIGBUILD_VERSION}"
fi
export PATH="$PWD/$venv/bin:$PATH"
need_apt=()
command -v qemu-aarch64 >/dev/null || need_apt+=(qemu-user)
command -v dpkg-deb >/dev/null || need_apt+=(dpkg)
command -v readelf >/dev/null || need_apt+=(binutils)
command -v aarch64-linux-gnu-strip >/dev/null || need_apt+=(binutils-aarch64-linux-gnu)
# Debian's arm64 GStreamer (1.22) to link against; the bindings use no API newer than 1.20
# (no version features), so the binary runs on JetPack 6's GStreamer 1.20.
need_arm64=()
for p in libc6 libgstreamer1.0-dev libgstreamer-plugins-base1.0-0; do
    dpkg-query -W -f='${Status}' "$p:arm64" 2>/dev/null | grep -q 'install ok installed' \
        || need_arm64+=("$p:arm64")
done
if [ ${#need_arm64[@]} -gt 0 ]; then
    dpkg --print-foreign-architectures | grep -qx arm64 || dpkg --add-architecture arm64
fi
if [ ${#need_apt[@]} -gt 0 ] || [ ${#need_arm64[@]} -gt 0 ]; then
    apt-get update -qq
fi
if [ ${#need_apt[@]} -gt 0 ]; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi
if [ ${#need_arm64[@]} -gt 0 ]; then
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        "${need_arm64[@]}" >/dev/null
fi
# libgstreamer-plugins-base1.0-dev is not Multi-Arch: same: its arm64 copy would replace the
# amd64 one that the host build (scripts/test.sh) needs. The link needs only a .pc file and the
# unversioned .so link for each library used (app, video); they are made here, against the
# arm64 runtime libraries.
gst_cross=$PWD/.cross/arm64-gst
mkdir -p "$gst_cross"
gst_base_version=$(dpkg-query -W -f='${Version}' libgstreamer-plugins-base1.0-0:arm64 | sed 's/-.*//')
for lib in app video; do
    ln -sf "/usr/lib/aarch64-linux-gnu/libgst${lib}-1.0.so.0" "$gst_cross/libgst${lib}-1.0.so"
    printf '%s\n' "Name: gstreamer-${lib}-1.0" "Description: GStreamer ${lib} library (arm64)" \
        "Version: ${gst_base_version}" "Requires: gstreamer-base-1.0" \
        "Libs: -L${gst_cross} -lgst${lib}-1.0" "Cflags:" > "$gst_cross/gstreamer-${lib}-1.0.pc"
done
# pkg-config for the cross target only: those and the arm64 .pc files of libgstreamer1.0-dev.
export PKG_CONFIG_ALLOW_CROSS_aarch64_unknown_linux_gnu=1
export PKG_CONFIG_LIBDIR_aarch64_unknown_linux_gnu=$gst_cross:/usr/lib/aarch64-linux-gnu/pkgconfig:/usr/share/pkgconfig
echo "zig $(python-zig version)  $(cargo-zigbuild --version)  $(qemu-aarch64 --version | head -1)"

step "cross-build mowam-run for ${TARGET} (glibc ${GLIBC_FLOOR})"
cargo zigbuild --release --locked --target "${TARGET}.${GLIBC_FLOOR}" --bin mowam-run "${features[@]}"
bin=target/$TARGET/release/mowam-run
file_info=$(readelf -h "$bin" | awk -F: '/Machine/ {gsub(/^ +/, "", $2); print $2}')
[ "$file_info" = "AArch64" ] || { echo "FAIL: $bin is for '$file_info', not AArch64"; exit 1; }

step "glibc floor of $bin"
scripts/check-glibc.sh "$bin" "$GLIBC_FLOOR"

[ "$what" = build ] && exit 0

step "qemu-aarch64: mowam-run --version and inspect"
# Everything from multiarch arm64 (/lib/ld-linux-aarch64.so.1, /usr/lib/aarch64-linux-gnu):
# with libc6:arm64 installed, `-L /usr/aarch64-linux-gnu` (libc6-arm64-cross) would pair that
# prefix's loader with the multiarch libc, and threads then hang under qemu.
readelf -d "$bin" | grep -q 'NEEDED.*libgstreamer-1.0' \
    || { echo "FAIL: $bin does not link GStreamer (the gstreamer feature is off)"; exit 1; }
qemu=(qemu-aarch64 -L /)
"${qemu[@]}" "$bin" --version
"${qemu[@]}" "$bin" inspect --model models/mowam-tiny | tee target/qemu-inspect.txt
grep -q '^K         dynamic' target/qemu-inspect.txt \
    || { echo "FAIL: inspect under qemu did not describe the bundle"; exit 1; }

step "qemu-aarch64: firmware-bridge and serial link/controller tests (no ONNX Runtime)"
# The aarch64 ONNX Runtime crashes under qemu-user, so only tests that never load it run here:
# the whole firmware-bridge (wire format, controller state machine, watchdog) and the host
# link's unit tests (supervision, heartbeats, counters, latency-timer check, emulator faults).
# The pty round-trip tests (tests/serial_*.rs) cannot run under qemu-user: serialport sets the
# line up with the TCGETS2 ioctl, which qemu-user (7.2 and 10.0) does not implement (ENOSYS).
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /"
cargo-zigbuild test --locked --target "${TARGET}.${GLIBC_FLOOR}" -p firmware-bridge
cargo-zigbuild test --locked --target "${TARGET}.${GLIBC_FLOOR}" -p mowam --lib -- robot::

step "arm64 .deb"
scripts/build-deb.sh "$bin" arm64
scripts/check-deb.sh target/deb/mowam_*_arm64.deb

step "qemu-aarch64: the packaged binary, in the package's layout"
pkg=$(mktemp -d)
trap 'rm -rf "$pkg"' EXIT
dpkg-deb -x target/deb/mowam_*_arm64.deb "$pkg"
"${qemu[@]}" "$pkg/usr/bin/mowam-run" inspect --model "$pkg/usr/share/mowam/models/mowam-tiny" >/dev/null
# A stand-in that is not ONNX Runtime, where the package puts the library: doctor must pick it
# up from there (ahead of any other install) and fail cleanly with exit 4, naming it.
: > "$pkg/usr/lib/mowam/lib/libonnxruntime.so"
set +e
doctor=$(env -u ORT_DYLIB_PATH "${qemu[@]}" "$pkg/usr/bin/mowam-run" doctor 2>&1)
code=$?
set -e
echo "$doctor"
[ $code -eq 4 ] || { echo "FAIL: doctor with a broken library exited $code, expected 4"; exit 1; }
grep -qF "$pkg/usr/lib/mowam/lib/libonnxruntime.so (package (../lib/mowam/lib))" <<<"$doctor" \
    || { echo "FAIL: the packaged binary does not look in /usr/lib/mowam/lib first"; exit 1; }
echo "ok: packaged binary runs, inspects the packaged bundle and finds /usr/lib/mowam/lib"
