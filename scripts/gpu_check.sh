#!/usr/bin/env bash
# The GPU check, in two halves: the GPU machine has no Rust toolchain and no network, so the
# binaries are built here and carried there.
#
#   bash scripts/gpu_check.sh build        # here: release binary + the GPU test/bench binaries,
#                                          # stripped and xz-packed into gpu_check/ (ignored by git)
#   bash scripts/gpu_check.sh run OUT      # there: `info`, the kernel/gradient/training tests on
#                                          # the GPU adapter and `bench --json` (the kernel table),
#                                          # every log and JSON row into OUT
#
# On the GPU machine bring the Vulkan loader first (the device tool's README: unpack the carried
# .gl/*.deb, ldconfig), carry gpu_check/, and run e.g.
#   bash scripts/gpu_check.sh run $OUT
#
# The test binaries read fixtures through the path they were built at (CARGO_MANIFEST_DIR), so
# `run` links that path to the checkout it runs in. Tests and benches that need the fetched
# SmolLM2/MiniLM/EfficientNet weights are left out: the weights do not fit what travels.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"
PACK=gpu_check
# Test files that need no fetched weights: kernels, gradients, optimizer, tiny-model training.
TESTS="gpu_device kernels_attention kernels_conv kernels_elementwise kernels_embedding kernels_gcn
kernels_lora kernels_matmul kernels_norm kernels_pool kernels_rope kernels_softmax grad_attention
grad_gcn grad_matmul grad_pointwise optimizer_adamw train_lora_grad train_run llama_tiny topo_encoder
device_config tensor_layouts"
# What travels to the GPU machine is at most 64 MiB; keep the pack well inside it.
MAX_PACK_BYTES=$((48 * 1024 * 1024))

build() {
    rm -rf "$PACK"
    mkdir -p "$PACK"
    grep -qx "/$PACK/" .git/info/exclude 2>/dev/null || echo "/$PACK/" >>.git/info/exclude
    cargo build --release --bin navagent-gpu
    local args=()
    for t in $TESTS; do args+=(--test "$t"); done
    # Cargo's JSON messages name each test executable it built.
    cargo test --release --no-run --message-format=json "${args[@]}" \
        | python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["kind"] == ["test"]:
        print(m["target"]["name"], m["executable"])' >"$PACK/tests.txt"
    mkdir -p "$PACK/bin"
    cp target/release/navagent-gpu "$PACK/bin/"
    while read -r name exe; do cp "$exe" "$PACK/bin/$name"; done <"$PACK/tests.txt"
    strip "$PACK"/bin/*
    (cd "$PACK" && tar -cJf bins.tar.xz bin && rm -rf bin)
    echo "$ROOT" >"$PACK/built_at"
    local size
    size=$(stat -c %s "$PACK/bins.tar.xz")
    echo "packed $(wc -l <"$PACK/tests.txt") test binaries and navagent-gpu: $size bytes"
    if [ "$size" -gt "$MAX_PACK_BYTES" ]; then
        echo "the pack is over $MAX_PACK_BYTES bytes: drop test files from TESTS" >&2
        exit 1
    fi
}

run() {
    local out="${1:?usage: gpu_check.sh run OUT}"
    mkdir -p "$out"
    [ -f "$PACK/bins.tar.xz" ] || { echo "no $PACK/bins.tar.xz: run 'gpu_check.sh build' first (and carry $PACK)" >&2; exit 1; }
    local built_at
    built_at=$(cat "$PACK/built_at")
    if [ "$built_at" != "$ROOT" ] && [ ! -e "$built_at" ]; then
        mkdir -p "$(dirname "$built_at")"
        ln -s "$ROOT" "$built_at"
    fi
    local bin="$ROOT/$PACK/bin"
    tar -xJf "$PACK/bins.tar.xz" -C "$PACK"
    local status=0
    "$bin/navagent-gpu" info >"$out/info.txt" 2>&1 || status=1
    while read -r name _; do
        if ! (cd "$built_at" && timeout 300 "$bin/$name" --test-threads 1) >"$out/test_$name.log" 2>&1; then
            echo "FAILED: $name" | tee -a "$out/summary.txt"
            status=1
        fi
        grep -h "^test result" "$out/test_$name.log" | sed "s/^/$name: /" >>"$out/summary.txt" || true
    done <"$PACK/tests.txt"
    timeout 300 "$bin/navagent-gpu" bench --json >"$out/bench.jsonl" 2>"$out/bench.log" || status=1
    cat "$out/summary.txt"
    return $status
}

case "${1:-}" in
build) build ;;
run) run "${2:-}" ;;
*)
    echo "usage: gpu_check.sh build | run OUT" >&2
    exit 2
    ;;
esac
