"""Learning curves from a run's curves.csv as a PNG, drawn with Pillow (no plotting library):
one panel of the losses (log scale) and one of the validation mIoU (all, base, novel, and the
geometry IoU), against the step."""
import csv
import math

from PIL import Image, ImageDraw

LOSSES = ("total", "ce", "sem_scal", "geo_scal", "fp", "vox_pix", "oca")
VALS = ("val_miou", "val_base", "val_novel", "val_geo")
COLOURS = [(0, 0, 0), (220, 50, 50), (50, 120, 220), (40, 160, 60), (200, 140, 20), (150, 60, 180),
           (20, 170, 170)]


def _panel(draw, box, series, xmax, ylog, title, ylabel_fmt):
    x0, y0, x1, y1 = box
    draw.rectangle(box, outline=(0, 0, 0))
    draw.text((x0 + 4, y0 - 14), title, fill=(0, 0, 0))
    vals = [v for _, pts in series for _, v in pts if v is not None and (v > 0 or not ylog)]
    if not vals:
        return
    lo, hi = min(vals), max(vals)
    if ylog:
        lo, hi = math.log10(lo), math.log10(hi)
    if hi - lo < 1e-9:
        hi = lo + 1
    pad = 0.05 * (hi - lo)
    lo, hi = lo - pad, hi + pad

    def xy(s, v):
        vv = math.log10(v) if ylog else v
        return (x0 + (x1 - x0) * s / max(xmax, 1), y1 - (y1 - y0) * (vv - lo) / (hi - lo))

    for k in range(5):
        yv = lo + (hi - lo) * k / 4
        y = y1 - (y1 - y0) * k / 4
        draw.line([(x0, y), (x0 + 4, y)], fill=(0, 0, 0))
        draw.text((x0 - 46, y - 6), ylabel_fmt(10 ** yv if ylog else yv), fill=(0, 0, 0))
    for k in range(5):
        x = x0 + (x1 - x0) * k / 4
        draw.text((x - 10, y1 + 4), f"{int(xmax * k / 4)}", fill=(0, 0, 0))
    for i, (name, pts) in enumerate(series):
        pts = [(s, v) for s, v in pts if v is not None and (v > 0 or not ylog)]
        col = COLOURS[i % len(COLOURS)]
        if len(pts) > 1:
            draw.line([xy(s, v) for s, v in pts], fill=col, width=2)
        for s, v in pts[-1:]:
            draw.ellipse([xy(s, v)[0] - 2, xy(s, v)[1] - 2, xy(s, v)[0] + 2, xy(s, v)[1] + 2], fill=col)
        draw.text((x1 + 8, y0 + 14 * i), name, fill=col)


def curves(csv_path, out):
    rows = list(csv.DictReader(open(csv_path)))
    steps = [int(r["step"]) for r in rows]
    xmax = max(steps) if steps else 1

    def col(k):
        return [(int(r["step"]), float(r[k]) if r.get(k) not in (None, "") else None) for r in rows]

    img = Image.new("RGB", (900, 620), (255, 255, 255))
    d = ImageDraw.Draw(img)
    _panel(d, (70, 30, 760, 290), [(k, col(k)) for k in LOSSES], xmax, True,
           "training losses (mean over 25 steps, log scale) vs step", lambda v: f"{v:.2g}")
    _panel(d, (70, 340, 760, 590), [(k, col(k)) for k in VALS], xmax, False,
           "validation IoU (%) on 8 val frames vs step", lambda v: f"{v:.0f}")
    img.save(out)
