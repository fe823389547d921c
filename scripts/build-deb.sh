#!/usr/bin/env bash
# Builds the mowam .deb from an already built binary:
#   scripts/build-deb.sh target/aarch64-unknown-linux-gnu/release/mowam-run arm64
# Layout: /usr/bin/mowam-run; /etc/mowam/mowam.toml (conffile); the systemd unit and udev rule;
# /usr/lib/mowam/lib/ for libonnxruntime.so and its provider libraries (mowam-run looks in
# ../lib/mowam/lib from its own folder); the tiny bundle and the docs under /usr/share.
# Uses dpkg-deb only; output goes to target/deb/.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=$1
arch=${2:-arm64}
version=$(awk -F'"' '/^version *=/ {print $2; exit}' Cargo.toml)
[ -x "$bin" ] || { echo "no executable at $bin: build it first (scripts/cross-aarch64.sh build)"; exit 1; }

root=target/deb/mowam_${version}_${arch}
rm -rf "$root"
install -D -m 0755 "$bin" "$root/usr/bin/mowam-run"
# The release profile keeps debug info for profiling; the robot needs only the code.
case "$arch" in
    arm64) strip=aarch64-linux-gnu-strip ;;
    *) strip=strip ;;
esac
"$strip" --strip-debug "$root/usr/bin/mowam-run"
install -D -m 0644 packaging/mowam.toml "$root/etc/mowam/mowam.toml"
install -D -m 0644 packaging/systemd/mowam.service "$root/lib/systemd/system/mowam.service"
install -D -m 0644 packaging/udev/99-mowam.rules "$root/lib/udev/rules.d/99-mowam.rules"
install -d -m 0755 "$root/usr/lib/mowam/lib"
install -D -m 0644 packaging/lib-README.txt "$root/usr/lib/mowam/lib/README.txt"
install -d "$root/usr/share/mowam/models"
cp -r models/mowam-tiny "$root/usr/share/mowam/models/"
find "$root/usr/share/mowam" -type d -exec chmod 0755 {} + 
find "$root/usr/share/mowam" -type f -exec chmod 0644 {} +
for doc in README.md docs/jetson.md docs/bundle-format.md docs/firmware-protocol.md; do
    install -D -m 0644 "$doc" "$root/usr/share/doc/mowam/$(basename "$doc")"
done
install -D -m 0644 packaging/deb/copyright "$root/usr/share/doc/mowam/copyright"

install -d "$root/DEBIAN"
installed_kb=$(du -sk --exclude=DEBIAN "$root" | cut -f1)
sed -e "s/@VERSION@/${version}/" -e "s/@ARCH@/${arch}/" -e "s/@SIZE@/${installed_kb}/" \
    packaging/deb/control > "$root/DEBIAN/control"
install -m 0644 packaging/deb/conffiles "$root/DEBIAN/conffiles"
for s in postinst prerm postrm; do
    install -m 0755 "packaging/deb/$s" "$root/DEBIAN/$s"
done

out=target/deb/mowam_${version}_${arch}.deb
dpkg-deb --root-owner-group -Zxz --build "$root" "$out" >/dev/null
echo "built $out ($(du -h "$out" | cut -f1))"
