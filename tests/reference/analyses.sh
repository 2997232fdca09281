#!/usr/bin/env bash
# The paper's analyses on a trained model, Rust int8 (issue #18, docs/RESULTS.md): the
# field-of-view table (o3n eval --fov 360 / 270 / 180 / 90 / 45), the per-sector table (o3n eval
# --sectors), and the inference-time ablations of the novel branch, each as mIoU / novel mIoU /
# box IoU:
#   - NMA-aligned text embeddings (o3n vocab, beta 0.1) against the raw ones (beta 0: T~ = T0,
#     SPEC section 8's closed form with no walk);
#   - cosine + OCA's p (SPEC section 7's merge) against the cosine alone (--novel-score cosine).
# mIoU and novel mIoU are o3n eval's with the six QuadOcc names; the box IoU is o3n run's with
# the six names and `box`, scored on the extended labels by regen.sh evaluate --pred, as
# eval-trained.sh scores it.
#
#   tests/reference/analyses.sh OUT DATA
#
# OUT   eval-trained.sh's work folder for the same DATA (it reads model-int8.o3n,
#       texts6/text.npy, texts7/text.npy and images/ there); the tables land in
#       OUT/analyses.md, every command's own output beside it (fov-*.md, sectors.md,
#       ablation-*.md, ablation-*-box.json)
# DATA  the eval folder (regen.sh dataset --split heldout --count 200 --layout eval ...)
#
# Needs target/release/o3n (cargo build --release -p o3n-host) and the reference venv.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
o3n="$root/target/release/o3n"
out=$(realpath "$1"); data=$(realpath "$2")
model="$out/model-int8.o3n"
for f in "$model" "$out/texts6/text.npy" "$out/texts7/text.npy" "$out/images"; do
  [ -e "$f" ] || { echo "analyses.sh: no $f (run eval-trained.sh on $data into $out first)" >&2; exit 1; }
done
six=vehicle,person,road,building,vegetation,terrain

# Field of view and sectors, with the NMA-aligned six-name vocabulary.
"$o3n" vocab --model "$model" --texts "$out/texts6/text.npy" --out "$out/ab-vocab6-nma.o3v" > /dev/null
for f in 360 270 180 90 45; do
  "$o3n" eval --model "$model" --vocab "$out/ab-vocab6-nma.o3v" --data "$data" --fov "$f" > "$out/fov-$f.md"
done
"$o3n" eval --model "$model" --vocab "$out/ab-vocab6-nma.o3v" --data "$data" --sectors > "$out/sectors.md"

# Ablations: text embeddings (nma: beta 0.1, raw: beta 0) x novel score.
for t in nma raw; do
  beta=0.1; [ "$t" = raw ] && beta=0
  "$o3n" vocab --model "$model" --texts "$out/texts6/text.npy" --beta "$beta" --out "$out/ab-vocab6-$t.o3v" > /dev/null
  "$o3n" vocab --model "$model" --texts "$out/texts7/text.npy" --beta "$beta" --out "$out/ab-vocab7-$t.o3v" > /dev/null
  for s in cosine-plus-p cosine; do
    tag="$t-$s"
    "$o3n" eval --model "$model" --vocab "$out/ab-vocab6-$t.o3v" --data "$data" --novel-score "$s" \
      > "$out/ablation-$tag.md"
    rm -rf "$out/ab-pred7-$tag"
    "$o3n" run --model "$model" --vocab "$out/ab-vocab7-$t.o3v" --image "$out/images" --novel-score "$s" \
      --out "$out/ab-pred7-$tag" > /dev/null
    "$here/regen.sh" evaluate --pred "$out/ab-pred7-$tag" --data "$data" --names "$six,box" --extended \
      --method "O3N-tiny (Rust int8), $t text embeddings, $s" --json "$out/ablation-$tag-box.json" > /dev/null
    rm -rf "$out/ab-pred7-$tag"
  done
done

python3 - "$out" > "$out/analyses.md" <<'PY'
import json, os, sys
out = sys.argv[1]

def table(md):
    """The paper's row and the geometry row of an `o3n eval` output."""
    text = open(os.path.join(out, md)).read().splitlines()
    row = next(l for l in text if l.startswith("| o3n-tiny"))
    c = [x.strip() for x in row.strip("|").split("|")]
    geo = next(l for l in text if l.startswith("| geometry (occupied)"))
    g = [x.strip() for x in geo.strip("|").split("|")]
    scored = next(l for l in text if "voxels scored" in l)
    voxels = scored.split(" voxels scored")[0].split()[-1]
    return dict(miou=c[2], vehicle=c[3], road=c[4], building=c[5], novel=c[6], person=c[7],
                vegetation=c[8], terrain=c[9], base=c[10], geo=g[2], voxels=voxels)

print("## Field of view (o3n eval --fov, Rust int8)\n")
print("| field of view (deg) | voxels scored | mIoU | novel mIoU | base mIoU | vehicle | road | building | person | vegetation | terrain | geometry IoU |")
print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
for f in (360, 270, 180, 90, 45):
    r = table(f"fov-{f}.md")
    print(f"| {f} | {r['voxels']} | {r['miou']} | {r['novel']} | {r['base']} | {r['vehicle']} | {r['road']} "
          f"| {r['building']} | {r['person']} | {r['vegetation']} | {r['terrain']} | {r['geo']} |")

print("\n## Per sector (o3n eval --sectors, Rust int8)\n")
text = open(os.path.join(out, "sectors.md")).read().splitlines()
start = next(i for i, l in enumerate(text) if l.startswith("| sector"))
for l in text[start:]:
    if not l.startswith("|"):
        break
    print(l)

print("\n## The novel branch's ablations (Rust int8)\n")
print("| text embeddings | novel score | mIoU | novel mIoU | vehicle | road | building | box IoU | box TP | box FP |")
print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
for t, tn in (("nma", "NMA-aligned (beta 0.1)"), ("raw", "raw (beta 0)")):
    for s, sn in (("cosine-plus-p", "cosine + p"), ("cosine", "cosine alone")):
        r = table(f"ablation-{t}-{s}.md")
        b = json.load(open(os.path.join(out, f"ablation-{t}-{s}-box.json")))
        box, cnt = b["per_class"]["box"], b["counts"]["box"]
        print(f"| {tn} | {sn} | {r['miou']} | {r['novel']} | {r['vehicle']} | {r['road']} | {r['building']} "
              f"| {box:.2f} | {cnt['tp']:,} | {cnt['fp']:,} |")
PY
echo "tables in $out/analyses.md"
