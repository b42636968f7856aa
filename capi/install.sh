#!/usr/bin/env bash
# Installs the C ABI into a prefix: include/imitdiff.h and imitdiff.hpp, lib/libimitdiff.so and libimitdiff.a,
# lib/pkgconfig/imitdiff.pc and lib/cmake/imitdiff/ (for find_package). Builds the release library first, unless
# --from DIR names a cargo output directory (target/release, target/debug) whose libraries to take as they are.
#
#   bash capi/install.sh /usr/local
#   bash capi/install.sh --from target/debug target/capi/prefix      (what capi/test.sh does)
set -euo pipefail
cd "$(dirname "$0")/.."
from=""
if [[ "${1:-}" == "--from" ]]; then
  from="$2"
  shift 2
fi
prefix="${1:?usage: install.sh [--from CARGO_OUT_DIR] PREFIX}"
if [[ -z "$from" ]]; then
  cargo build --release -p imitdiff-capi --lib
  from="${CARGO_TARGET_DIR:-target}/release"
fi
version=$(sed -n 's/^version = "\(.*\)"/\1/p' capi/Cargo.toml | head -n 1)
# The python module is a cdylib named imitdiff too: take the library only if it is the C ABI's.
if ! nm -D --defined-only "$from/libimitdiff.so" | grep -q ' imitdiff_policy_load$'; then
  echo "install.sh: $from/libimitdiff.so is not the C ABI library (build imitdiff-capi again)" >&2
  exit 1
fi
mkdir -p "$prefix/include" "$prefix/lib/pkgconfig" "$prefix/lib/cmake/imitdiff"
prefix=$(cd "$prefix" && pwd)
install -m 644 capi/include/imitdiff.h capi/include/imitdiff.hpp "$prefix/include/"
install -m 755 "$from/libimitdiff.so" "$prefix/lib/"
install -m 644 "$from/libimitdiff.a" "$prefix/lib/"
sed -e "s|@PREFIX@|$prefix|" -e "s|@VERSION@|$version|" capi/imitdiff.pc.in >"$prefix/lib/pkgconfig/imitdiff.pc"
install -m 644 capi/cmake/imitdiffConfig.cmake "$prefix/lib/cmake/imitdiff/"
sed -e "s|@VERSION@|$version|" -e "s|@MAJOR_MINOR@|${version%.*}|" capi/cmake/imitdiffConfigVersion.cmake.in \
  >"$prefix/lib/cmake/imitdiff/imitdiffConfigVersion.cmake"
echo "imitdiff $version installed in $prefix"
