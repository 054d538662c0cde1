#!/usr/bin/env bash
# decompdn (burn-flex) against its PyTorch twin (scripts/torch_twin.py), same networks, shapes,
# batch, patch and thread count, one process per case, run side by side on this machine.
#   PYTHON=/path/to/venv/bin/python [ROUNDS=3] scripts/bench_compare.sh [cases...]
#   BACKEND=tch TCH_VENV=/path/to/venv-with-torch-2.9.0 PYTHON=... scripts/bench_compare.sh
#   DN_FLAGS="--precision bf16" TWIN_FLAGS="--bf16 --channels-last" PYTHON=... scripts/bench_compare.sh
# DN_FLAGS go to decompdn's bench, TWIN_FLAGS to the twin (both sides at their best: bf16 on the
# AMX tile units or AVX512-BF16 against PyTorch's autocast with channels_last).
# Needs a Python with torch (pip install torch, in a venv outside the repository). BACKEND=tch
# runs decompdn on burn-tch (LibTorch from TCH_VENV's torch 2.9.0 wheel) instead of burn-flex.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c "import torch" 2>/dev/null || { echo "no torch for $PY: python3 -m venv /tmp/venv && /tmp/venv/bin/pip install torch; PYTHON=/tmp/venv/bin/python $0" >&2; exit 1; }
BACKEND=${BACKEND:-cpu}
if [ "$BACKEND" = tch ]; then
  [ -n "${TCH_VENV:-}" ] || { echo "BACKEND=tch needs TCH_VENV=<venv with pip install torch==2.9.0>" >&2; exit 1; }
  VIRTUAL_ENV=$TCH_VENV PATH=$TCH_VENV/bin:$PATH LIBTORCH_USE_PYTORCH=1 cargo build --release --features tch --example bench -q
  export LD_LIBRARY_PATH=$TCH_VENV/lib/python3.11/site-packages/torch/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
  label="burn 0.22.1 tch (LibTorch $("$TCH_VENV/bin/python" -c 'import torch; print(torch.__version__)'))"
else
  cargo build --release --example bench -q
  label="burn 0.22.1 flex"
