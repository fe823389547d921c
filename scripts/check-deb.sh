#!/usr/bin/env bash
# Checks a mowam .deb: control fields, conffiles, maintainer scripts, and every file the
# robot needs, with modes; the packaged binary's architecture and glibc floor; the unit's and
# rule's key settings. Fails on anything missing.
#   scripts/check-deb.sh target/deb/mowam_0.1.0_arm64.deb [ARCH]
set -euo pipefail
cd "$(dirname "$0")/.."
deb=$1
arch=${2:-arm64}
fail=0
bad() { echo "FAIL: $*"; fail=1; }

info=$(dpkg-deb -I "$deb")
for field in "Package: mowam" "Architecture: $arch" "Depends: libc6 (>= 2.35)"; do
    grep -qF "$field" <<<"$info" || bad "control has no '$field'"
done
for s in postinst prerm postrm conffiles; do
    grep -qE "^ +[0-9]+ bytes, +[0-9]+ lines +\*? *$s" <<<"$info" || bad "no DEBIAN/$s"
done
[ "$(dpkg-deb -f "$deb" Version)" = "$(awk -F'"' '/^version *=/ {print $2; exit}' Cargo.toml)" ] \
    || bad "version differs from Cargo.toml"

contents=$(dpkg-deb -c "$deb")
need() { # MODE PATH
    grep -qE "^$1 root/root .* \./${2#/}$" <<<"$contents" || bad "missing $2 (mode $1)"
}
need -rwxr-xr-x /usr/bin/mowam-run
need -rw-r--r-- /etc/mowam/mowam.toml
need -rw-r--r-- /lib/systemd/system/mowam.service
need -rw-r--r-- /lib/udev/rules.d/99-mowam.rules
need drwxr-xr-x /usr/lib/mowam/lib/
need -rw-r--r-- /usr/lib/mowam/lib/README.txt
need -rw-r--r-- /usr/share/mowam/models/mowam-tiny/mowam.toml
need -rw-r--r-- /usr/share/mowam/models/mowam-tiny/encoder.onnx
need -rw-r--r-- /usr/share/mowam/models/mowam-tiny/denoiser.onnx
need -rw-r--r-- /usr/share/mowam/models/mowam-tiny/verifier.onnx
need -rw-r--r-- /usr/share/doc/mowam/jetson.md
need -rw-r--r-- /usr/share/doc/mowam/copyright

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
dpkg-deb -x "$deb" "$tmp"
dpkg-deb -e "$deb" "$tmp/DEBIAN"
grep -qx /etc/mowam/mowam.toml "$tmp/DEBIAN/conffiles" || bad "/etc/mowam/mowam.toml is not a conffile"

machine=$(readelf -h "$tmp/usr/bin/mowam-run" | awk -F: '/Machine/ {gsub(/^ +/, "", $2); print $2}')
case "$arch" in
    arm64) [ "$machine" = AArch64 ] || bad "binary is for $machine, package is arm64" ;;
    amd64) [ "$machine" = "Advanced Micro Devices X86-64" ] || bad "binary is for $machine, package is amd64" ;;
esac
scripts/check-glibc.sh "$tmp/usr/bin/mowam-run" 2.35 || bad "packaged binary is above the glibc floor"

unit=$tmp/lib/systemd/system/mowam.service
for line in \
    "ExecStart=/usr/bin/mowam-run --config /etc/mowam/mowam.toml --provider tensorrt" \
    "LimitRTPRIO=" "LimitMEMLOCK=infinity" "CPUAffinity=" "Restart=on-failure" \
    "WantedBy=multi-user.target"; do
    grep -q "^$line" "$unit" || bad "mowam.service has no '$line'"
done
rule=$tmp/lib/udev/rules.d/99-mowam.rules
grep -q 'SYMLINK+="mowam-arm"' "$rule" || bad "udev rule makes no /dev/mowam-arm"
grep -q 'ATTR{latency_timer}="1"' "$rule" || bad "udev rule does not set latency_timer=1"
grep -q '^provider = "tensorrt"' "$tmp/etc/mowam/mowam.toml" || bad "default config is not on tensorrt"
grep -q '^cache_dir = "/var/lib/mowam/engines"' "$tmp/etc/mowam/mowam.toml" \
    || bad "default config keeps engines off persistent storage"

if [ $fail -ne 0 ]; then
    echo "$deb: contents check FAILED"
    exit 1
fi
echo "ok: $deb has the binary, unit, udev rule, conffile config, lib folder, bundle and docs"
