#!/usr/bin/env bash
# The CPU-scale reproduction study: render the default dataset, train every configs/cpu/*.toml
# on an equal budget, evaluate them all on the test split at every spp with 3 seeds, and write
# docs/results.md with its figures.
#
#   scripts/reproduce.sh                 # about 1.5 h on a 2-core CPU (see README)
#   STEPS=1500 scripts/reproduce.sh      # the configs' own length, about 2.5 h of training alone
#
# Resumable: each step skips what is done. A run interrupted mid-training continues from its
# last checkpoint (`train --resume`); a finished run (last.json at STEPS) is not touched; an
# evaluation is redone only if its results.json is missing. Delete $OUT (default study/) to
# start over. Equal-budget rule (supplemental §2): every method trains for the same number of
# steps, with the batch sizes of configs/cpu (KPAL 8 : C2 4 : C4 2, the paper's 12 : 6 : 3
# scaled; S-LD 4 as in [MH20]).
set -euo pipefail
cd "${ROOT:-$(dirname "$0")/..}"
OUT=${OUT:-study}
STEPS=${STEPS:-800}
VAL_EVERY=${VAL_EVERY:-100}
SEEDS=${SEEDS:-3}
RESULTS=${RESULTS:-docs/results.md}
# For a smoke test of the pipeline in a minute:
#   OUT=/tmp/smoke RESULTS=/tmp/smoke/results.md STEPS=2 VAL_EVERY=1 \
#   RENDER_ARGS="--preset tiny --seeds 3 --samples-spp 8 --test-samples-all true" TRAIN_SETS="train.patch_size=8" scripts/reproduce.sh
RENDER_ARGS=${RENDER_ARGS:---preset default}
TRAIN_SETS=${TRAIN_SETS:-}

log() { printf '[%s] %s\n' "$(date +%H:%M:%S)" "$*" | tee -a "$OUT/study.log"; }
mkdir -p "$OUT/runs" "$OUT/eval" "$OUT/logs"
START=$(date +%s)
log "study: OUT=$OUT STEPS=$STEPS VAL_EVERY=$VAL_EVERY SEEDS=$SEEDS"
cargo build --release --quiet
# The study runs its own copy of the binary: rebuilding the tree meanwhile does not change it.
BIN="$OUT/decompdn"
if [ ! -x "$BIN" ]; then cp target/release/decompdn "$BIN"; fi

# 1. Data: the built-in default dataset (24 train / 4 val / 6 test scenes, 64x64).
DATA="$OUT/data"
if [ ! -f "$DATA/dataset.toml" ]; then
    rm -rf "$DATA.partial"
    log "render default dataset"
    "$BIN" render $RENDER_ARGS --out "$DATA.partial" | tee -a "$OUT/study.log"
    mv "$DATA.partial" "$DATA"
fi

# 2. Training, cheapest first so that an interrupted study has the most finished runs.
CONFIGS=(kpal-c kpal-c-8spp kpal-ds kpal-di sld-c2 ours-ds-c2 sld-c4 ours-c2-8spp ours-c6 ours-c2
         ours-c4 ours-c4-8spp ours-c3 sld-c2-original sld-c4-original)
for name in "${CONFIGS[@]}"; do
    run="$OUT/runs/$name"
    if [ -f "$run/last.json" ] && grep -q "\"step\": $STEPS," "$run/last.json"; then
        continue
    fi
    args=(train --config "configs/cpu/$name.toml" --data "$DATA" --out "$run"
          --set "train.steps=$STEPS" --set "train.validate_every=$VAL_EVERY")
    for s in $TRAIN_SETS; do args+=(--set "$s"); done
    if [ -f "$run/last.json" ]; then
        args+=(--resume)
    else
        rm -rf "$run" # started but no checkpoint yet: nothing finished to keep
    fi
    log "train $name"
    t0=$(date +%s)
    "$BIN" "${args[@]}" > "$OUT/logs/$name.txt" 2>&1
    tail -n 3 "$OUT/logs/$name.txt" | tee -a "$OUT/study.log"
    log "train $name done in $(( $(date +%s) - t0 )) s"
done

# 3. Evaluation (best-validation checkpoints, as the supplemental reports).
evaluate() { # name, then the runs
    local name=$1; shift
    local dir="$OUT/eval/$name"
    [ -f "$dir/results.json" ] && return 0
    local runs=()
    for r in "$@"; do runs+=(--run "$OUT/runs/$r"); done
    log "eval $name"
    rm -rf "$dir"
    "$BIN" eval --data "$DATA/test" "${runs[@]}" --seeds "$SEEDS" --out "$dir" --format md > "$OUT/eval/$name.md.partial"
    mv "$OUT/eval/$name.md.partial" "$OUT/eval/$name.md"
}
# Table order: pixel methods on all spp, then the 8 spp set with the sample-based methods.
evaluate all kpal-c kpal-ds kpal-di ours-c2 ours-c3 ours-c4 ours-c6 ours-ds-c2 \
             kpal-c-8spp ours-c2-8spp ours-c4-8spp sld-c2 sld-c4 sld-c2-original sld-c4-original
evaluate sld sld-c4 sld-c4-original sld-c2-original sld-c2   # Figure 1
evaluate variance kpal-c ours-c4                              # Figure 3
if [ ! -f "$OUT/eval/curves.png" ]; then                      # Figure 2
    "$BIN" curves --run "$OUT/runs/ours-c4" --run "$OUT/runs/sld-c4" --out "$OUT/eval/curves.png" > "$OUT/eval/curves.md"
fi

# 4. The report: tables and figures from the evaluations, discussion from docs/results-discussion.md.
python3 scripts/results_report.py --study "$OUT" --out "$RESULTS" --bin "$BIN" --render-args "$RENDER_ARGS"
log "study done in $(( $(date +%s) - START )) s of this invocation; $RESULTS written"
