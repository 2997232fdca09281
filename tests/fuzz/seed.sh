#!/usr/bin/env bash
# Build the blobs the fuzz targets need (work/: the models, vocabularies and calibrations of
# the golden cases, made by the release `o3n` of the main workspace) and the seed corpora
# (corpus/<target>/, by seed.py). Nothing it writes is committed. About a minute (the int8
# conversion calibrates on the 32 committed scenes).
set -euo pipefail
cd "$(dirname "$0")"
root=../..
golden=$root/tests/golden
cargo build --release --locked -p o3n-host --manifest-path "$root/Cargo.toml"
o3n=${CARGO_TARGET_DIR:-$root/target}/release/o3n
mkdir -p work
"$o3n" convert --checkpoint "$golden/checkpoints/seed-7.safetensors" --out work/model-f32.o3n
"$o3n" convert --int8 --calib "$golden/calib-scenes" \
    --checkpoint "$golden/checkpoints/seed-7.safetensors" --out work/model-int8.o3n
for case in "$golden"/cases/*/; do
    name=$(basename "$case")
    for p in f32 int8; do
        "$o3n" vocab --model "work/model-$p.o3n" --texts "$case/vocab/text.npy" \
            --names "$case/vocab/names.txt" --out "work/vocab-$p-$name.o3v" >/dev/null
    done
done
# The inference targets use case a-default's vocabulary and the default calibration.
cp work/vocab-f32-a-default.o3v work/vocab-f32.o3v
cp work/vocab-int8-a-default.o3v work/vocab-int8.o3v
"$o3n" calib --out work/calib.o3c
"$o3n" calib --band -55,35 --fov 220 --rotation 15,4,-3 --translation 0.2,-0.1,0 \
    --out work/calib-b-rotated-fov.o3c
"$o3n" calib --z-min -2.4 --out work/calib-c-human360-box.o3c
rm -rf corpus
python3 seed.py
