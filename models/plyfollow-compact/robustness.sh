#!/usr/bin/env bash
# Robustness to what training never saw: this model on synthetic prepreg sets that each change one
# thing its training data held fixed. Every set is rendered like the model's own data (the
# person's body drawn, the floor randomised ±0.20 m) but 0.5 % of the grid per grasp with another
# seed (7), split the shipped way (trained grasps g1 g3 g4 g5 g8 g9, seed 1), and evaluated over
# its test and unused-grasp sets (`eval-robust-<name>/`: box plots, tables, spread calibration).
# About 25 minutes on the 2-core machine of BENCHMARKS.md; WORK (default
# /tmp/plyfollow-robustness) holds the datasets (~0.4 GB each). MODEL (default this folder)
# evaluates another model folder on the same sets, writing into that folder.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
work="${WORK:-/tmp/plyfollow-robustness}"
model="$(cd "${MODEL:-$here}" && pwd)"
cd "$root"
cargo build --release --quiet -p plyfollow-sim -p plyfollow-tools
bin=target/release
# The prepreg preset 10 % wider (0.66 m instead of 0.60 m; everything else the preset's).
wider='sim.ply.custom_material={ name = "prepreg_66", width_m = 0.66, length_m = 0.90, thickness_m = 0.00045, areal_mass_kg_m2 = 0.60, stretch_stiffness_n_m = 5.0e6, shear_stiffness_n_m = 2.0e3, bend_stiffness_n_m = 0.002018898, damping_per_s = 1.0, air_drag_coefficient = 1.2, reflectivity = 0.5, rest_span_m = 0.60 }'
# name|the one change, as --set arguments (none: the unchanged baseline at the same sampling)
sets=(
    "unchanged|"
    "mount_shift|sim.dataset.camera_offset_jitter_m=0.01"
    "mount_turn|sim.dataset.camera_angle_jitter_deg=2.0"
    "noise_2x|sim.camera.sensor.noise_a_mm=1.0 sim.camera.sensor.noise_b_mm_per_m2=3.0"
    "flying_pixels|sim.camera.sensor.flying_pixel_probability=0.5"
    "wider_ply|$wider"
    "other_person|sim.world.body={ hand_height_m = 1.20, torso_distance_m = 0.15 }"
    "shared_roll|sim.dataset.shared_roll_deg=20.0"
)
for entry in "${sets[@]}"; do
    name="${entry%%|*}"
    change="${entry#*|}"
    args=()
    if [ "$name" = wider_ply ]; then
        args+=(--set "$wider")
    elif [ "$name" = other_person ]; then
        args+=(--set "$change")
    else
        for s in $change; do args+=(--set "$s"); done
    fi
    d="$work/$name"
    if [ ! -f "$d/labels.csv" ]; then
        "$bin/plyfollow-sim" dataset --config config/sim.toml --out "$d" --quiet \
            --fraction 0.005 --shots 1 --body-visible true --floor-jitter-m 0.2 --seed 7 "${args[@]}"
    fi
    "$bin/plyfollow-data" split "$d" --grasps g1,g3,g4,g5,g8,g9 --seed 1 >/dev/null
    if [ ! -f "$d-prep/prepare.toml" ]; then
        "$bin/plyfollow-data" prepare "$d" --preprocess "$model/model.toml" --out "$d-prep" >/dev/null
    fi
    "$bin/plyfollow-data" eval --model "$model" --prepared "$d-prep" --split "$d/split.csv" \
        --sets test,unused_grasp --out "$model/eval-robust-$name" >/dev/null
    echo "$name: $model/eval-robust-$name/errors.md"
done