fi
BENCH="target/release/examples/bench"
ROUNDS=${ROUNDS:-3}
read -r -a dn_flags <<<"${DN_FLAGS:-}"
read -r -a twin_flags <<<"${TWIN_FLAGS:-}"
min() { awk -v a="$1" -v b="$2" 'BEGIN { print (a + 0 < b + 0) ? a : b }'; }
max() { awk -v a="$1" -v b="$2" 'BEGIN { print (a + 0 > b + 0) ? a : b }'; }
# The machine's CPU time counters (/proc/stat: steal, and the total of the first 8 fields). On a
# VM, steal is the time the host ran something else while this machine wanted the CPU: figures
# taken while it is high measure the neighbours (one 2-core VM here showed 42% during a run).
cpu_times() { awk '/^cpu / { t = 0; for (i = 2; i <= 9; i++) t += $i; print $9, t; exit }' /proc/stat; }
steal_since() { read -r s1 t1 < <(cpu_times); awk -v s0="$1" -v t0="$2" -v s1="$s1" -v t1="$t1" 'BEGIN { printf "%.0f", (t1 > t0) ? 100 * (s1 - s0) / (t1 - t0) : 0 }'; }
cases=${*:-"kpal-c-cpu ours-c2-cpu ours-c4-cpu sld-c4-cpu kpal-c-paper-b1 ours-c4-paper-b1 sld-c4-paper-b1"}
echo "machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(nproc) cores; $("$PY" -c 'import torch; print("torch", torch.__version__)'); $label; decompdn flags: ${DN_FLAGS:-none}; twin flags: ${TWIN_FLAGS:-none}"
printf '%-18s %12s %12s %8s | %12s %12s %8s | %8s %8s | %s\n' case "dn step s" "torch step s" ratio "dn s/MP" "torch s/MP" ratio "dn MiB" "torch MiB" "steal % (max dn/torch)"
for c in $cases; do
  case $c in
    kpal-c-cpu) cfg=configs/cpu/kpal-c.toml; sets=() ;;
    ours-c2-cpu) cfg=configs/cpu/ours-c2.toml; sets=() ;;
    ours-c4-cpu) cfg=configs/cpu/ours-c4.toml; sets=() ;;
    kpal-c-paper-b1) cfg=configs/paper/kpal-c.toml; sets=(--set train.batch_size=1) ;;
    kpal-c-paper) cfg=configs/paper/kpal-c.toml; sets=() ;;
    ours-c4-paper) cfg=configs/paper/ours-c4.toml; sets=() ;;
    ours-c4-paper-b1) cfg=configs/paper/ours-c4.toml; sets=(--set train.batch_size=1) ;;
    sld-c4-cpu) cfg=configs/cpu/sld-c4.toml; sets=() ;;
    sld-c4-paper-b1) cfg=configs/paper/sld-c4.toml; sets=(--set train.batch_size=1) ;;
    *) echo "unknown case $c" >&2; exit 1 ;;
  esac
  # ROUNDS alternating runs of each side; the fastest of each figure counts (this VM's speed
  # drifts by up to ~30% over minutes, and interference only ever slows a run down).
  dstep=1e9; dinf=1e9; dmem=0; tstep=1e9; tinf=1e9; tmem=0; dsteal=0; tsteal=0
  for _ in $(seq "$ROUNDS"); do
    read -r s0 t0 < <(cpu_times)
    dn=$($BENCH "$cfg" "${sets[@]}" --infer-size 256 --backend "$BACKEND" "${dn_flags[@]}" 2>/dev/null)
    dsteal=$(max "$dsteal" "$(steal_since "$s0" "$t0")")
    dstep=$(min "$dstep" "$(sed -E 's/.*train step ([0-9.]+) s.*/\1/' <<<"$dn")")
    dinf=$(min "$dinf" "$(sed -E 's/.*inference ([0-9.]+) s\/MP.*/\1/' <<<"$dn")")
    dmem=$(sed -E 's/.*peak RSS ([0-9]+) MiB.*/\1/' <<<"$dn")
    read -r s0 t0 < <(cpu_times)
    read -r _ ts ti tmem < <("$PY" scripts/torch_twin.py "$c" --threads "$(nproc)" "${twin_flags[@]}")
    tsteal=$(max "$tsteal" "$(steal_since "$s0" "$t0")")
    tstep=$(min "$tstep" "$ts"); tinf=$(min "$tinf" "$ti")
  done
  printf '%-18s %12.4f %12.4f %8.2f | %12.3f %12.3f %8.2f | %8s %8s | %s / %s\n' "$c" "$dstep" "$tstep" "$(echo "$dstep / $tstep" | bc -l)" "$dinf" "$tinf" "$(echo "$dinf / $tinf" | bc -l)" "$dmem" "$tmem" "$dsteal" "$tsteal"
done
for _ in $(seq "$ROUNDS"); do
  read -r s0 t0 < <(cpu_times)
  dn=$($BENCH --unet 64 --batch 4 --size 128 --backend "$BACKEND" "${dn_flags[@]}" 2>/dev/null)
  dsteal=$(steal_since "$s0" "$t0")
  read -r s0 t0 < <(cpu_times)
  read -r _ tf tfb _ < <("$PY" scripts/torch_twin.py unet --threads "$(nproc)" "${twin_flags[@]}")
  tsteal=$(steal_since "$s0" "$t0")
  echo "U-Net alone (4x64x128x128, widths 64/128/256): decompdn: ${dn#*: } (steal ${dsteal}%)"
  echo "U-Net alone: torch forward ${tf} s, forward+backward ${tfb} s (steal ${tsteal}%)"
done
