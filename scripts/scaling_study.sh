#!/usr/bin/env bash
# The KPAL-C scaling study behind configs/cpu-long (docs/scaling.md): width x data size x steps
# at an equal wall-clock budget per run. Runs go two at a time with one thread each (2 cores).
#   MINUTES=5 scripts/scaling_study.sh          # ~4 runs x 5 min, two at a time: ~11 min
# Resumable: a run with a finished last.json is skipped. Needs the large preset in the cache
# (`decompdn render --preset large --out "$DECOMPDN_CACHE/large-v4"`, or let train render it).
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${MINUTES:-5}
OUT=${OUT:-runs/scaling}
BIN=${BIN:-target/release/decompdn}
LARGE=${LARGE:-${DECOMPDN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/decompdn}/large-v4}
cargo build --release --quiet
mkdir -p "$OUT"
# name | overrides
RUNS=(
  "w12-large|model.width=12 data.preset=\"large\""
  "w24-large|model.width=24 data.preset=\"large\""
  "w24-default|model.width=24 data.preset=\"default\""
  "w24-p64-large|model.width=24 train.patch_size=64 train.batch_size=2 data.preset=\"large\""
)
run_one() {
  local name=$1 sets=$2 args=()
  for s in $sets; do args+=(--set "$s"); done
  if [ -f "$OUT/$name/last.json" ] && ! grep -q '"stopped": "interrupted"' "$OUT/$name/last.json"; then
    echo "skip $name (done)"; return
  fi
  local resume=()
  [ -f "$OUT/$name/last.json" ] && resume=(--resume)
  RAYON_NUM_THREADS=1 "$BIN" train --config configs/cpu/kpal-c.toml "${args[@]}" \
    --set train.steps=1000000 --set train.validate_every=500 --set train.checkpoint_every=2000 \
    --max-minutes "$MINUTES" --out "$OUT/$name" "${resume[@]}" > "$OUT/$name.log" 2>&1
  echo "done $name"
}
for ((i = 0; i < ${#RUNS[@]}; i += 2)); do
  for j in $i $((i + 1)); do
    [ $j -lt ${#RUNS[@]} ] || continue
    IFS='|' read -r name sets <<< "${RUNS[$j]}"
    run_one "$name" "$sets" &
  done
  wait
done
# Every run on the same test split (the large preset's, held-out family included), 1 seed.
evargs=()
for r in "${RUNS[@]}"; do evargs+=(--run "$OUT/${r%%|*}"); done
"$BIN" eval --data "$LARGE/test" "${evargs[@]}" --spp 2,8,32 --format md --checkpoint best > "$OUT/eval.md"
cat "$OUT/eval.md"
# Table: best validation SMAPE (large val split at 8 spp is each run's own val split), steps,
# and validation SMAPE at fixed steps.
python3 - "$OUT" <<'PY'
import csv, json, os, sys
out = sys.argv[1]
rows = []
for name in sorted(os.listdir(out)):
    p = os.path.join(out, name)
    if not os.path.isdir(p) or not os.path.exists(os.path.join(p, "last.json")):
        continue
    last = json.load(open(os.path.join(p, "last.json")))
    vals = {int(r["step"]): float(r["val_smape"]) for r in csv.DictReader(open(os.path.join(p, "log.csv"))) if r["val_smape"]}
    at = lambda s: f"{vals[s]:.4f}" if s in vals else "-"
    rows.append(f"| {name} | {last['step']} | {last['elapsed_s']:.0f} | {at(1000)} | {at(2000)} | {at(4000)} | {last['best_val']:.4f} (step {last['best_step']}) |")
print("| run | steps | seconds | val@1000 | val@2000 | val@4000 | best val |")
print("|---|---:|---:|---:|---:|---:|---:|")
print("\n".join(rows))
PY
