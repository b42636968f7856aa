#!/usr/bin/env bash
# The prepared device check: everything the GPU path should be measured by on a machine with a real GPU, in one
# call of at most about 8 minutes, written to one JSON file. Such a machine (an NVIDIA GPU with Vulkan, PyTorch with
# CUDA) has no Rust toolchain and no network, so the check runs binaries and wheels prepared here:
#
#   tools/bench/gpu_check.sh prepare   # here: release binary, GPU test binaries and Python wheels into .gpu-check/,
#                                # the Vulkan loader's packages into .gl/ (both ignored by git)
#   tools/bench/gpu_check.sh run       # there, from the repository root, carrying .gpu-check and .gl: writes
#                                # $OUT/gpu_check.json (the whole record) and $OUT/gpu_check.log
#
# `run` does, in order: the adapter list; the GPU parity tests (backend ops, perception, action head, policy,
# segmenter) on the adapter IMITDIFF_ADAPTER names (default nvidia) with CI=true, so a missing adapter fails them; a
# random policy of the paper's real-world preset (tools/reference/make_policy.py), `imitdiff bench --json` on it at
# f32 and f16 storage beside PyTorch CUDA eager on the same weights and samplers (tools/bench/bench_policy_torch.py);
# the segmenter a frame on the GPU and the CPU backend beside PyTorch CPU eager on the same weights, at MobileSAM's
# 1024 px preset and as shipped (tools/bench/bench_segmenter.py); the real-world bench again with no attention head
# splitting its keys (IMITDIFF_ATTENTION_SPLITS=never: the few-query split's baseline), again with the kernels built
# without wgpu's loop counters (IMITDIFF_LOOP_BOUNDS=off), again with the barrier-free kernels
# (IMITDIFF_BARRIER_FREE=on: the subgroup matmul, attention and the rest; a card keeps the workgroup-memory ones),
# its roofline (`bench --kernels --json`: every kernel against the adapter's probed peaks) and profile; the roofline
# and bench of the shipped demo policy; the shipped drawer-open policy's bench on the GPU and the CPU backend side by
# side (its step from first-step boxes: the segmenter on both cameras, one batch); the same bench pair at the
# simulation preset; the real-world roofline at f16. Each step has its own timeout, none starts past
# GPU_CHECK_BUDGET seconds (480), and a failed step is recorded, not fatal.
set -uo pipefail
cd "$(dirname "$0")/../.."
root=$PWD
kit=.gpu-check
wheels="open_clip_torch==4.3.0 ftfy==6.3.1 wcwidth==0.2.13 diffusers==0.36.0 importlib_metadata==8.7.0
        k-diffusion==0.1.1.post1 torchsde==0.2.6 trampoline==0.1.2 ultralytics==8.4.190 segment-anything==1.0"

