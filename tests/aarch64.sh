#!/usr/bin/env bash
# The NEON tier on an x86 machine: cross-builds for aarch64 and runs, under qemu-user, the CPU kernels' unit tests
# (every tier the emulated CPU has: neon and scalar) and the demo's chunk at each tier, compared with the host's.
# About 10 minutes on 2 cores, so it is not part of CI (.ci/run); run it after changing a CPU kernel.
#
#   bash tests/aarch64.sh
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
command -v qemu-aarch64 >/dev/null || need+=(qemu-user)
command -v aarch64-linux-gnu-gcc >/dev/null || need+=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross)
if ((${#need[@]})); then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
rustup target add aarch64-unknown-linux-gnu
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp/xdg-runtime-$(id -u)}"
mkdir -p -m 700 "$XDG_RUNTIME_DIR"
out=target/aarch64-check
mkdir -p "$out"

echo "== CPU kernel unit tests on aarch64 (qemu)"
cargo test --quiet --lib --target aarch64-unknown-linux-gnu -- backend::cpu

echo "== the demo's chunk on aarch64 at each tier, against the host's"
cargo build --quiet --release --bin imitdiff
cargo build --quiet --release --target aarch64-unknown-linux-gnu --bin imitdiff
obs=weights/demo/sample/observation.json
target/release/imitdiff run --backend cpu --obs "$obs" >"$out/host.json"
for tier in neon scalar; do
  IMITDIFF_CPU=$tier $CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER \
    target/aarch64-unknown-linux-gnu/release/imitdiff run --backend cpu --obs "$obs" >"$out/$tier.json"
done
python3 - "$out" <<'PY'
import json, sys
from pathlib import Path
out = Path(sys.argv[1])
host = json.loads((out / "host.json").read_text())["actions"]
for tier in ["neon", "scalar"]:
    got = json.loads((out / f"{tier}.json").read_text())["actions"]
    err = max(abs(a - b) for r, s in zip(got, host) for a, b in zip(r, s))
    print(f"  aarch64 {tier}: max |difference| to the host {err:.1e}")
    assert err <= 1e-4, f"aarch64 {tier} departs from the host by {err}"
PY
echo "== aarch64: all passed"
