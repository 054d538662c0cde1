#!/usr/bin/env bash
# The reproduction study (issue 16): every method of the paper's comparison, trained with the
# long recipe (configs/cpu-long) on the large preset at an equal budget of CPU time, each
# evaluated on the large test split (3 seeds, 2-32 spp; the S-LD pair at 8 spp, the spp with
# per-sample files), then docs/results.md written from the committed results.
#
#   scripts/reproduce.sh                       # about 5 hours here (19 runs of 25 CPU-minutes, 2 at a time)
#   BUDGET=2 ONLY="kpal-c-seed0" scripts/reproduce.sh   # one run, another budget (a smoke test)
#
# Equal-budget rule: every run gets BUDGET minutes of CPU time (train.budget_clock = "cpu",
# one thread per run, JOBS runs side by side), with batch 8 for every pixel method (equal
# patches per step) and 4 for S-LD. The supplemental equalises time per step instead (batch
# 12 : 6 : 3); here the time itself is measured and equalised, and each run's step count is
# whatever fits (it is in the report). CPU time rather than wall time, so that a run that
# waits for a core (a build beside it) is not charged for the wait.
#
# Resumable across machines: each finished run's small outputs (config, log, checkpoint
# pointers, best weights without the optimizer state, its eval records as JSON) are copied
# into $RESULTS/RUN/ (committed to git; COMMIT=1 commits each as it lands), and a run whose
# $RESULTS/RUN/eval.json exists is skipped. Run folders live in $WORK (not committed): an interrupted run resumes from its last
# checkpoint on the same machine, and starts over on a fresh one.
set -euo pipefail
cd "${ROOT:-$(dirname "$0")/..}"
BUDGET=${BUDGET:-25}
JOBS=${JOBS:-2}
WORK=${WORK:-runs/study}
RESULTS=${RESULTS:-study}
REPORT=${REPORT:-docs/results.md}
COMMIT=${COMMIT:-0}
EVAL_SEEDS=${EVAL_SEEDS:-3}
# Runs: CONFIG-seedN. Seed 0 of every method first, so that an interrupted study has the whole
# comparison; then the headline methods' seeds 1 and 2 (the seed spread).
METHODS="kpal-c ours-c4 ours-c2 kpal-ds kpal-di ours-c3 ours-ds-c2 sld-c4 sld-c4-original sld-c2 sld-c2-original kpal-c-8spp ours-c4-8spp"
HEADLINE="kpal-c ours-c2 ours-c4"
RUNS=()
for m in $METHODS; do RUNS+=("$m-seed0"); done
for s in 1 2; do for m in $HEADLINE; do RUNS+=("$m-seed$s"); done; done
if [ -n "${ONLY:-}" ]; then read -r -a RUNS <<< "$ONLY"; fi

mkdir -p "$WORK/logs" "$WORK/eval" "$RESULTS"
log() { printf '[%s] %s\n' "$(date +%H:%M:%S)" "$*" | tee -a "$WORK/study.log"; }
cargo build --release --quiet
# The study runs its own copy of the binary: rebuilding the tree meanwhile does not change it.
BIN="$WORK/decompdn"
if [ ! -x "$BIN" ] || ! cmp -s target/release/decompdn "$BIN"; then cp target/release/decompdn "$BIN"; fi
DATA=${DATA:-${DECOMPDN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/decompdn}/large-v4}
if [ ! -f "$DATA/dataset.toml" ]; then
  log "rendering the large preset into $DATA (resumable)"
  "$BIN" render --preset large --out "$DATA"
fi
export BIN DATA WORK RESULTS BUDGET COMMIT EVAL_SEEDS

# Whether a run folder holds a finished run: a last.json that was not interrupted and has
# reached its planned step count (a run killed without a checkpoint pointer update is not).
finished() {
  python3 - "$1/last.json" <<'EOF'
import json, sys
try:
    s = json.load(open(sys.argv[1]))
except (OSError, ValueError):
    sys.exit(1)
stopped, planned = s.get("stopped"), s.get("planned_steps")
done = stopped == "time budget" or (stopped is None and planned is not None and s["step"] >= planned)
sys.exit(0 if done else 1)
EOF
}
export -f finished

