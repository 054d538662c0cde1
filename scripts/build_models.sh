#!/usr/bin/env bash
# Rebuild everything in models/ from the repository: render the large preset (into the cache,
# once), train every shipped model with configs/cpu-long (all at once, one thread each: the
# fine-tunes' budgets are CPU time, so sharing the cores does not change their steps; the first
# stages keep their configs' budgets: a fixed step count for kpal-c-demod, wall-clock minutes
# for kpal-c-stage1 and the Ours models, which therefore get fewer steps while four runs share
# the 2 cores; the shipped Ours first stages predate this script: README, "Shipped models"),
# evaluate them
# together on the large preset's test split (3 seeds, 2-32 spp), and write each model's
# folder and card (models/NAME/MODEL.md) and models/EVAL.md.
#   VIRTUAL_ENV=~/oidn scripts/build_models.sh   # the longest chain, kpal-c, is about 250 CPU-minutes (104 + 70 + 75), plus the render if not cached
#   (VIRTUAL_ENV: a venv with `pip install pyoidn`, for the OIDN rows of the table; optional)
#   MODELS="kpal-c" MINUTES=80 scripts/build_models.sh   # a subset, another budget (every stage): the other
#   models already in models/ are kept, and evaluated again beside the new ones for models/EVAL.md
# Resumable: rerun after an interruption; finished runs are kept, interrupted ones resume.
set -euo pipefail
cd "$(dirname "$0")/.."
MODELS=${MODELS:-"ours-c4 ours-c2 kpal-c kpal-c-albedo kpal-c-dropout"}
RUNS=${RUNS:-runs/models}
BIN=target/release/decompdn
cargo build --release --quiet
mkdir -p "$RUNS" models
LARGE=${DECOMPDN_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/decompdn}/large-v4
if [ ! -f "$LARGE/dataset.toml" ]; then
  echo "rendering the large preset into $LARGE (resumable)"
  "$BIN" render --preset large --out "$LARGE"
