#!/usr/bin/env bash
# The exact commands that made this model folder (run from anywhere): the recipe of
# models/recipe.sh on the prepreg ply (the simulator's default) with the compact-patch4 stem and
# the learning rate and batch Optuna found for models/plyfollow-compact (no search of its own);
# about 1.7 hours on the 2-core machine of BENCHMARKS.md, run alone (the dataset ~1 h, training
# 40 min). WORK (default /tmp/plyfollow-ship) holds the dataset (~11 GB) and the prepared arrays
# (~2 GB); the WORK of models/plyfollow-compact/reproduce.sh is the same dataset, reused.
# The card's [camera] table is written by hand afterwards (the training does not know the camera).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
ARCH=compact-patch4 LR=0.0007957489130278428 BATCH=128 exec "$root/models/recipe.sh" models/plyfollow-compact-patch4 "${WORK:-/tmp/plyfollow-ship}"
