#!/usr/bin/env bash
# The paper's ablation at equal budget: WCV (weighted), WCV unweighted, regression head,
# all three from the same stage-1 encoder, same data, seed, steps and losses where they apply.
#
#   scripts/ablation.sh DATA_DIR TEST_DIR STAGE1_WEIGHTS OUT_DIR
#
# DATA_DIR / TEST_DIR: `dvm synth` train / test folders (README "Training"); STAGE1_WEIGHTS:
# a pretext run's model.safetensors (`dvm train --pretext --token-weight 1 ...`).
# One CPU thread per run; the three runs go in parallel (about 50 min each on this machine).
# The regression head has no voxel assignment, so the surface and occupancy losses do not
# reach it; L_ae, the 6D rotation loss and token matching train it like the others.
set -euo pipefail
if [ $# -ne 4 ]; then
    echo "usage: $0 DATA_DIR TEST_DIR STAGE1_WEIGHTS OUT_DIR" >&2
    exit 2
fi
DATA=$1 TEST=$2 INIT=$3 OUT=$4
mkdir -p "$OUT"
# The recipe of the bundled weights' second stage (S2 in weights/dvmnet-lite-wip.md).
cat >"$OUT/recipe.json" <<JSON
{"model": "lite", "steps": 3500, "batch": 16, "lr": 0.0005, "threads": 1, "warmup": 100, "seed": 0,
 "surface_weight": 1.0, "occupancy_weight": 1.0, "token_weight": 0.5, "surface_points": 256,
 "curriculum_start_deg": 60, "curriculum_steps": 2500, "val_every": 500, "val_pairs": 256}
JSON
run() {  # name, model override
    dvm train --config "$OUT/recipe.json" --data "$DATA" --val-data "$TEST" --out "$OUT/$1" \
        --set "$2" --init "$INIT" >"$OUT/$1.log" 2>&1
    dvm eval --pairs "$TEST/pairs.jsonl" --gt "$TEST/gt.jsonl" --rotation dvmnet \
        --weights "$OUT/$1/model.safetensors" -o "$OUT/$1.json" >>"$OUT/$1.log" 2>&1
}
run wcv weighting=both &
run unweighted weighting=none &
run regression head=regression &
wait
for name in wcv unweighted regression; do
    python3 -c "import json,sys; m=json.load(open(sys.argv[1]))['method']; \
print(f\"{sys.argv[2]:<12} mean {m['mean_deg']:.1f}  median {m['median_deg']:.1f}  Acc@30 {m['acc30']:.2f}\")" \
        "$OUT/$name.json" "$name"
done