fi
# The recipe of each shipped model (docs/generalisation.md, "Feature conventions", says why
# the second stage; README, "Shipped models", what each stage gained):
# 1. STAGE1 trains configs/cpu-long/NAME.toml; kpal-c-dropout's first stage kpal-c-stage1
#    trains kpal-c-w16.toml (width 16, 7x7 kernels; docs/scaling.md says why). kpal-c's first
#    stage kpal-c-demod trains configs/cpu-long/kpal-c-demod.toml (the same recipe with albedo
#    demodulation, its blend, a feature prefilter and rotated normals from the start, and the
#    ensemble of 8; the file says why);
# 2. a fine-tune of it (train.init_from) with the same config and TUNE_SETS: each example's
#    normals turned by a random rotation, lr 5e-4, a CPU-time budget (85 minutes for
#    kpal-c-dropout, 30 for Ours); kpal-c-dropout and the Ours models also drop albedo, normal
#    and depth in 20% of the examples each, and the variance penalty is not applied again to the
#    Ours models' trained masks. kpal-c's fine-tune is on 64 px crops in batches of 2 (the same
#    pixels per step as 8 crops of 32), lr 3e-4, 70 minutes of CPU time. For Ours this is the
#    model; for the KPAL-C models it is NAME-stage2, and
# 3. NAME fine-tunes that once more for 75 minutes of CPU time: kpal-c-dropout on 64 px crops in
#    batches of 2 (the same pixels per step as 8 crops of 32), lr 3e-4; kpal-c on whole 96 px
#    training frames, one per step, lr 2e-4 (docs/generalisation.md, "Whole frames").
# The KPAL-C models' configs ask eval and denoise for an ensemble of the 8 symmetries of the
# frame (inference.ensemble; training does not read it).
stage1_of() {
  case $1 in
    kpal-c) echo kpal-c-demod ;;
    kpal-c-dropout) echo kpal-c-stage1 ;;
    *) echo "$1-stage1" ;;
  esac
}
config_of() {
  case $1 in
    kpal-c-demod | kpal-c | kpal-c-albedo) echo configs/cpu-long/kpal-c-demod.toml ;;
    kpal-c-stage1 | kpal-c-dropout) echo configs/cpu-long/kpal-c-w16.toml ;;
    *) echo "configs/cpu-long/${1%-stage1}.toml" ;;
  esac
}
TUNE_SETS=(--set train.rotate_normals=true --set train.learning_rate=5e-4 --set 'train.budget_clock="cpu"')
# The stage-2 settings of one model, into the array TUNE.
tune_sets_of() {
  case $1 in
    kpal-c) TUNE=(--set train.steps=400000 --set train.max_minutes=70 --set train.patch_size=64 --set train.batch_size=2 --set train.learning_rate=3e-4) ;;
    kpal-c-dropout) TUNE=(--set train.max_minutes=85 --set train.feature_dropout=0.2) ;;
    *) TUNE=(--set train.max_minutes=30 --set train.feature_dropout=0.2 --set 'train.variance_penalty={ weight = 10.0, until_step = 0 }') ;;
  esac
}
# The models with a third stage, and its settings (on top of the second stage's).
has_stage3() { case $1 in kpal-c | kpal-c-dropout) return 0 ;; *) return 1 ;; esac; }
# The stage-3 settings of one model (on top of its stage-2 settings), into the array STAGE3.
stage3_sets_of() {
  case $1 in
    kpal-c) STAGE3=(--set train.patch_size=96 --set train.batch_size=1 --set train.learning_rate=2e-4 --set train.max_minutes=75) ;;
    *) STAGE3=(--set train.patch_size=64 --set train.batch_size=2 --set train.learning_rate=3e-4 --set train.max_minutes=75 --set inference.ensemble=8) ;;
  esac
}
finished() { [ -f "$RUNS/$1/last.json" ] && ! grep -q '"stopped": "interrupted"' "$RUNS/$1/last.json"; }
# train_one RUN CONFIG [ARGS...]: train (or resume, or keep when finished) one run folder.
train_one() {
  local name=$1 config=$2 extra=()
  shift 2
  extra+=("$@")
  [ -n "${MINUTES:-}" ] && extra+=(--max-minutes "$MINUTES")
  if [ -f "$RUNS/$name/last.json" ]; then
    if grep -q '"stopped": "interrupted"' "$RUNS/$name/last.json"; then
      RAYON_NUM_THREADS=1 "$BIN" train --out "$RUNS/$name" --resume "${extra[@]}" >> "$RUNS/$name.log" 2>&1
    else
      echo "kept $RUNS/$name (finished)"
    fi
    return
  fi
  RAYON_NUM_THREADS=1 "$BIN" train --config "$config" --out "$RUNS/$name" "${extra[@]}" > "$RUNS/$name.log" 2>&1
}
# The second stage's run folder: the model itself, or NAME-stage2 where a third stage follows.
stage2_of() { if has_stage3 "$1"; then echo "$1-stage2"; else echo "$1"; fi; }
tune_one() {
  local TUNE
  tune_sets_of "$1"
  train_one "$(stage2_of "$1")" "$(config_of "$1")" "${TUNE_SETS[@]}" "${TUNE[@]}" --set "train.init_from=\"$RUNS/$(stage1_of "$1")\""
}
stage3_one() {
  local TUNE STAGE3
  tune_sets_of "$1"
  stage3_sets_of "$1"
  train_one "$1" "$(config_of "$1")" "${TUNE_SETS[@]}" "${TUNE[@]}" "${STAGE3[@]}" --set "train.init_from=\"$RUNS/$1-stage2\""
}
# The models fine-tuned from another finished shipped model, after its last stage:
# kpal-c-albedo is kpal-c fine-tuned with feature dropout on whole frames, 40 CPU-minutes,
# lr 2e-4 (docs/generalisation.md, "A demodulated feature-dropout model").
base_of() { case $1 in kpal-c-albedo) echo kpal-c ;; *) return 1 ;; esac; }
derived_one() {
  local base init
  base=$(base_of "$1")
  # The base as rebuilt now, or as shipped when it is not rebuilt here.
  if finished "$base"; then init="$RUNS/$base"; else init="models/$base"; fi
  train_one "$1" "$(config_of "$1")" "${TUNE_SETS[@]}" --set train.steps=400000 --set train.patch_size=96 \
    --set train.batch_size=1 --set train.learning_rate=2e-4 --set train.max_minutes=40 \
    --set train.feature_dropout=0.2 --set "train.init_from=\"$init\""
}
# First stages (each once, all at once), then second stages, then third stages, then the
# derived models. A finished model needs none of its earlier stages on this machine.
own=$(for m in $MODELS; do base_of "$m" > /dev/null || echo "$m"; done)
stage1s=$(for m in $own; do finished "$m" || finished "$(stage2_of "$m")" || stage1_of "$m"; done | sort -u)
for s1 in $stage1s; do train_one "$s1" "$(config_of "$s1")" & done
wait
for m in $own; do finished "$m" || tune_one "$m" & done
wait
for m in $own; do if has_stage3 "$m"; then stage3_one "$m" & fi; done
wait
for m in $MODELS; do if base_of "$m" > /dev/null; then derived_one "$m" & fi; done
wait
# The table's order: ours-c4, ours-c2, kpal-c, then any other model built now. The shipped
# models not rebuilt now stay in the table, evaluated again beside the new ones.
evargs=()
for m in ours-c4 ours-c2 kpal-c kpal-c-albedo kpal-c-dropout; do
  case " $MODELS " in
    *" $m "*) evargs+=(--run "$RUNS/$m") ;;
    *) if [ -f "models/$m/best/model.bpk" ]; then evargs+=(--run "models/$m"); fi ;;
  esac
done
for m in $MODELS; do
  case " ours-c4 ours-c2 kpal-c kpal-c-albedo kpal-c-dropout " in *" $m "*) ;; *) evargs+=(--run "$RUNS/$m") ;; esac
done
# The OIDN rows when the library is there (pyoidn in $VIRTUAL_ENV, or OIDN_LIBRARY).
oidn=()
if [ -n "${VIRTUAL_ENV:-}${OIDN_LIBRARY:-}" ]; then oidn=(--oidn); fi
# Every model plain and as an ensemble of 8 symmetries (the KPAL-C models ship with the latter).
"$BIN" eval --data "$LARGE/test" "${evargs[@]}" "${oidn[@]}" --seeds 3 --ensemble 1,8 --checkpoint best --format md --out "$RUNS/eval" > "$RUNS/eval.md"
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
