#!/usr/bin/env python3
"""Seed corpora of the fuzz targets, from the blobs seed.sh built in work/ and the committed
fixtures (golden images, the malformed corpus). Writes corpus/<target>/; nothing here is
committed.

Besides whole blobs, the parser targets get *prefix* blobs: the first k tensors of the real
model in a valid container (count k, checksum recomputed), small enough that the fuzzer runs
fast on them while every container check and the first layers of the tensor walk stay
reachable.
"""

import struct
import sys
import zlib
from pathlib import Path

FUZZ = Path(__file__).resolve().parent
TESTS = FUZZ.parent
WORK = FUZZ / "work"
CORPUS = FUZZ / "corpus"


def align16(x):
    return (x + 15) // 16 * 16


def table(b):
    count = struct.unpack_from("<I", b, 16)[0]
    out = []
    for i in range(count):
        e = 32 + 64 * i
        off, ln = struct.unpack_from("<II", b, e + 56)
        out.append((bytes(b[e:e + 56]), bytes(b[off:off + ln])))
    return out


def container(header, entries):
    """A valid blob of `entries` (raw 56-byte entry heads and data) with `header`'s first 16
    bytes (magic, version, precision, preset, shape hash)."""
    data_offset = align16(32 + 64 * len(entries))
    offs, at = [], data_offset
    for _, d in entries:
        offs.append(at)
        at = align16(at + len(d))
    b = bytearray(at)
    b[:16] = header[:16]
    struct.pack_into("<III", b, 16, len(entries), data_offset, at)
    for i, ((head, d), off) in enumerate(zip(entries, offs)):
        e = 32 + 64 * i
        b[e:e + 56] = head
        struct.pack_into("<II", b, e + 56, off, len(d))
        b[off:off + len(d)] = d
    body = bytes(b[:28]) + bytes(b[32:])
    struct.pack_into("<I", b, 28, zlib.crc32(body) & 0xFFFFFFFF)
    return bytes(b)


def prefixes(blob, limit):
    """Prefix blobs of 1, 2, 4, ... tensors, each at most `limit` bytes."""
    t = table(blob)
    out, k = [], 1
    while k <= len(t):
        p = container(blob, t[:k])
        if len(p) > limit:
            break
        out.append((k, p))
        k *= 2
    return out


def png_rgb(path):
    """The pixels of an 8-bit RGB, non-interlaced PNG (the fixtures), row-major H x W x 3."""
    b = path.read_bytes()
    assert b[:8] == b"\x89PNG\r\n\x1a\n", path
    at, idat, w, h = 8, b"", 0, 0
    while at < len(b):
        n, kind = struct.unpack_from(">I4s", b, at)
        chunk = b[at + 8:at + 8 + n]
        if kind == b"IHDR":
            w, h, depth, color, _, _, interlace = struct.unpack(">IIBBBBB", chunk)
            assert (depth, color, interlace) == (8, 2, 0), path
        elif kind == b"IDAT":
            idat += chunk
        at += 12 + n
    raw, stride, bpp = zlib.decompress(idat), 3 * w, 3
    out, prev = bytearray(), bytearray(stride)
    for r in range(h):
        f = raw[r * (stride + 1)]
        line = bytearray(raw[r * (stride + 1) + 1:(r + 1) * (stride + 1)])
        for i in range(stride):
            a = line[i - bpp] if i >= bpp else 0
            c = prev[i - bpp] if i >= bpp else 0
            up = prev[i]
            if f == 1:
                line[i] = (line[i] + a) & 255
            elif f == 2:
                line[i] = (line[i] + up) & 255
            elif f == 3:
                line[i] = (line[i] + (a + up) // 2) & 255
            elif f == 4:
                p = a + up - c
                pa, pb, pc = abs(p - a), abs(p - up), abs(p - c)
                pred = a if pa <= pb and pa <= pc else (up if pb <= pc else c)
                line[i] = (line[i] + pred) & 255
        out += line
        prev = line
    return bytes(out)


def malformed(parser):
    """The committed malformed files given to `parser`."""
    d = TESTS / "malformed"
    for line in (d / "MANIFEST.tsv").read_text().splitlines():
        f = line.split("\t")
        if len(f) == 6 and f[1] == "file" and f[3] == parser:
            yield f[0], (d / "cases" / (f[0] + ".bin")).read_bytes()


def write(target, name, data):
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def main():
    limit = 64 * 1024
    for target, model, parser in [("weights_f32", "model-f32.o3n", "weights-f32"),
                                  ("weights_int8", "model-int8.o3n", "weights-int8")]:
        blob = (WORK / model).read_bytes()
        write(target, "full", blob)
        for k, p in prefixes(blob, limit):
            write(target, "prefix-%03d" % k, p)
        for name, data in malformed(parser):
            write(target, "malformed-" + name, data)
    for v in sorted(WORK.glob("vocab-*.o3v")):
        write("vocab", v.stem, v.read_bytes())
    for name, data in malformed("vocab"):
        write("vocab", "malformed-" + name, data)
    for c in sorted(WORK.glob("calib*.o3c")):
        write("calib", c.stem, c.read_bytes())
    images = [(p.parent.name, p) for p in sorted((TESTS / "golden/cases").glob("*/image.png"))]
    images += [(p.stem, p) for p in sorted((TESTS / "golden/calib-scenes").glob("*.png"))[:5]]
    for name, p in images:
        rgb = png_rgb(p)
        assert len(rgb) == 96 * 384 * 3, p
        for target in ("infer_int8", "infer_f32"):
            write(target, name, rgb)
    for d in sorted(CORPUS.iterdir()):
        files = list(d.iterdir())
        print("corpus/%s: %d seeds, %d bytes" % (d.name, len(files),
                                                sum(f.stat().st_size for f in files)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
