#!/usr/bin/env python3
"""Seed corpora of the fuzz targets, from the blobs seed.sh built in work/ and the committed
fixtures (golden images, the malformed corpus). Writes corpus/<target>/ for the targets named
on the command line, or for all; nothing here is committed. (`python3 seed.py frame` needs no
work/: its seeds are the golden images as the camera sends them.)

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


def frame(rgb, w, h, version=1):
    """The bytes a camera sends for an RGB888 image (firmware-sim/src/frame.rs, docs/FIRMWARE.md):
    the 24-byte little-endian header (magic, version, format, width, height, payload length,
    payload CRC-32, header CRC-32), then the rows. Written here from the spec with zlib's CRC-32,
    apart from the Rust code under test."""
    assert len(rgb) == w * h * 3
    head = b"O3NF" + struct.pack("<HHHHII", version, 1, w, h, len(rgb),
                                 zlib.crc32(rgb) & 0xFFFFFFFF)
    return head + struct.pack("<I", zlib.crc32(head) & 0xFFFFFFFF) + rgb


def frame_seeds(images):
    """Recorded frames of the golden images, and a few the driver must refuse: a row byte
    flipped, a header bit flipped, cut inside a row, the header alone, a frame of another size,
    another protocol version."""
    out = [("frame-" + name, frame(rgb, 384, 96)) for name, rgb in images]
    good, rgb = out[0][1], images[0][1]
    bad = bytearray(good)
    bad[24 + 1000] ^= 0x10
    out.append(("corrupt-row", bytes(bad)))
    bad = bytearray(good)
    bad[9] ^= 0x01
    out.append(("corrupt-header", bytes(bad)))
    out.append(("cut-in-row-40", good[:24 + 40 * 1152 + 500]))
    out.append(("header-only", good[:24]))
    out.append(("size-4x2", frame(bytes(range(24)), 4, 2)))
    out.append(("version-2", frame(rgb, 384, 96, version=2)))
    return out


def write(target, name, data):
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def main(targets):
    def want(target):
        return not targets or target in targets

    limit = 64 * 1024
    for target, model, parser in [("weights_f32", "model-f32.o3n", "weights-f32"),
                                  ("weights_int8", "model-int8.o3n", "weights-int8")]:
        if not want(target):
            continue
        blob = (WORK / model).read_bytes()
        write(target, "full", blob)
        for k, p in prefixes(blob, limit):
            write(target, "prefix-%03d" % k, p)
        for name, data in malformed(parser):
            write(target, "malformed-" + name, data)
    if want("vocab"):
        for v in sorted(WORK.glob("vocab-*.o3v")):
            write("vocab", v.stem, v.read_bytes())
        for name, data in malformed("vocab"):
            write("vocab", "malformed-" + name, data)
    if want("calib"):
        for c in sorted(WORK.glob("calib*.o3c")):
            write("calib", c.stem, c.read_bytes())
    paths = [(p.parent.name, p) for p in sorted((TESTS / "golden/cases").glob("*/image.png"))]
    paths += [(p.stem, p) for p in sorted((TESTS / "golden/calib-scenes").glob("*.png"))[:5]]
    images = []
    if any(want(t) for t in ("infer_int8", "infer_f32", "frame")):
        images = [(name, png_rgb(p)) for name, p in paths]
    for name, rgb in images:
        assert len(rgb) == 96 * 384 * 3, name
        for target in ("infer_int8", "infer_f32"):
            if want(target):
                write(target, name, rgb)
    if want("frame"):
        for name, data in frame_seeds(images):
            write("frame", name, data)
    for d in sorted(CORPUS.iterdir()):
        if not want(d.name):
            continue
        files = list(d.iterdir())
        print("corpus/%s: %d seeds, %d bytes" % (d.name, len(files),
                                                sum(f.stat().st_size for f in files)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
