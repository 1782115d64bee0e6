#!/usr/bin/env bash
# The ablation of docs/results.md (Table 1 with seeds) at one budget: the paper
# preset's schedule over every 4th start frame, f32, on Human3.6M retimed with the
# authors' anchors. Resumable: rerun it and every unfinished run continues from its
# last epoch (`neft train --resume`); finished runs are collected into
# docs/results/<run>/ and the tables and figures regenerated.
#   NEFT   the neft binary that trains and evaluates (default target/release/neft)
#   XTASK  the maintainer tool that collects runs and regenerates docs/results.md and
#          the figures (default target/release/xtask, built by `cargo build --release -p xtask`)
#   RUNS   work folder for data, checkpoints and evaluations (default ../runs-ablation)
#   H36M   the Human3.6M folder (default ../shared/data/h36m)
#   ONLY   run only these names (space-separated), e.g. ONLY="1w-e50s4-seed2"
set -uo pipefail
cd "$(dirname "$0")/.."
NEFT=${NEFT:-target/release/neft}
XTASK=${XTASK:-target/release/xtask}
RUNS=${RUNS:-../runs-ablation}
H36M=${H36M:-../shared/data/h36m}
ANCHORS=${ANCHORS:-$H36M/../annotations/human3.6_retimed_interpolation_NeFT_net.csv}
export RAYON_NUM_THREADS=1
mkdir -p "$RUNS/cmds"
if [ ! -f "$RUNS/retimed/manifest.json" ]; then
  "$NEFT" retime --data "$H36M" --anchors "$ANCHORS" --out "$RUNS/retimed" || exit 1
fi

run() { # name skip precision flags...
  local name=$1 skip=$2 precision=$3; shift 3
  if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name "* ]]; then return; fi
  if [ -f "docs/results/$name/mpjpe.json" ]; then echo "$name: collected"; return; fi
  local ck="$RUNS/train/$name" ev="$RUNS/eval/$name" cmds="$RUNS/cmds/$name.txt"
  # RUN_DATA: train and evaluate on another folder (the original, not re-timed
  # data, whose periods then come from the anchor CSV).
  local data=${RUN_DATA:-$RUNS/retimed} periods=()
  [ -n "${RUN_DATA:-}" ] && periods=(--anchors "$ANCHORS")
  local train=(train --data "$data" "${periods[@]}" --preset paper --epochs 50 --skip "$skip" --val-skip 25
    --workers 2 --precision "$precision" --quiet "$@" --out "$ck")
  {
    [ -z "${RUN_DATA:-}" ] && echo "neft retime --data $H36M --anchors $ANCHORS --out $RUNS/retimed"
    echo "RAYON_NUM_THREADS=1 neft ${train[*]}"
    echo "neft eval --checkpoint $ck --data $data ${periods[*]} --out $ev"
  } > "$cmds"
  local resume=()
  [ -f "$ck/state.json" ] && resume=(--resume)
  echo "$(date -u +%FT%TZ) $name: training ${resume[*]}"
  "$NEFT" "${train[@]}" "${resume[@]}" || { echo "$name: training failed"; return 1; }
  "$NEFT" eval --checkpoint "$ck" --data "$data" "${periods[@]}" --out "$ev" || return 1
  "$XTASK" results collect --checkpoint "$ck" --eval "$ev" --commands "$cmds" --out "docs/results/$name" || return 1
  "$XTASK" results report || return 1
  echo "$(date -u +%FT%TZ) $name: finished"
}

