#!/usr/bin/env bash
# Evaluate a trained checkpoint on an eval folder as docs/RESULTS.md reports it: the PyTorch
# reference in float32, the Rust core in f32 and in int8 (o3n eval, the int8 blob calibrated
# on CALIB) with the six QuadOcc names, the vocabulary with an extra novel entry `box` scored
# against the extended ground truth (o3n run + regen.sh evaluate --pred), and the Rust int8
# blob against Rust f32 (o3n compare).
#
#   tests/reference/eval-trained.sh CHECKPOINT DATA CALIB OUT [all|rust|torch|int8]
#
# all: everything; rust: Rust f32 and int8 (no PyTorch pass); torch: PyTorch only;
# int8: Rust int8 only (and o3n compare).
#
# CHECKPOINT  a trained .safetensors (tests/reference/trained/o3n-tiny.safetensors)
# DATA        an eval folder (regen.sh dataset --split heldout --count 200 --layout eval ...)
# CALIB       a folder of >= 32 panoramas for int8 calibration (--split calib --layout panoramas)
# OUT         a work folder; the tables land in OUT/*.md and OUT/*.json
#
# Needs target/release/o3n (cargo build --release -p o3n-host) and the reference venv.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
o3n="$root/target/release/o3n"
ckpt=$(realpath "$1"); data=$(realpath "$2"); calib=$(realpath "$3"); out=$(realpath -m "$4")
what=${5:-all}
mkdir -p "$out"
six=vehicle,person,road,building,vegetation,terrain
if [ "$what" = all ] || [ "$what" = torch ]; then
  "$here/regen.sh" evaluate --checkpoint "$ckpt" --data "$data" --json "$out/eval-torch-f32.json" \
    > "$out/eval-torch-f32.md"
  "$here/regen.sh" evaluate --checkpoint "$ckpt" --data "$data" --names "$six,box" --extended \
    --method "O3N-tiny (PyTorch f32), vocabulary + box" --json "$out/box-torch-f32.json" > "$out/box-torch-f32.md"
  "$here/regen.sh" evaluate --checkpoint "$ckpt" --data "$data" --names "$six,box" --extended \
    --only-with box --method "O3N-tiny (PyTorch f32), vocabulary + box, frames with a box" \
    --json "$out/box-torch-f32-with.json" > "$out/box-torch-f32-with.md"
fi
[ "$what" = torch ] && { echo "tables in $out"; exit 0; }
case "$what" in int8) precisions=int8 ;; *) precisions="f32 int8" ;; esac
"$here/regen.sh" texts --names "$six" --out "$out/texts6"
"$here/regen.sh" texts --names "$six,box" --out "$out/texts7"

"$o3n" convert --checkpoint "$ckpt" --out "$out/model-f32.o3n"
# OCA's ranges are calibrated against the committed text embeddings (ten names), not the
# prototypes (docs/QUANTIZATION.md), as demo-bundle.sh does.
"$o3n" convert --checkpoint "$ckpt" --int8 --calib "$calib" \
  --calib-texts "$here/embeddings/minilm-512.npy" --out "$out/model-int8.o3n"
# The demo bundles this blob: say whether it is the one scored here.
if cmp -s "$out/model-int8.o3n" "$root/host/demo/o3n-tiny-int8.o3n"; then
  echo "model-int8.o3n is host/demo/o3n-tiny-int8.o3n (o3n demo's)" > "$out/int8-blob.txt"
else
  echo "model-int8.o3n differs from host/demo/o3n-tiny-int8.o3n" > "$out/int8-blob.txt"
fi

# Frames as one folder of panoramas named by frame, for `o3n run` (it names outputs by stem).
rm -rf "$out/images"; mkdir -p "$out/images"
for d in "$data"/*/; do
  n=$(basename "$d"); ln -s "$d/image.png" "$out/images/$n.png"
done

# Rust f32 and int8: o3n eval (six names); o3n run with the vocabulary + box, scored on
# labels_ext. An int8 model's vocabularies are int8 ones (o3n vocab compiles for the blob).
for m in $precisions; do
  "$o3n" vocab --model "$out/model-$m.o3n" --texts "$out/texts6/text.npy" --out "$out/vocab6-$m.o3v"
  "$o3n" vocab --model "$out/model-$m.o3n" --texts "$out/texts7/text.npy" --out "$out/vocab7-$m.o3v"
  "$o3n" eval --model "$out/model-$m.o3n" --vocab "$out/vocab6-$m.o3v" --data "$data" > "$out/eval-rust-$m.md"
  rm -rf "$out/pred7-$m"
  "$o3n" run --model "$out/model-$m.o3n" --vocab "$out/vocab7-$m.o3v" --image "$out/images" \
    --out "$out/pred7-$m" > "$out/run7-$m.log"
  "$here/regen.sh" evaluate --pred "$out/pred7-$m" --data "$data" --names "$six,box" --extended \
    --method "O3N-tiny (Rust $m), vocabulary + box" --json "$out/box-rust-$m.json" > "$out/box-rust-$m.md"
  "$here/regen.sh" evaluate --pred "$out/pred7-$m" --data "$data" --names "$six,box" --extended \
    --only-with box --method "O3N-tiny (Rust $m), vocabulary + box, frames with a box" \
    --json "$out/box-rust-$m-with.json" > "$out/box-rust-$m-with.md"
done
# Rust int8 against Rust f32 on the same panoramas: label agreement and SQNR per block.
"$o3n" compare --f32 "$out/model-f32.o3n" --int8 "$out/model-int8.o3n" --vocab "$out/texts6/text.npy" \
  --images "$out/images" > "$out/compare-int8.md"
echo "tables in $out"
