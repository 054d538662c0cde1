#!/usr/bin/env python3
"""Write the model card (MODEL.md) of a shipped model from its run folder and the joint eval.

usage: model_card.py NAME RUN_DIR EVAL_JSON CPU_NAME [HOW_SHARED [RECIPE]]   (called by scripts/build_models.sh)
RECIPE is the config file it was trained with (default configs/cpu-long/NAME.toml).
HOW_SHARED says how the run shared the machine ("one thread, side by side with ..."); without it
the card says what scripts/build_models.sh did before it passed one.
"""
import json
import sys
import tomllib

name, run, eval_json, cpu = sys.argv[1:5]
shared = sys.argv[5] if len(sys.argv) > 5 else None
recipe = sys.argv[6] if len(sys.argv) > 6 else f"configs/cpu-long/{name}.toml"
cfg = tomllib.load(open(f"{run}/config.toml", "rb"))
last = json.load(open(f"{run}/last.json"))
best = json.load(open(f"{run}/best.json"))
res = json.load(open(eval_json))
methods, spp = res["methods"], res["spp"]
summary = {(s["method"], s["spp"]): s for s in res["summary"]}
BASE = {"kpal-c": "KPAL-C", "kpal-c-albedo": "KPAL-C", "kpal-c-dropout": "KPAL-C", "ours-c2": "Ours-C2", "ours-c4": "Ours-C4"}
# eval names two runs of one method by their folders: "KPAL-C (kpal-c)", "KPAL-C (kpal-c-dropout)".
method = BASE.get(name, name)
if any(me == f"{method} ({name})" or me.startswith(f"{method} ({name}),") for me in methods):
    method = f"{method} ({name})"
# eval's row of the model as shipped: with its config's inference.ensemble ("..., ensemble of 8").
plain = method
ensemble = cfg.get("inference", {}).get("ensemble", 1)
if ensemble > 1:
    method = f"{plain}, ensemble of {ensemble}"
if method not in methods:
    sys.exit(f"model_card.py: {eval_json} has no row {method!r} (rows: {methods})")
# Whether the learned masks have left the uniform split is measured in the README, not here.
masks_note = (
    "\nHow far its learned masks are from a uniform split: README, \"What the masks learn at these budgets\".\n"
    if name.startswith("ours") else ""
)
m, t = cfg["model"], cfg["train"]


# The card's tables hold this model and the reference rows (noisy input, bilateral, OIDN), not
# the other shipped models: rebuilding one model leaves the others' cards true; the joint table is
# models/EVAL.md.
SHIPPED = {"KPAL-C", "Ours-C2", "Ours-C4"}


def base_of(me):
    return me.split(" (")[0].split(", ensemble of ")[0]


# This model's rows (plain and any ensembles) and the reference rows.
shown = [me for me in methods if me == plain or me.startswith(plain + ", ensemble of ") or base_of(me) not in SHIPPED]


def table(metric, fmt):
    out = ["| method | " + " | ".join(f"{p} spp" for p in spp) + " |", "|---|" + "---:|" * len(spp)]
    for me in shown:
        vals = [summary[(me, p)][metric] for p in spp]
        cell = [fmt.format(v) if v is not None else "n/a" for v in vals]
        bold = "**" if me == method else ""
        out.append(f"| {bold}{me}{bold} | " + " | ".join(cell) + " |")
    return "\n".join(out)


beats = all(
    summary[(method, p)]["smape"] < min(summary[("Noisy input", p)]["smape"], summary[("Cross-bilateral", p)]["smape"])
    for p in spp
)
deg = [r for r in res["degenerate"] if r["method"] == method]
n_rec = sum(1 for r in res["records"] if r["method"] == method)
# SMAPE by family group: the held-out motion-grid scenes against the rest, every spp.
def family_split():
    rows = ["| method | scenes | " + " | ".join(f"{p} spp" for p in spp) + " |", "|---|---|" + "---:|" * len(spp)]
    for me in shown:
        for label, held in [("held-out motion-grid", True), ("the other families", False)]:
            vals = []
            for p in spp:
                v = [r["smape"] for r in res["records"] if r["method"] == me and r["spp"] == p and ("motion-grid" in r["scene"]) == held]
                vals.append(f"{sum(v) / len(v):.4f}" if v else "n/a")
            rows.append(f"| {me} | {label} | " + " | ".join(vals) + " |")
    return "\n".join(rows)


# scripts/build_models.sh trains its models side by side with one thread each (RAYON_NUM_THREADS=1).
if shared:
    side = ", " + shared
else:
    side = ", one thread, side by side with the other models of scripts/build_models.sh" if t.get("max_minutes", 0) >= 60 else ", alone (2 threads)"
default = {
    "kpal-c": " (the default when neither --run nor --model is given)",
    "kpal-c-albedo": " (the default instead of kpal-c when neither --run nor --model is given and the input has an albedo but lacks normal or depth)",
    "kpal-c-dropout": " (the default instead of kpal-c when neither --run nor --model is given and the input lacks albedo; and for any other partial input when kpal-c-albedo is absent)",
}.get(name, "")
skip = ", `model.feature_skip = true`: each child's residual block adds onto the parent's features" if m.get("feature_skip") else ""
if m.get("normalize_exposure"):
    skip += ", `model.normalize_exposure = true`: each frame is denoised at a normalised exposure, so the model is scale-equivariant"
if m.get("firefly_clamp"):
    skip += f", `model.firefly_clamp = {m['firefly_clamp']}`"