prepare() {
    set -e
    for p in /$kit/ /.gl/; do grep -qxF "$p" .git/info/exclude 2>/dev/null || echo "$p" >>.git/info/exclude; done
    rm -rf "$kit" && mkdir -p "$kit/bin" "$kit/wheels"
    cargo build --release --quiet --bin imitdiff --example segmenter_bench
    cp target/release/imitdiff target/release/examples/segmenter_bench "$kit/bin/"
    cargo test --release --no-run --message-format=json --test backend_ops --test perception --test action_head \
        --test policy --test segmenter 2>/dev/null | python3 -c '
import json, shutil, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["kind"] == ["test"]:
        shutil.copy(m["executable"], sys.argv[1] + "/" + m["target"]["name"])' "$kit/bin"
    strip "$kit"/bin/* 2>/dev/null || true
    # Seven binaries of one library: packed, they take 24 MB of the 64 MiB a device call carries instead of 59.
    tar -czf "$kit/bin.tar.gz" -C "$kit" bin && rm -rf "$kit/bin"
    # The tests find their fixtures under the directory they were built in.
    echo "$root" >"$kit/built_at"
    # Pure-Python wheels the references need beyond what that machine has (PyTorch, timm, torchvision, numpy, and
    # what ultralytics imports: opencv, pyyaml, pillow, tqdm).
    # shellcheck disable=SC2086
    python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation py \
        --platform any -d "$kit/wheels" $wheels
    # The Vulkan loader (the NVIDIA driver there brings its own ICD).
    mkdir -p .gl /tmp/amd64/partial
    local o='-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64'
    # shellcheck disable=SC2086
    apt-get $o update -qq && (cd .gl && apt-get $o download -qq libvulkan1)
    du -sh "$kit" .gl
    echo 'prepared: run `bash tools/bench/gpu_check.sh run` on the device, carrying .gpu-check and .gl (timeout 540 s)'
}

run() {
    local out=${OUT:-/tmp/gpu-check}
    mkdir -p "$out"
    exec > >(tee "$out/gpu_check.log") 2>&1
    local work=/tmp/gpu-check-work
    mkdir -p "$work"
    # Each step has its own timeout, and none starts past the budget, so the call ends inside the device's limit;
    # the record is rewritten after every step, so a call cut short still returns what it measured.
    local budget=${GPU_CHECK_BUDGET:-480}
    step() { # name, timeout in seconds, command...
        local name=$1 limit=$2
        shift 2
        echo "== $name"
        local start=$SECONDS rc
        if ((SECONDS + 10 > budget)); then
            rc=skipped
        else
            ((limit > budget - SECONDS)) && limit=$((budget - SECONDS))
            timeout "$limit" "$@" >"$work/$name.out" 2>"$work/$name.err"
            rc=$?
            tail -n 15 "$work/$name.err"
        fi
        echo "{\"step\": \"$name\", \"rc\": \"$rc\", \"seconds\": $((SECONDS - start))}" >>"$work/steps.jsonl"
        echo "   rc $rc in $((SECONDS - start)) s"
        python3 tools/bench/gpu_check_record.py "$work" "$out/gpu_check.json"
    }
    [ -e "$kit/bin.tar.gz" ] || {
        echo "no $kit/bin.tar.gz: run 'tools/bench/gpu_check.sh prepare' here first"
        exit 2
    }
    tar -xzf "$kit/bin.tar.gz" -C "$kit"
    for f in .gl/*.deb; do [ -e "$f" ] && dpkg -x "$f" /; done
    ldconfig
    local icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
    if [ -e "$icd" ] && ! ls /usr/share/vulkan/icd.d/nvidia* /etc/vulkan/icd.d/nvidia* >/dev/null 2>&1; then
        export VK_DRIVER_FILES=$icd
    fi
    local built
    built=$(cat "$kit/built_at")
    if [ ! -e "$built/tests/fixtures" ]; then mkdir -p "$(dirname "$built")" && ln -sfn "$root" "$built"; fi
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site "$kit"/wheels/*.whl
    export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 CI=true XDG_RUNTIME_DIR=/tmp/xdg YOLO_CONFIG_DIR=/tmp/ultralytics
    export IMITDIFF_ADAPTER=${IMITDIFF_ADAPTER:-nvidia}
    mkdir -p -m 700 "$XDG_RUNTIME_DIR"
    nvidia-smi --query-gpu=name,driver_version,memory.total,clocks.max.sm --format=csv >"$work/nvidia_smi.out" 2>&1
    cat "$work/nvidia_smi.out"
    local bin=$kit/bin
    rm -f "$work/steps.jsonl"
    step info 30 "$bin/imitdiff" info
    cat "$work/info.out"
    # The segmenter's CLI tests run the binary the test was built beside.
    if [ ! -e "$root/target/release/imitdiff" ]; then
        mkdir -p "$root/target/release" && ln -s "$root/$bin/imitdiff" "$root/target/release/imitdiff"
    fi
    for t in backend_ops perception action_head policy segmenter; do
        step "test_$t" 90 "$bin/$t" --test-threads 1
        grep -E '^test result|FAILED|panicked' "$work/test_$t.out"
    done
    # The headline first: the real-world preset on the runtime and in PyTorch CUDA eager, then the rest.
    step make_real_world 90 python3 tools/reference/make_policy.py --preset real_world --out "$work/real_world"
    local run="--policy $work/real_world --backend gpu"
    step bench_real_world 120 "$bin/imitdiff" bench --json $run --gpu-precisions f32,f16 --iters 10 --warmup 3
    step torch_real_world 90 python3 tools/bench/bench_policy_torch.py "$work/real_world" --device cuda --iters 10
    # The segmenter a frame (the whole step, 1 and 3 boxes), the runtime's backends and PyTorch CPU eager taking turns.
    local seg="python3 tools/bench/bench_segmenter.py --exe $bin/segmenter_bench --backends gpu cpu --reps 3 --rounds 2"
    step segmenter_official 120 $seg --sizes 1024 --json "$work/segmenter_official.json"
    step segmenter_shipped 60 $seg --config weights/demo/segmenter.json --frame 128x128 --json "$work/segmenter_shipped.json"
    # The same step with no attention head splitting its keys: the baseline of the few-query split.
    step bench_real_world_unsplit 60 env IMITDIFF_ATTENTION_SPLITS=never "$bin/imitdiff" bench --json $run --iters 10 --warmup 3
    # And with the kernels built without wgpu's loop counters, which can keep a driver from unrolling.
    step bench_real_world_unbounded 60 env IMITDIFF_LOOP_BOUNDS=off "$bin/imitdiff" bench --json $run --iters 10 --warmup 3
    # And with the barrier-free kernels, which Auto gives software adapters only until a card measures them.
    step bench_real_world_barrier_free 60 env IMITDIFF_BARRIER_FREE=on "$bin/imitdiff" bench --json $run --iters 10 --warmup 3
    step kernels_real_world 60 "$bin/imitdiff" bench --kernels --json $run
    step profile_real_world 60 "$bin/imitdiff" bench --profile --json $run
    step kernels_demo 60 "$bin/imitdiff" bench --kernels --json --policy weights/demo --backend gpu
    step bench_demo 60 "$bin/imitdiff" bench --json --policy weights/demo --backend gpu --iters 10 --warmup 3
    step bench_drawer_open 60 "$bin/imitdiff" bench --json --policy weights/drawer-open --backend cpu,gpu --iters 10 --warmup 3
    step make_simulation 90 python3 tools/reference/make_policy.py --preset simulation --out "$work/simulation"
    step bench_simulation 90 "$bin/imitdiff" bench --json --policy "$work/simulation" --backend gpu --iters 10 --warmup 3
    step torch_simulation 90 python3 tools/bench/bench_policy_torch.py "$work/simulation" --device cuda --iters 10
    step kernels_real_world_f16 60 env IMITDIFF_GPU_PRECISION=f16 "$bin/imitdiff" bench --kernels --json $run
    python3 tools/bench/gpu_check_record.py "$work" "$out/gpu_check.json" --summary
}

case "${1:-}" in
    prepare) prepare ;;
    run) run ;;
    *) echo "usage: tools/bench/gpu_check.sh prepare|run" >&2; exit 2 ;;
esac
