#!/usr/bin/env bash
# The bundle of `o3n demo` (host/demo/), rebuilt from the committed trained checkpoint and the
# reference's generator by seed:
#   - o3n-tiny-int8.o3n: `o3n convert --int8` of tests/reference/trained/o3n-tiny.safetensors,
#     calibrated on the 32 panoramas of the calib split (seeds 700000..700031; made here if
#     tests/reference/data/calib is missing) against the committed text embeddings of the ten
#     names in tests/reference/embeddings/ (--calib-texts);
#   - samples/<seed>-<lighting>/{image.png, labels.npy, frame.json}: the first 8 frames of the
#     held-out split (seeds 900000..900007, never trained on), o3n eval's layout;
#   - manifest.json: what each file is, its sha256, and these commands.
#
#   tests/reference/demo-bundle.sh            rebuild host/demo/ in place
#   tests/reference/demo-bundle.sh --check    rebuild into a temporary folder; exit 0 only if
#                                             every file equals the committed one
#
# Needs target/release/o3n (cargo build --release -p o3n-host) and the reference venv (the
# generator is numpy; no training, no PyTorch pass). About a minute.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
o3n="$root/target/release/o3n"
bundle="$root/host/demo"
ckpt="$here/trained/o3n-tiny.safetensors"
calib="$here/data/calib"
texts="$here/embeddings/minilm-512.npy"
count=8
check=false
[ "${1:-}" = --check ] && check=true

if [ "$(find "$calib" -maxdepth 1 -name '*.png' 2>/dev/null | wc -l)" -lt 32 ]; then
  "$here/regen.sh" dataset --split calib --count 32 --layout panoramas --out "$calib"
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
out="$tmp/demo"
mkdir -p "$out/samples"

"$o3n" convert --checkpoint "$ckpt" --int8 --calib "$calib" --calib-texts "$texts" \
  --out "$out/o3n-tiny-int8.o3n" >/dev/null
"$here/regen.sh" dataset --split heldout --count "$count" --layout eval --out "$tmp/frames" --jobs 1

samples=()
for d in "$tmp"/frames/heldout-*/; do
  # frame.json: {"classes_present": [...], "lighting": "day", "seed": 900000}
  name=$(sed -E 's/.*"lighting": "([a-z]+)".*"seed": ([0-9]+).*/\2-\1/' "$d/frame.json")
  mkdir -p "$out/samples/$name"
  cp "$d/image.png" "$d/labels.npy" "$d/frame.json" "$out/samples/$name/"
  samples+=("$name")
done

sha() { sha256sum "$1" | cut -d' ' -f1; }
{
  printf '{\n'
  printf ' "what": "the bundle of o3n demo: the trained O3N-tiny as int8 and 8 held-out synthetic frames with ground truth",\n'
  printf ' "checkpoint": {"file": "tests/reference/trained/o3n-tiny.safetensors", "sha256": "%s"},\n' "$(sha "$ckpt")"
  printf ' "int8_model": {"file": "o3n-tiny-int8.o3n", "bytes": %s, "sha256": "%s",\n' \
    "$(stat -c %s "$out/o3n-tiny-int8.o3n")" "$(sha "$out/o3n-tiny-int8.o3n")"
  printf '  "calibration": "32 panoramas of the calib split, seeds 700000..700031, against the texts of tests/reference/embeddings/minilm-512.npy (all ten names)"},\n'
  printf ' "vocabulary": {"names": ["vehicle", "person", "road", "building", "vegetation", "terrain"], "texts": "tests/reference/embeddings/minilm-512.npy (all-MiniLM-L6-v2, the rows of these names)"},\n'
  printf ' "samples": [\n'
  for i in "${!samples[@]}"; do
    s=${samples[$i]}
    sep=','; [ "$i" -eq $((${#samples[@]} - 1)) ] && sep=''
    printf '  {"name": "%s", "seed": %s, "image_sha256": "%s", "labels_sha256": "%s"}%s\n' \
      "$s" "${s%%-*}" "$(sha "$out/samples/$s/image.png")" "$(sha "$out/samples/$s/labels.npy")" "$sep"
  done
  printf ' ],\n'
  printf ' "commands": [\n'
  printf '  "tests/reference/regen.sh dataset --split calib --count 32 --layout panoramas --out tests/reference/data/calib",\n'
  printf '  "o3n convert --checkpoint tests/reference/trained/o3n-tiny.safetensors --int8 --calib tests/reference/data/calib --calib-texts tests/reference/embeddings/minilm-512.npy --out host/demo/o3n-tiny-int8.o3n",\n'
  printf '  "tests/reference/regen.sh dataset --split heldout --count 8 --layout eval --out FRAMES (then FRAMES/heldout-000i/{image.png, labels.npy, frame.json} -> samples/<seed>-<lighting>/)",\n'
  printf '  "tests/reference/demo-bundle.sh (all of the above; --check compares)"\n'
  printf ' ]\n'
  printf '}\n'
} > "$out/manifest.json"

if $check; then
  if diff -r "$out" "$bundle" >/dev/null; then
    echo "host/demo/ is what demo-bundle.sh makes"
  else
    diff -r "$out" "$bundle" || true
    echo "host/demo/ differs from what demo-bundle.sh makes" >&2
    exit 1
  fi
else
  rm -rf "$bundle/samples"
  mkdir -p "$bundle"
  cp -r "$out/." "$bundle/"
  echo "wrote $bundle: $(du -sh "$bundle" | cut -f1), samples ${samples[*]}"
fi