if m.get("feature_prefilter"):
    p = m["feature_prefilter"]
    skip += (f", `model.feature_prefilter`: a learned prefilter of albedo and normal (width {p['width']}, "
             f"{p['kernel_size']}x{p['kernel_size']} kernels at {p['kernel_scales']} scales, L1 weight "
             f"{t.get('prefilter_loss_weight', 1.0)} towards the reference's features)")
if m.get("demodulate_albedo"):
    skip += ", `model.demodulate_albedo = true`: the kernels filter the colour divided by the albedo, which is multiplied back"
if m.get("demodulation_blend"):
    skip += ", `model.demodulation_blend = true`: a per-pixel weight blends the demodulated filtering with the plain one"
# The training-side keys that change what the model can take (README, "train").
augment = []
if t.get("rotate_normals"):
    augment.append("`train.rotate_normals = true` (each example's normals turned by a random rotation: the model does not depend on the frame normals are written in)")
if t.get("feature_dropout"):
    augment.append(f"`train.feature_dropout = {t['feature_dropout']}` (albedo, normal and depth each zeroed in that share of the examples: it denoises inputs that lack them, given zeros with a notice)")
augment_line = ("\n- **Feature augmentations**: " + "; ".join(augment) + ".") if augment else ""
# The earlier stages: follow train.init_from through the run folders that are on this machine.
def stages_before(cfg_train):
    out, src = [], cfg_train.get("init_from")
    while src:
        try:
            c = tomllib.load(open(f"{src}/config.toml", "rb"))
            l = json.load(open(f"{src}/last.json"))
        except OSError:
            out.append(f"`{src}` (not on this machine)")
            break
        ct = c["train"]
        out.append(
            f"`{src.rstrip('/').split('/')[-1]}`: {l['step']} steps of batch {ct['batch_size']} ({ct['patch_size']} px crops), lr {ct['learning_rate']},"
            f" {l['elapsed_s'] / 60:.0f} min" + (f", from `{ct['init_from']}`" if ct.get("init_from") else "")
        )
        src = ct.get("init_from")
    return out[::-1]


earlier = stages_before(t)
tuned = (
    f"\n- **Fine-tuned** (stage {len(earlier) + 1} of `scripts/build_models.sh`) from the best weights of `{t['init_from']}` (`train.init_from`); the steps and time above are this stage's only."
    " Earlier stages, first to last: " + "; ".join(earlier) + "."
    if t.get("init_from") else ""
)
oidn_note = ("OIDN rows: " + res["oidn"] + ".") if res.get("oidn") else ""
ensemble_line = (
    f"\n- **Inference**: `[inference] ensemble = {ensemble}` in its config: `denoise` and `eval` give the per-pixel median of its outputs on"
    f" {ensemble} symmetries of the frame (flips and transposes), {ensemble} inferences per frame; `--ensemble 1` turns it off."
    if ensemble > 1 else ""
)
timing = "\n".join(f"- {t['method']}: {t['seconds_per_megapixel']:.3f}" for t in res.get("timing", []) if t["method"] in shown)
base = BASE.get(name, name)
trained = (
    f"first stage trained with `{recipe}`, then fine-tuned (below; `scripts/build_models.sh`)"
    if t.get("init_from") else f"trained with `{recipe}` (`scripts/build_models.sh`)"
)
print(f"""# {base} (shipped model `{name}`)

{base} as described in the README (method `{m['method']}`, K = {m['components']}, width {m['width']},
{m['kernel_size']}x{m['kernel_size']} kernels at {m['kernel_scales']} scales{skip}),
{trained}; its exact config is `config.toml` here.

- **Data**: the built-in renderer only: `render --preset large` (256 train scenes of 96x96 from
  the seven training families, 2 noisy seeds per spp level 2-32, 1024 spp references; the
  held-out `motion-grid` family is never trained on).
- **Training**: {last['step']} steps of batch {t['batch_size']} ({t['patch_size']} px crops) in
  {last['elapsed_s'] / 60:.1f} min of wall-clock time (budget {t.get('max_minutes', 'none')} min{' of CPU time' if t.get('budget_clock') == 'cpu' else ''},
  planned {last.get('planned_steps', t['steps'])} steps) on a 2-core {cpu}{side}. Adam, lr {t['learning_rate']} with x0.1 at 80% and 90%,
  variance penalty {t['variance_penalty']['weight']} until step {t['variance_penalty']['until_step']}.{tuned}{augment_line}
- **Weights**: `best/model.bpk`, the best validation checkpoint: step {best['best_step']},
  validation SMAPE {best['best_val']:.4f} (large val split, 8 spp).{ensemble_line}
- **Use**: `decompdn denoise --model {name} --input F.exr --output G.exr`{default};
  `decompdn eval --data DIR/test --run models/{name}`.

## Evaluation

`decompdn eval --data <large>/test --run models/ours-c4 --run models/ours-c2 --run models/kpal-c
--run models/kpal-c-albedo --run models/kpal-c-dropout --seeds 3 --ensemble 1,8 --oidn` (24 test scenes of 96x96 rendered by the built-in renderer, 8 of them the held-out
`motion-grid` family; 2048 spp references, whose own noise is about 0.009 SMAPE; 3 seeds).
Degenerate outputs of this model: {len(deg)} of {n_rec}. {oidn_note}
This model's rows beside the reference rows; every shipped model side by side: `models/EVAL.md`.

SMAPE (lower is better):

{table('smape', '{:.4f}')}

relMSE:

{table('relmse', '{:.4f}')}

PSNR (dB, tonemapped):

{table('psnr', '{:.2f}')}

SMAPE on the held-out family and on the rest:

{family_split()}

Time per megapixel (s/MP, this machine, same run):

{timing}

{method} {'beats' if beats else 'does NOT beat'} both the noisy input and the cross-bilateral filter at every spp level here.
{masks_note}""")