one_run() {
  local name=$1 config=${1%-seed*} seed=${1##*-seed}
  local run="$WORK/$name" out="$RESULTS/$name" txt="$WORK/logs/$name.txt"
  [ -f "$out/eval.json" ] && { echo "[$(date +%H:%M:%S)] kept $name (results committed)"; return 0; }
  if ! finished "$run"; then
    local args=(train --out "$run")
    if [ -f "$run/last.json" ]; then
      args+=(--resume)
    else
      rm -rf "$run"
      args+=(--config "configs/cpu-long/$config.toml" --max-minutes "$BUDGET"
             --set train.budget_clock=cpu --set "train.seed=$seed")
    fi
    echo "[$(date +%H:%M:%S)] train $name"
    RAYON_NUM_THREADS=1 "$BIN" "${args[@]}" >> "$txt" 2>&1 || { echo "train $name failed: see $txt"; return 1; }
  fi
  local spp=()
  case $config in sld-*) spp=(--spp 8) ;; esac
  echo "[$(date +%H:%M:%S)] eval $name"
  rm -rf "$WORK/eval/$name"
  RAYON_NUM_THREADS=1 "$BIN" eval --data "$DATA/test" --run "$run" --seeds "$EVAL_SEEDS" "${spp[@]}" \
      --format md --out "$WORK/eval/$name" > "$WORK/eval/$name.md" 2>> "$txt" || { echo "eval $name failed: see $txt"; return 1; }
  # The small outputs, written as a whole folder then renamed into place.
  rm -rf "$out.part"
  mkdir -p "$out.part"
  cp "$run/config.toml" "$run/log.csv" "$run/last.json" "$run/best.json" "$out.part/"
  [ -f "$run/health.csv" ] && cp "$run/health.csv" "$out.part/"
  mkdir -p "$out.part/best"
  cp "$run/best/model.bpk" "$run/best/state.json" "$out.part/best/"   # not optim.bpk: evaluation needs the weights only
  cp "$WORK/eval/$name.md" "$out.part/eval.md"
  cp "$WORK/eval/$name/results.json" "$out.part/eval.json"
  tail -n 5 "$txt" > "$out.part/train.txt"
  rm -rf "$out"
  mv "$out.part" "$out"
  echo "[$(date +%H:%M:%S)] done $name: $(grep -o '"best_val": [0-9.]*' "$out/best.json" || true)"
  if [ "$COMMIT" = 1 ]; then
    git add "$out" && git commit --quiet -m "study: $name" -- "$out" || echo "commit of $out failed; commit it by hand"
  fi
}
export -f one_run

START=$(date +%s)
log "study: ${#RUNS[@]} runs, BUDGET=$BUDGET CPU-min, JOBS=$JOBS, DATA=$DATA"
printf '%s\n' "${RUNS[@]}" | xargs -P "$JOBS" -I{} bash -c 'one_run "$@"' _ {} 2>&1 | tee -a "$WORK/study.log"
log "runs done in $(( $(date +%s) - START )) s of this invocation"

# The baseline rows (noisy input, cross-bilateral, OIDN when the library is there) once.
if [ ! -f "$RESULTS/baselines/eval.json" ]; then
  oidn=()
  if [ -n "${VIRTUAL_ENV:-}${OIDN_LIBRARY:-}" ]; then oidn=(--oidn); fi
  rm -rf "$WORK/eval/baselines" "$RESULTS/baselines.part"
  "$BIN" eval --data "$DATA/test" --seeds "$EVAL_SEEDS" "${oidn[@]}" --format md --out "$WORK/eval/baselines" > "$WORK/eval/baselines.md"
  mkdir -p "$RESULTS/baselines.part"
  cp "$WORK/eval/baselines/results.json" "$RESULTS/baselines.part/eval.json"
  cp "$WORK/eval/baselines.md" "$RESULTS/baselines.part/eval.md"
  mv "$RESULTS/baselines.part" "$RESULTS/baselines"
fi

python3 scripts/results_report.py --study "$RESULTS" --out "$REPORT" --bin "$BIN"
log "study done in $(( $(date +%s) - START )) s of this invocation; $REPORT written"
