#!/usr/bin/env bash
# The C ABI end to end: builds the library, checks that include/imitdiff.h is what cbindgen makes of src/lib.rs,
# installs into a prefix under target/, builds the C and C++ examples from that prefix with CMake and with make +
# pkg-config, checks their chunks against the Rust CLI's, runs the control loop briefly, and runs the ABI tests
# (error paths, threads, the segmenter's prompts, a 1,000-call soak) under AddressSanitizer with leak detection, and
# resident memory over the soak on a plain build. CPU backend throughout.
#
# IMITDIFF_CAPI_PROFILE (default `test`): the cargo profile of the library. `test` builds the crates with
# opt-level 2 (the speed of release, within a few percent) and reuses the dependencies that `cargo run` and
# `cargo test` built, where a release build would compile them all again. IMITDIFF_CAPI_VALGRIND=1 also runs the
# error-path test under Valgrind (about a minute), which checks the Rust side's reads of caller memory too.
set -euo pipefail
cd "$(dirname "$0")/.."
start=$SECONDS
profile="${IMITDIFF_CAPI_PROFILE:-test}"
# Absolute, so that CMake, make and the rpaths see the same paths whether CARGO_TARGET_DIR is relative or not.
target="$(realpath -m "${CARGO_TARGET_DIR:-target}")"
case "$profile" in
  test | dev) libdir="$target/debug" ;;
  *) libdir="$target/$profile" ;;
esac
out="$target/capi"
prefix="$out/prefix"
rm -rf "$out"
mkdir -p "$out"

echo "== capi: tools"
need=()
command -v cmake >/dev/null || need+=(cmake)
command -v pkg-config >/dev/null || need+=(pkg-config)
if ((${#need[@]})); then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
cbindgen_version=0.29.2
if [[ "$(cbindgen --version 2>/dev/null)" != "cbindgen $cbindgen_version" ]]; then
  cargo install --quiet --locked cbindgen --version "$cbindgen_version"
fi

echo "== capi: header up to date (cbindgen --verify)"
if ! cbindgen --quiet --config capi/cbindgen.toml --crate imitdiff-capi --output capi/include/imitdiff.h --verify capi
then
  echo "capi/include/imitdiff.h is stale: run" >&2
  echo "  cbindgen --config capi/cbindgen.toml --crate imitdiff-capi --output capi/include/imitdiff.h capi" >&2
  exit 1
fi

echo "== capi: library ($profile profile), sample converter, CLI"
# imitdiff and imitdiff-capi in one build, so that features unify as in `cargo run` and its dependencies are reused.
cargo build --quiet --profile "$profile" -p imitdiff -p imitdiff-capi --lib --example sample_to_ppm
bash capi/install.sh --from "$libdir" "$prefix"
"$libdir/examples/sample_to_ppm" weights/demo/sample/observation.json "$out/sample"
cargo run --quiet -- run --backend cpu --obs weights/demo/sample/observation.json --seed 0 >"$out/cli.json"

echo "== capi: examples with CMake (find_package)"
cmake -S capi/examples -B "$out/cmake" -DCMAKE_PREFIX_PATH="$prefix" -DCMAKE_BUILD_TYPE=Release >/dev/null
cmake --build "$out/cmake" -j 2 >/dev/null

echo "== capi: examples with make and pkg-config"
PKG_CONFIG_PATH="$prefix/lib/pkgconfig" make --no-print-directory -s -C capi/examples OUT="$out/make"

echo "== capi: the examples' chunks against the CLI's"
for exe in cmake/act_c cmake/act_cpp cmake/act_c_static make/act_c make/act_cpp; do
  "$out/$exe" weights/demo "$out/sample" cpu 0 >"$out/$(tr / _ <<<"$exe").json"
done
python3 - "$out" <<'EOF'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
cli = json.loads((out / "cli.json").read_text())["actions"]
for f in sorted(out.glob("*_act_*.json")):
    got = json.loads(f.read_text())["actions"]
    assert len(got) == len(cli) and all(len(a) == len(b) for a, b in zip(got, cli)), f"{f.name}: shape differs"
    err = max(abs(x - y) for a, b in zip(got, cli) for x, y in zip(a, b))
    print(f"  {f.stem}: max |difference| to the CLI {err:.2e}")
    assert err <= 1e-5, f"{f.name} departs from `imitdiff run` by {err}"
EOF

echo "== capi: control loop (20 steps at 10 Hz)"
"$out/cmake/control_loop" weights/demo "$out/sample" --iterations 20 --rate 10

echo "== capi: ABI tests under AddressSanitizer"
# The C side is instrumented; the Rust library is not, but its allocations and copies go through ASan's malloc
# and memcpy, so overruns of caller buffers and leaks of runtime memory show. The CPU backend keeps GPU drivers
# (and their own allocations) out of the leak report.
cflags=$(PKG_CONFIG_PATH="$prefix/lib/pkgconfig" pkg-config --cflags imitdiff)
libs=$(PKG_CONFIG_PATH="$prefix/lib/pkgconfig" pkg-config --libs imitdiff)
cc -std=c99 -D_DEFAULT_SOURCE -O1 -g -Wall -Wextra -fsanitize=address -fno-omit-frame-pointer $cflags \
  -Icapi/examples capi/tests/abi_test.c -o "$out/abi_test_asan" $libs -Wl,-rpath,"$prefix/lib" -lpthread -lm
export ASAN_OPTIONS=detect_leaks=1:halt_on_error=1
"$out/abi_test_asan" weights/demo "$out/sample" errors
"$out/abi_test_asan" weights/demo "$out/sample" threads
"$out/abi_test_asan" weights/demo "$out/sample" segmenter
# Leaks (LeakSanitizer at exit) and bad accesses over a 1,000-act soak. Resident memory under ASan is the
# sanitizer's (its quarantine and per-size caches grow with the allocation pattern), so the growth check runs on a
# plain build below.
"$out/abi_test_asan" weights/demo "$out/sample" soak 1000 -1
unset ASAN_OPTIONS

echo "== capi: resident memory over 1,000 acts (plain build)"
cc -std=c99 -D_DEFAULT_SOURCE -O1 -g $cflags -Icapi/examples capi/tests/abi_test.c -o "$out/abi_test" $libs \
  -Wl,-rpath,"$prefix/lib" -lpthread -lm
"$out/abi_test" weights/demo "$out/sample" soak 1000 256
if [[ "${IMITDIFF_CAPI_VALGRIND:-0}" == 1 ]]; then
  echo "== capi: error paths under Valgrind"
  valgrind -q --error-exitcode=9 "$out/abi_test" weights/demo "$out/sample" errors
fi
echo "== capi: all passed in $((SECONDS - start)) s"
