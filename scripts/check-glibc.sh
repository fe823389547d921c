#!/usr/bin/env bash
# Fails when an ELF binary needs a glibc symbol version newer than the floor.
#   scripts/check-glibc.sh BINARY [FLOOR]     (FLOOR default 2.35: JetPack 6 / Ubuntu 22.04)
# Reads the binary's version-needs section (readelf works for any ELF architecture).
set -euo pipefail
bin=$1
floor=${2:-2.35}
versions=$(readelf --wide -V "$bin" | grep -o 'GLIBC_[0-9][0-9.]*' | sed 's/GLIBC_//' | sort -uV)
[ -n "$versions" ] || { echo "FAIL: $bin lists no GLIBC_ versions (not dynamically linked against glibc?)"; exit 1; }
newest=$(printf '%s\n' "$versions" | tail -1)
echo "$bin needs GLIBC_ versions: $(printf '%s ' $versions)"
if [ "$(printf '%s\n%s\n' "$newest" "$floor" | sort -V | tail -1)" != "$floor" ]; then
    echo "FAIL: $bin needs GLIBC_$newest, newer than the floor $floor; it will not start on JetPack 6"
    exit 1
fi
echo "ok: newest GLIBC_$newest <= $floor"
