#!/usr/bin/env bash
# Set up (scripts/setup.sh), then the main job on the bundled fixtures:
# build a StructureNet-format dataset, detect relations of one shape, train the
# box VAE briefly, sample, reconstruct, interpolate, evaluate, and write previews.
# Everything goes to demo_out/ (override with DEMO_OUT=...).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
OUT=${DEMO_OUT:-demo_out}
PG=.venv/bin/partgraph
rm -rf "$OUT"
step() { printf '\n== %s\n' "$*"; }

step "build-dataset: fixtures/partnet (30 shapes, 3 categories) -> $OUT/dataset"
$PG build-dataset fixtures/partnet --category all --out "$OUT/dataset" --splits bundled

step "detect-relations on one fixture chair"
$PG detect-relations fixtures/partnet/data_v0/910000 --json "$OUT/relations_910000.json" \
    > "$OUT/relations_910000.txt"
head -12 "$OUT/relations_910000.txt"

step "export: meshes and PNG previews of three dataset chairs"
$PG export "$OUT"/dataset/chair_hier/91000{0,1,2}.json --out "$OUT/previews"

step "train the box VAE briefly (feature size 64, 150 epochs on the fixture chairs)"
$PG train "$OUT/dataset" --category Chair --out "$OUT/run" --epochs 150 --batch-size 4 \
    --feature-size 64 --no-progress > "$OUT/train.log"
awk 'NR % 25 == 0 || /done/' "$OUT/train.log"

step "sample 8 shapes"
$PG sample "$OUT/run" -n 8 --out "$OUT/samples" --seed 0

step "reconstruct a training chair; interpolate between two"
first=$(sed -n 1p "$OUT/dataset/chair_hier/train.txt")
second=$(sed -n 2p "$OUT/dataset/chair_hier/train.txt")
$PG reconstruct "$OUT/run" "$OUT/dataset/chair_hier/$first.json" --out "$OUT/reconstruct"
$PG interpolate "$OUT/run" "$OUT/dataset/chair_hier/$first.json" \
    "$OUT/dataset/chair_hier/$second.json" --steps 6 --out "$OUT/interpolate"

step "eval on the training split, with 16 generated shapes"
$PG eval "$OUT/run" --split train --generate 16 --no-progress

step "done: previews in $OUT/previews, $OUT/samples/preview.png, $OUT/reconstruct, $OUT/interpolate"