# A retimed run's checkpoint evaluated on the original (not re-timed) S5, periods
# from the anchor CSV: the paired half of the re-timing comparison, collected as
# docs/results/<run>-on-orig/ beside the run. Where the run's checkpoint is no
# longer in $RUNS, it is trained again by the run's own command (same data, seed
# and schedule), and its re-timed S5 result is set beside the committed one in
# the commands file, so a reader sees whether the weights were reproduced.
paired() { # name
  local name=$1 out="docs/results/$1-on-orig"
  if [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $name-on-orig "* ]]; then return; fi
  if [ -f "$out/mpjpe.json" ]; then echo "$name-on-orig: collected"; return; fi
  local ck="$RUNS/train/$name" ev="$RUNS/eval/$name-on-orig" cmds="$RUNS/cmds/$name-on-orig.txt"
  if [ ! -f "docs/results/$name/mpjpe.json" ]; then
    echo "$name-on-orig: $name is not collected; skipped"; return
  fi
  # The marker says a training again has not reached its re-timed eval; it lies
  # beside the checkpoint, not in it: `neft train` takes over only a folder it
  # wrote, so the checkpoint folder must not exist before its first start.
  local again=() marker="$RUNS/cmds/$name.retraining"
  if [ ! -f "$ck/model.safetensors" ] || [ -f "$marker" ]; then
    local line
    line=$(grep '^RAYON_NUM_THREADS=1 neft train ' "docs/results/$name/commands.txt") || {
      echo "$name-on-orig: no checkpoint and no train command in docs/results/$name/commands.txt; skipped"; return; }
    read -r -a again <<< "${line#RAYON_NUM_THREADS=1 neft }"
    # The committed command names the folders of the machine it ran on: train
    # on this $RUNS's retimed data, into this $RUNS's checkpoint folder.
    local i
    for ((i = 0; i + 1 < ${#again[@]}; i++)); do
      case ${again[i]} in
        --data) again[i+1]="$RUNS/retimed" ;;
        --out) again[i+1]="$ck" ;;
      esac
    done
    local resume=()
    [ -f "$ck/state.json" ] && resume=(--resume)
    mkdir -p "$RUNS/cmds" && touch "$marker"
    echo "$(date -u +%FT%TZ) $name-on-orig: training $name again ${resume[*]}"
    "$NEFT" "${again[@]}" "${resume[@]}" || { echo "$name-on-orig: training failed"; return 1; }
    "$NEFT" eval --checkpoint "$ck" --data "$RUNS/retimed" --out "$RUNS/eval/$name-again" || return 1
    rm -f "$marker"
  fi
  {
    cat "docs/results/$name/commands.txt" | grep -v '^neft eval '
    echo "neft eval --checkpoint $ck --data $H36M --anchors $ANCHORS --out $ev"
    if [ ${#again[@]} -gt 0 ]; then
      echo "# the checkpoint was trained again by the command above; re-timed S5 at 400 ms:"
      local last='import json, sys; print("%.2f" % json.load(open(sys.argv[1]))["average"][-1])'
      echo "# again $(python3 -c "$last" "$RUNS/eval/$name-again/mpjpe.json") mm," \
        "committed $(python3 -c "$last" "docs/results/$name/mpjpe.json") mm"
    fi
  } > "$cmds"
  "$NEFT" eval --checkpoint "$ck" --data "$H36M" --anchors "$ANCHORS" --out "$ev" || return 1
  "$XTASK" results collect --checkpoint "$ck" --eval "$ev" --commands "$cmds" --out "$out" || return 1
  "$XTASK" results report || return 1
  echo "$(date -u +%FT%TZ) $name-on-orig: finished"
}

run 1w-e50s4-seed2 4 f32 --windows 1 --seed 2
run 1w-e50s4-bf16-seed2 4 bf16 --windows 1 --seed 2
run 3w-attend-e50s4-seed2 4 f32 --windows 3 --fusion attend --seed 2
run 2w-attend-e50s4 4 f32 --windows 2 --fusion attend
run 1w-e50s4-seed3 4 f32 --windows 1 --seed 3
run 3w-attend-e50s4-seed3 4 f32 --windows 3 --fusion attend --seed 3
run 4w-attend-e50s4 4 f32 --windows 4 --fusion attend
run 2w-stack-e50s4 4 f32 --windows 2 --fusion stack
run 3w-stack-e50s4 4 f32 --windows 3 --fusion stack
run 3w-stack-zeroed-e50s4 4 f32 --windows 3 --fusion stack --zero-older
run 1w-e50s4-seed1 4 f32 --windows 1 --seed 1
run 3w-attend-e50s4-seed1 4 f32 --windows 3 --fusion attend --seed 1
run 1w-paper 1 f32 --windows 1
run 3w-stack-tau200-e50s4 4 f32 --windows 3 --fusion stack --tau 200
# What would let history help: seeds for the best model, a gate that opens, the offset.
run 2w-stack-e50s4-seed2 4 f32 --windows 2 --fusion stack --seed 2
run 2w-stack-e50s4-seed3 4 f32 --windows 2 --fusion stack --seed 3
run 3w-stack-tau50-e50s4 4 f32 --windows 3 --fusion stack --tau 50
run 3w-stack-tau1000-e50s4 4 f32 --windows 3 --fusion stack --tau 1000
run 3w-attend-offm2-e50s4 4 f32 --windows 3 --fusion attend --offset=-2
run 3w-attend-offp2-e50s4 4 f32 --windows 3 --fusion attend --offset 2
# Re-timing: the same budget on the original data (periods from the anchor CSV).
RUN_DATA=$H36M run orig-1w-e50s4 4 f32 --windows 1
RUN_DATA=$H36M run orig-3w-attend-e50s4 4 f32 --windows 3 --fusion attend
# The DCT: the identity in its place.
run 1w-nodct-e50s4 4 f32 --windows 1 --no-dct
# The paired comparison: the retimed models on the original S5.
paired 1w-e50s4-seed1
paired 3w-attend-e50s4-seed1
paired 2w-stack-e50s4-seed2
# Seeds for the original-data runs: 3w-attend is ahead of 1w there by less than
# the largest seed spread measured, on one seed each.
RUN_DATA=$H36M run orig-1w-e50s4-seed2 4 f32 --windows 1 --seed 2
RUN_DATA=$H36M run orig-3w-attend-e50s4-seed2 4 f32 --windows 3 --fusion attend --seed 2
