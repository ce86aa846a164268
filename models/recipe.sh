#!/usr/bin/env bash
# The shipped models' recipe, from a synthetic dataset to an evaluated model folder:
#   models/recipe.sh OUT WORK [extra `plyfollow-sim dataset` arguments, e.g. --material cotton_60x90]
# OUT is the model folder (its name is the card's), WORK holds the dataset (~12 GB) and the
# prepared arrays (~2 GB); LR and BATCH, both set, replace the search; ARCH (default compact)
# is the training's --arch. A dataset already in WORK is resumed, not rendered again. About
# 2.5–3 hours on the 2-core machine of BENCHMARKS.md, run alone (torch's threads slow down many
# times over beside another job: training/README.md).
set -euo pipefail
if [ $# -lt 2 ]; then
    echo "usage: $0 OUT WORK [plyfollow-sim dataset arguments...]" >&2
    exit 2
fi
out="$1"
work="$2"
shift 2
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
cargo build --release -p plyfollow-sim -p plyfollow-io -p plyfollow-tools
bin=target/release

# 1. The synthetic dataset: the paper's grid (±0.105 m by 0.03 m, ±20° by 5°) and its nine
#    grasp configurations; 15 % of the 41472 poses per grasp sampled (seeded), one shot per
#    pose, the person's body drawn as in the demo, each frame's floor at a random height within
#    ±0.20 m (so the CNN cannot read z off the floor's distance). 55 989 frames.
"$bin/plyfollow-sim" dataset --config config/sim.toml --out "$work/data" \
    --fraction 0.15 --shots 1 --body-visible true --floor-jitter-m 0.2 "$@"
# 2. The paper's split by label: g2, g6 and g7 left out (the unused-grasp set; one per spacing
#    and per offset of Fig. 6), 1/5 of the rest for testing, member k validating on part k.
"$bin/plyfollow-data" split "$work/data" --grasps g1,g3,g4,g5,g8,g9 --seed 1
# 3. The deployment preprocessing (96×96).
"$bin/plyfollow-data" prepare "$work/data" --preprocess training/configs/compact-preprocess.toml --out "$work/prep"
# 4. Optuna over the learning rate and the batch size, on a part of fold 0 (skipped when LR and
#    BATCH are both given, e.g. another model's search result).
if [ -n "${LR:-}" ] && [ -n "${BATCH:-}" ]; then
    best() { if [ "$1" = lr ]; then echo "$LR"; else echo "$BATCH"; fi; }
else
    training/run.sh search --prepared "$work/prep" --split "$work/data/split.csv" --arch "${ARCH:-compact}" \
        --trials 5 --epochs 3 --limit-batches 50 --batches 32,64,128 --lr-min 3e-4 --lr-max 3e-3 \
        --rot-deg 1 --shift-px 1 --out "$work/search.json"
    best() { python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['best'][sys.argv[2]])" "$work/search.json" "$1"; }
fi
# 5. The three members (the lr and batch the search found), export, verification, card.
training/run.sh train --prepared "$work/prep" --split "$work/data/split.csv" --arch "${ARCH:-compact}" \
    --name "$(basename "$out")" --out "$out" --force --lr "$(best lr)" --batch "$(best batch)" \
    --epochs 45 --rot-deg 1 --shift-px 1
# 6. The Rust side's evaluation (box plots, tables, spread calibration) over the test and
#    unused-grasp sets.
"$bin/plyfollow-data" eval --model "$out" --prepared "$work/prep" \
    --split "$work/data/split.csv" --sets test,unused_grasp --out "$out/eval"
