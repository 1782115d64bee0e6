# NeFT-Net pipeline. `just all` reproduces the default run on the built-in synthetic
# data; `just data=/path/to/h36m all` runs it on real Human3.6M walking.

set shell := ["bash", "-euo", "pipefail", "-c"]

# Real data folder for `all` (empty: the built-in synthetic walking).
data := ""
# Anchor CSV for real data (empty: the authors' CSV beside the data, else detected anchors).
anchors := ""
# Run name: outputs go to runs/<name>/<stage>/.
name := ""
# Pipeline configuration file.
config := "neft.toml"
# Extra flags for `neft all`, e.g. "--force".
flags := ""

neft := justfile_directory() / "target/release/neft"
shared_h36m := justfile_directory() / "../shared/data/h36m"

default:
    @just --list

# Release build of the `neft` binary.
build:
    cargo build --release --locked -p pipeline

# The whole pipeline: synth/real data → retime → train → eval → export → render → sheets.
all: build
    {{neft}} all --config {{config}} {{ if data != "" { "--data " + data } else { "" } }} {{ if anchors != "" { "--anchors " + anchors } else { "" } }} {{ if name != "" { "--name " + name } else { "" } }} {{flags}}

# Depth sheets and ComfyUI workflows from any BVH, no Human3.6M and no training:
# `just sheets bvh=walk.bvh` (also out=DIR view=front units=cm engine=builtin size=512 k=4).
sheets +args: build
    #!/usr/bin/env bash
    set -euo pipefail
    bvh=(); out=""; view=side; units=auto; engine=auto; size=512; k=4
    for a in {{args}}; do
      case "$a" in
        bvh=*) IFS=, read -ra more <<< "${a#bvh=}"; bvh+=("${more[@]}") ;;
        out=*) out="${a#out=}" ;;
        view=*) view="${a#view=}" ;;
        units=*) units="${a#units=}" ;;
        engine=*) engine="${a#engine=}" ;;
        size=*) size="${a#size=}" ;;
        k=*) k="${a#k=}" ;;
        *=*) echo "just sheets: unknown setting ${a%%=*} (bvh out view units engine size k)" >&2; exit 2 ;;
        *) bvh+=("$a") ;;
      esac
    done
    [ ${#bvh[@]} -gt 0 ] || { echo "just sheets: give bvh=FILE.bvh" >&2; exit 2; }
    [ -n "$out" ] || out="runs/artist/$(basename "${bvh[0]%.*}")"
    {{neft}} render --bvh "${bvh[@]}" --frames "cycle=$k" --view "$view" --units "$units" --engine "$engine" --size "$size" --out "$out/render"
    {{neft}} sheets --render "$out/render" --k "$k" --out "$out/sheets"
    echo "sheets and ComfyUI workflows in $out/sheets (submit: {{neft}} comfy submit --server http://127.0.0.1:8188 --dir $out/sheets)"

# Every test. Tests that need Human3.6M read NEFT_H36M (default: ../shared/data/h36m when present).
test:
    #!/usr/bin/env bash
    set -euo pipefail
    if [ -z "${NEFT_H36M:-}" ] && [ -d "{{shared_h36m}}" ]; then export NEFT_H36M="$(cd "{{shared_h36m}}" && pwd)"; fi
    cargo test --workspace --release --locked --no-fail-fast -- --test-threads=2

# Benchmarks (throughput and latency), printed; not tests.
bench: build
    #!/usr/bin/env bash
    set -euo pipefail
    h36m="${NEFT_H36M:-{{shared_h36m}}}"
    if [ -d "$h36m" ]; then
      {{neft}} bench data --data "$h36m" --anchors "$h36m/../annotations/human3.6_retimed_interpolation_NeFT_net.csv"
    else
      tmp=$(mktemp -d); {{neft}} synth --out "$tmp/synth"; {{neft}} bench data --data "$tmp/synth" --anchors "$tmp/synth/anchors.csv"; rm -rf "$tmp"
    fi
    # The PyTorch reference first (when a Python with torch is there), then ours,
    # so that the two never share the cores; ours prints both with the ratios.
    torch="$(mktemp -d)"
    cargo xtask torch-ref --out "$torch/torch.json"
    {{neft}} bench model $( [ -f "$torch/torch.json" ] && echo --torch-ref "$torch/torch.json" )
    rm -rf "$torch"
    {{neft}} bench render
    {{neft}} bench parse

# ComfyUI submits over 1, 2 and 3 local stand-in servers (100 ms a prompt each):
# prompts/s, the speed-up and the client's own time per prompt.
bench-comfy: build
    #!/usr/bin/env bash
    set -euo pipefail
    tmp=$(mktemp -d)
    {{neft}} synth --out "$tmp/data" --seed 3 >/dev/null
    {{neft}} render --data "$tmp/data" --sequence S5/walking_1 --out "$tmp/render" --engine builtin --size 64 --frames 0..24 --threads 1 >/dev/null
    {{neft}} sheets --render "$tmp/render" --out "$tmp/sheets" --k 4 --seeds 1,2,3,4,5,6 --checkpoint ckpt.safetensors --controlnet depth.pth >/dev/null
    cargo build --release --locked -p export --example comfy_standin
    coproc STANDIN { exec "{{justfile_directory()}}/target/release/examples/comfy_standin" 3 100; }
    urls=(); for i in 1 2 3; do read -r u <&"${STANDIN[0]}"; urls+=(--server "$u"); done
    {{neft}} comfy bench "${urls[@]}" --dir "$tmp/sheets" --per-server 2 --poll-ms 20
    kill "$STANDIN_PID"; rm -rf "$tmp"

# Maintainer: collect a finished training run into docs/results/<run>/
# (`just results-collect ck=… ev=… cmds=… name=…`).
results-collect ck ev cmds name:
    cargo xtask results collect --checkpoint {{ck}} --eval {{ev}} --commands {{cmds}} --out docs/results/{{name}}

# Maintainer: regenerate docs/results.md's tables and Fig. 4 / Fig. 5 from docs/results/.
results-report:
    cargo xtask results report

# Check formatting and lints.
lint:
    cargo fmt --all -- --check
    cargo clippy --workspace --all-targets -- -D warnings

# Print the effective configuration.
config-show: build
    {{neft}} config show --config {{config}}
