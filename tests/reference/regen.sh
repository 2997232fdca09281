#!/usr/bin/env bash
# Regenerate the golden fixtures of tests/golden/ with the PyTorch reference.
#
#   tests/reference/regen.sh                  regenerate every committed fixture in place
#   tests/reference/regen.sh --check          regenerate into a temporary folder and compare
#                                             with what is committed (exit 0 only if all agree)
#   tests/reference/regen.sh case --seed S --image I.png --out DIR [--fov DEG]
#                                             make a new case (its own checkpoint from seed S)
#   tests/reference/regen.sh stats            MACs, parameters and output bytes per block
#   tests/reference/regen.sh <any python -m o3n_ref subcommand ...>  (world, dataset, train,
#                                             evaluate, texts, curves, selfcheck: TRAINING.md)
#
# It creates its own virtual environment in tests/reference/.venv from the pinned
# requirements.txt (torch from the package index: about 5 GB, a few minutes the first time).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
golden=$(cd "$here/../golden" 2>/dev/null && pwd || echo "$here/../golden")
venv="$here/.venv"
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
fi
# A no-op when everything pinned is already there.
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$here/requirements.txt"
export OMP_NUM_THREADS=1 PYTHONHASHSEED=0
# Runs python -m o3n_ref from this folder; path options are taken relative to the caller's.
py() {
  local args=()
  while [ $# -gt 0 ]; do
    case "$1" in
      --image|--out|--expected|--actual|--golden|--checkpoint|--cache|--run|--data|--csv|--json|--pred|--oca) args+=("$1" "$(realpath -m "$2")"); shift 2 ;;
      *) args+=("$1"); shift ;;
    esac
  done
  (cd "$here" && "$venv/bin/python" -m o3n_ref "${args[@]}")
}

case "${1:-}" in
  "")
    py regen --out "$golden"
    ;;
  --check)
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' EXIT
    py regen --out "$tmp"
    py check --expected "$golden" --actual "$tmp"
    ;;
  stats|names)
    py "$1" --golden "$golden"
    ;;
  *)
    py "$@"
    ;;
esac
