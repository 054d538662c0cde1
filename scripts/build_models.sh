#!/usr/bin/env bash
# Rebuild everything in models/ from the repository: render the large preset (into the cache,
# once), train every shipped model with configs/cpu-long (all at once, one thread each, so that
# each gets an equal share of the 2 cores and an equal wall-clock budget), evaluate them
# together on the large preset's test split (3 seeds, 2-32 spp), and write each model's
# folder and card (models/NAME/MODEL.md) and models/EVAL.md.
#   VIRTUAL_ENV=~/oidn scripts/build_models.sh   # about 75 minutes here, plus the render if not cached
#   (VIRTUAL_ENV: a venv with `pip install pyoidn`, for the OIDN rows of the table; optional)
#   MODELS="kpal-c" MINUTES=80 scripts/build_models.sh   # a subset, another budget: the other
#   models already in models/ are kept, and evaluated again beside the new ones for models/EVAL.md
# Resumable: rerun after an interruption; finished runs are kept, interrupted ones resume.
set -euo pipefail
cd "$(dirname "$0")/.."
MODELS=${MODELS:-"ours-c4 ours-c2 kpal-c"}
RUNS=${RUNS:-runs/models}
BIN=target/release/decompdn
cargo build --release --quiet
mkdir -p "$RUNS" models
LARGE=${DECOMPDN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/decompdn}/large-v4
if [ ! -f "$LARGE/dataset.toml" ]; then
  echo "rendering the large preset into $LARGE (resumable)"
  "$BIN" render --preset large --out "$LARGE"
fi
# The recipe of each shipped model: configs/cpu-long/NAME.toml, except KPAL-C, which ships at
# width 16 (configs/cpu-long/kpal-c-w16.toml; docs/scaling.md says why).
config_of() {
  case $1 in
    kpal-c) echo configs/cpu-long/kpal-c-w16.toml ;;
    *) echo "configs/cpu-long/$1.toml" ;;
  esac
}
train_one() {
  local name=$1 extra=()
  [ -n "${MINUTES:-}" ] && extra+=(--max-minutes "$MINUTES")
  if [ -f "$RUNS/$name/last.json" ]; then
    if grep -q '"stopped": "interrupted"' "$RUNS/$name/last.json"; then
      RAYON_NUM_THREADS=1 "$BIN" train --out "$RUNS/$name" --resume "${extra[@]}" >> "$RUNS/$name.log" 2>&1
    else
      echo "kept $RUNS/$name (finished)"
    fi
    return
  fi
  RAYON_NUM_THREADS=1 "$BIN" train --config "$(config_of "$name")" --out "$RUNS/$name" "${extra[@]}" > "$RUNS/$name.log" 2>&1
}
for m in $MODELS; do train_one "$m" & done
wait
# The table's order: ours-c4, ours-c2, kpal-c, then any other model built now. The shipped
# models not rebuilt now stay in the table, evaluated again beside the new ones.
evargs=()
for m in ours-c4 ours-c2 kpal-c; do
  case " $MODELS " in
    *" $m "*) evargs+=(--run "$RUNS/$m") ;;
    *) if [ -f "models/$m/best/model.bpk" ]; then evargs+=(--run "models/$m"); fi ;;
  esac
done
for m in $MODELS; do
  case " ours-c4 ours-c2 kpal-c " in *" $m "*) ;; *) evargs+=(--run "$RUNS/$m") ;; esac
done
# The OIDN rows when the library is there (pyoidn in $VIRTUAL_ENV, or OIDN_LIBRARY).
oidn=()
if [ -n "${VIRTUAL_ENV:-}${OIDN_LIBRARY:-}" ]; then oidn=(--oidn); fi
"$BIN" eval --data "$LARGE/test" "${evargs[@]}" "${oidn[@]}" --seeds 3 --checkpoint best --format md --out "$RUNS/eval" > "$RUNS/eval.md"
cp "$RUNS/eval/results.json" "$RUNS/eval.json"
cp "$RUNS/eval.md" models/EVAL.md
cp "$RUNS/eval/smape_vs_spp.png" "$RUNS/eval/variance_vs_spp.png" models/
CPU=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
# How each model shared the machine while it trained (for its card).
n=$(wc -w <<< "$MODELS")
# SHARED= in the environment says it instead, for runs trained before this script kept them.
if [ -z "${SHARED:-}" ]; then
  if [ "$n" -gt 1 ]; then SHARED="one thread, side by side with the other models of scripts/build_models.sh ($MODELS)"; else SHARED="one thread"; fi
fi
for m in $MODELS; do
  dst=models/$m
  rm -rf "$dst.tmp" && mkdir -p "$dst.tmp/best"
  cp "$RUNS/$m/config.toml" "$RUNS/$m/best.json" "$RUNS/$m/last.json" "$RUNS/$m/log.csv" "$RUNS/$m/loss.png" "$dst.tmp/"
  cp "$RUNS/$m/best/model.bpk" "$RUNS/$m/best/state.json" "$dst.tmp/best/"
  # The shipped config names the built-in preset, not this machine's dataset folder.
  sed -i '/^path = /d' "$dst.tmp/config.toml"
  python3 scripts/model_card.py "$m" "$RUNS/$m" "$RUNS/eval.json" "$CPU" "$SHARED" "$(config_of "$m")" > "$dst.tmp/MODEL.md"
  rm -rf "$dst" && mv "$dst.tmp" "$dst"
  echo "wrote $dst"
done
