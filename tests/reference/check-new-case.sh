#!/usr/bin/env bash
# Make a NEW reference case and check the Rust f32 core against it, end to end:
#   tests/reference/check-new-case.sh CKPT_SEED [IMAGE.png | --scene SCENE_SEED] [WORK_DIR]
# 1. regen.sh case: the PyTorch reference exports a checkpoint from CKPT_SEED and writes the
#    case folder for the image (default calibration, the six QuadOcc names);
# 2. o3n convert, o3n vocab, o3n trace: the Rust side from the same checkpoint and texts;
# 3. golden-diff: every block within 1e-4 of max |ref|, labels equal but for near ties.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
top=$(cd "$here/../.." && pwd)
seed=${1:?usage: check-new-case.sh CKPT_SEED [IMAGE.png | --scene SCENE_SEED] [WORK_DIR]}
shift
work=""
image=""
if [ "${1:-}" = "--scene" ]; then
  scene=${2:?--scene needs a seed}
  shift 2
else
  image=${1:-}
  [ $# -gt 0 ] && shift
fi
work=${1:-$(mktemp -d)}
mkdir -p "$work"
work=$(realpath "$work")
if [ -z "$image" ]; then
  image="$work/scene.png"
  "$here/regen.sh" scene --seed "${scene:-$((seed + 100))}" --out "$image"
fi
"$here/regen.sh" case --seed "$seed" --image "$image" --out "$work/ref"
cd "$top"
cargo build --release --quiet -p o3n-host -p o3n-tests --features o3n-tests/golden-diff --bin o3n --bin golden-diff
o3n=target/release/o3n
"$o3n" convert --checkpoint "$work/ref/checkpoint.safetensors" --out "$work/model.o3n"
"$o3n" vocab --model "$work/model.o3n" --texts "$work/ref/case/vocab/text.npy" --out "$work/vocab.o3v"
"$o3n" trace --model "$work/model.o3n" --vocab "$work/vocab.o3v" --image "$work/ref/case/image.png" --out "$work/trace"
target/release/golden-diff "$work/trace" "$work/ref/case"
