#!/usr/bin/env python3
"""Write the malformed-input corpus: tests/malformed/cases/*.bin and tests/malformed/MANIFEST.tsv.

    python3 tests/malformed/gen.py           # (re)write the corpus
    python3 tests/malformed/gen.py --check   # fail if the committed corpus differs

Independent of the Rust code on purpose: the container is written here from docs/FORMAT.md
(struct packing, zlib's CRC-32, the preset's FNV-1a shape hash recomputed), never by
o3n_host::blob::BlobWriter nor checked by o3n_core's parser. Two kinds of case:

- file: a whole small blob, built here and mutated, stored as cases/<case>.bin. Weight-blob
  cases use a prefix of the real model's tensor table (the first tensors' names and shapes,
  docs/TENSORS.md) so every container check is reached; the parser then stops at the first
  missing tensor (MissingTensor), which the control cases show.
- recipe: a mutation applied at test time to a freshly built valid blob (the full f32 or
  int8 model, the default calibration), too large to commit. The ops are interpreted by
  tests/malformed/recipe.rs; the grammar is in tests/malformed/README.md.

Every case names the parser it is fed to and the exact o3n_core::Error variant it must give
(or Ok for a control).
"""

import struct
import sys
import zlib
from pathlib import Path

HERE = Path(__file__).resolve().parent

# ---- the container (docs/FORMAT.md) ---------------------------------------------------------

F32, I8, I32, U8, U16, I16 = 0, 1, 2, 3, 4, 5
SIZE = {F32: 4, I8: 1, I32: 4, U8: 1, U16: 2, I16: 2}
PACK = {F32: "f", I8: "b", I32: "i", U8: "B", U16: "H", I16: "h"}

# The preset's shape fields, in the order of Preset::shape_hash (core/src/preset.rs).
TINY_FIELDS = [96, 384, 16, 24, 32, 48, 16, 64, 64, 8, 16, 32, 90, 16, 45, 8, 16, 32, 2, 4,
               8, 32, 512, 5, 16, 2]
TINY_ID, PAPER_ID = 1, 2


def fnv1a(fields):
    h = 0x811C9DC5
    for f in fields:
        for b in struct.pack("<I", f):
            h = ((h ^ b) * 0x01000193) & 0xFFFFFFFF
    return h


TINY_HASH = fnv1a(TINY_FIELDS)
HEADER, ENTRY = 32, 64
Q_COUNT = 250  # o3n_core::qtensor::COUNT


def align16(x):
    return (x + 15) // 16 * 16


class Tensor:
    def __init__(self, name, dtype, dims, values=None, raw=None):
        self.name = name.encode() if isinstance(name, str) else name
        self.dtype, self.dims = dtype, list(dims)
        n = 1
        for d in self.dims:
            n *= d
        if raw is None:
            values = values if values is not None else [0] * n
            raw = struct.pack("<%d%s" % (n, PACK[dtype]), *values)
        self.raw = raw


def pattern(n, scale=0.01):
    """Deterministic small finite floats."""
    return [((i * 7) % 13 - 6) * scale for i in range(n)]


def blob(tensors, magic=b"O3NW", version=1, precision=0, preset=TINY_ID, shape_hash=TINY_HASH):
    """A valid blob: header, table, each tensor at a 16-aligned offset, checksum."""
    data_offset = align16(HEADER + ENTRY * len(tensors))
    offsets, at = [], data_offset
    for t in tensors:
        offsets.append(at)
        at = align16(at + len(t.raw))
    b = bytearray(at)
    struct.pack_into("<4sHHIIIII", b, 0, magic, version, precision, preset, shape_hash,
                     len(tensors), data_offset, at)
    for i, (t, off) in enumerate(zip(tensors, offsets)):
        e = HEADER + ENTRY * i
        b[e:e + len(t.name)] = t.name
        b[e + 32], b[e + 33] = t.dtype, len(t.dims)
        for k, d in enumerate(t.dims):
            struct.pack_into("<I", b, e + 36 + 4 * k, d)
        struct.pack_into("<II", b, e + 56, off, len(t.raw))
        b[off:off + len(t.raw)] = t.raw
    return fix_crc(b)


def fix_crc(b):
    total = struct.unpack_from("<I", b, 24)[0]
    body = bytes(b[:28]) + bytes(b[32:total])
    struct.pack_into("<I", b, 28, zlib.crc32(body) & 0xFFFFFFFF)
    return b


# Header fields: name -> (offset, struct format).
H = {"magic": (0, "4s"), "version": (4, "H"), "precision": (6, "H"), "preset": (8, "I"),
     "shape_hash": (12, "I"), "count": (16, "I"), "data_offset": (20, "I"), "total": (24, "I"),
     "checksum": (28, "I")}


def hdr(b, field, value, crc=True):
    off, fmt = H[field]
    struct.pack_into("<" + fmt, b, off, value)
    return fix_crc(b) if crc else b


def entry_at(i):
    return HEADER + ENTRY * i


def ent_u32(b, i, field_off, value, crc=True):
    struct.pack_into("<I", b, entry_at(i) + field_off, value)
    return fix_crc(b) if crc else b


def ent_offset(b, i):
    return struct.unpack_from("<I", b, entry_at(i) + 56)[0]


def set_name(b, i, raw):
    e = entry_at(i)
    b[e:e + 32] = raw.ljust(32, b"\0")[:32]
    return fix_crc(b)


def f32_bits(bits):
    return struct.unpack("<f", struct.pack("<I", bits))[0]


NAN, INF = float("nan"), float("inf")

# ---- the synthetic blobs ---------------------------------------------------------------------


def weights_prefix(precision=0):
    """The first two tensors of the f32 model (docs/TENSORS.md)."""
    return blob([Tensor("enc.0.0.weight", F32, [16, 3, 3, 3], pattern(432)),
                 Tensor("enc.0.0.bias", F32, [16], pattern(16))], precision=precision)


def q_tables(scale=None, zero=None, inv=None, precision=1, scale_dims=(Q_COUNT,),
             zero_dtype=I32):
    """The first three tensors of the int8 model: one (scale, zero, 1/scale) per activation."""
    scale = scale or [0.05] * Q_COUNT
    zero = zero or [0] * Q_COUNT
    inv = inv or [20.0] * Q_COUNT
    zero_t = Tensor("q.zero", zero_dtype, [Q_COUNT],
                    [float(z) for z in zero] if zero_dtype == F32 else zero)
    return blob([Tensor("q.scale", F32, scale_dims, scale[:scale_dims[0]]), zero_t,
                 Tensor("q.inv", F32, [Q_COUNT], inv)], precision=precision)


def vocab(names=(b"person", b"box"), roles=None, precision=0, m_width=32, gram=(32, 32),
          guidance_rows=None, nan=None, drop=(), extra=False, names_width=32,
          names_dtype=U8, bias_len=None, order=None, raw_names=None):
    nc = len(names)
    roles = roles if roles is not None else [1 if n == b"person" else 0 for n in names]
    field = raw_names if raw_names is not None else b"".join(n.ljust(32, b"\0") for n in names)
    vals = {"m": pattern(nc * m_width), "t_b": pattern(nc), "t_norm": [1.0] * nc,
            "gram": pattern(gram[0] * gram[1]), "g": pattern(32), "b_sq": [1.0],
            "guidance": [0.5] * ((guidance_rows or nc) * 8)}
    if nan:
        key, idx, v = nan
        vals[key][idx] = v
    ts = [Tensor("names", names_dtype, [nc, names_width], raw=field[:nc * names_width]),
          Tensor("roles", U8, [nc], roles),
          Tensor("model_checksum", I32, [1], [0]),
          Tensor("m", F32, [nc, m_width], vals["m"]),
          Tensor("t_b", F32, [nc], vals["t_b"]),
          Tensor("t_norm", F32, [nc], vals["t_norm"]),
          Tensor("gram", F32, list(gram), vals["gram"]),
          Tensor("g", F32, [32], vals["g"]),
          Tensor("b_sq", F32, [1], vals["b_sq"]),
          Tensor("guidance", F32, [guidance_rows or nc, 8], vals["guidance"])]
    if precision == 1:
        n = bias_len if bias_len is not None else nc * 8
        ts += [Tensor("q_bias", I32, [n], [3] * n), Tensor("k_bias", I32, [n], [-3] * n)]
    if extra:
        ts.append(Tensor("extra", F32, [4], [0.0] * 4))
    ts = [t for t in ts if t.name.decode() not in drop]
    if order:
        ts = [ts[i] for i in order]
    return blob(ts, magic=b"O3NV", precision=precision)


# ---- the cases -------------------------------------------------------------------------------

CASES = []  # (case, base, ops, parser, expect, why, bytes or None)


def file_case(name, parser, expect, why, data):
    CASES.append((name, "file", "-", parser, expect, why, bytes(data)))


def recipe(name, base, ops, parser, expect, why):
    CASES.append((name, base, ops, parser, expect, why, None))


def weights_cases():
    w = weights_prefix
    total = len(w())
    file_case("w-prefix-valid", "weights-f32", "MissingTensor",
              "control: a valid container of the model's first two tensors, the third missing", w())
    # Truncation inside or at the end of every header field, then in the table and the data.
    for cut, where in [(0, "empty input"), (2, "inside magic"), (4, "before version"),
                       (5, "inside version"), (6, "before precision"), (8, "before preset"),
                       (10, "inside preset"), (12, "before shape hash"),
                       (16, "before tensor count"), (20, "before data offset"),
                       (24, "before total length"), (28, "before checksum"),
                       (31, "inside checksum"), (32, "header only, no table"),
                       (HEADER + 40, "inside the first table entry"),
                       (HEADER + ENTRY * 2, "table complete, no data"),
                       (ent_offset(w(), 0) + 100, "inside the first tensor's data"),
                       (total - 1, "one byte short")]:
        file_case("w-cut-%d" % cut, "weights-f32", "Truncated",
                  "truncated at byte %d: %s" % (cut, where), w()[:cut])
    file_case("w-magic-vocab", "weights-f32", "BadMagic", "a vocabulary's magic O3NV",
              hdr(w(), "magic", b"O3NV"))
    file_case("w-magic-lowercase", "weights-f32", "BadMagic", "magic o3nw",
              hdr(w(), "magic", b"o3nw"))
    file_case("w-magic-erased", "weights-f32", "BadMagic",
              "an erased flash header (0xFF everywhere)", b"\xff" * total)
    file_case("w-magic-zeroed", "weights-f32", "BadMagic", "a zeroed partition",
              b"\x00" * total)
    file_case("w-version-0", "weights-f32", "UnsupportedVersion", "format version 0",
              hdr(w(), "version", 0))
    file_case("w-version-2", "weights-f32", "UnsupportedVersion", "format version 2",
              hdr(w(), "version", 2))
    file_case("w-total-16", "weights-f32", "Truncated", "total length 16, below the header",
              hdr(w(), "total", 16, crc=False))
    file_case("w-total-past-end", "weights-f32", "Truncated",
              "total length 16 bytes past the bytes given",
              hdr(w(), "total", total + 16, crc=False))
    file_case("w-total-huge", "weights-f32", "Truncated", "total length 0xFFFFFFFF",
              hdr(w(), "total", 0xFFFFFFFF, crc=False))
    b = w()
    b[28] ^= 0x01
    file_case("w-checksum-flipped", "weights-f32", "BadChecksum", "stored CRC with bit 0 flipped",
              b)
    b = w()
    b[ent_offset(b, 0) + 5] ^= 0x10
    file_case("w-data-bit-flipped", "weights-f32", "BadChecksum",
              "one bit of the first tensor flipped, CRC not updated", b)
    file_case("w-checksum-zero", "weights-f32", "BadChecksum", "CRC field zero",
              hdr(w(), "checksum", 0, crc=False))
    b = w()
    b[total - 1] ^= 0xFF
    file_case("w-padding-flipped", "weights-f32", "BadChecksum",
              "the last padding byte changed: the CRC covers padding too", b)
    file_case("w-preset-paper", "weights-f32", "WrongPreset", "preset id 2 (paper)",
              hdr(w(), "preset", PAPER_ID))
    file_case("w-preset-0", "weights-f32", "WrongPreset", "preset id 0",
              hdr(w(), "preset", 0))
    file_case("w-shape-hash", "weights-f32", "ShapeHashMismatch", "shape hash with bit 0 flipped",
              hdr(w(), "shape_hash", TINY_HASH ^ 1))
    file_case("w-shape-hash-paper", "weights-f32", "ShapeHashMismatch",
              "tiny's id with the paper preset's shape hash",
              hdr(w(), "shape_hash", fnv1a([96, 384, 0, 0, 0, 0, 64, 64, 64, 8, 64, 32, 90, 16,
                                            45, 8, 64, 128, 2, 4, 128, 32, 512, 5, 16, 1])))
    file_case("w-precision-2", "weights-f32", "WrongPrecision", "precision code 2 (unknown)",
              hdr(w(), "precision", 2))
    file_case("w-precision-int8", "weights-f32", "WrongPrecision",
              "an f32 blob labelled int8, given to the f32 parser", hdr(w(), "precision", 1))
    file_case("w-count-huge", "weights-f32", "TensorOutOfBounds",
              "tensor count 0xFFFFFFFF: the table would end far past the data offset",
              hdr(w(), "count", 0xFFFFFFFF))
    file_case("w-count-0", "weights-f32", "MissingTensor", "a valid container with no tensors",
              blob([]))
    file_case("w-data-offset-in-table", "weights-f32", "TensorOutOfBounds",
              "data offset 64, inside the tensor table", hdr(w(), "data_offset", 64))
    file_case("w-data-offset-past-end", "weights-f32", "TensorOutOfBounds",
              "data offset past the total length", hdr(w(), "data_offset", align16(total + 1)))
    file_case("w-data-offset-misaligned", "weights-f32", "Misaligned",
              "data offset 8 bytes past a 16-byte boundary",
              hdr(w(), "data_offset", ent_offset(w(), 0) + 8))
    b = w()
    file_case("w-offset-past-end", "weights-f32", "TensorOutOfBounds",
              "second tensor's offset past the end of the blob",
              ent_u32(b, 1, 56, align16(total + 16)))
    file_case("w-offset-wraps", "weights-f32", "TensorOutOfBounds",
              "first tensor's offset 0xFFFFFFF0: offset + length wraps a u32",
              ent_u32(w(), 0, 56, 0xFFFFFFF0))
    file_case("w-offset-in-header", "weights-f32", "TensorOutOfBounds",
              "first tensor's offset 16, inside the header and table", ent_u32(w(), 0, 56, 16))
    b = w()
    file_case("w-overlap", "weights-f32", "TensorOutOfBounds",
              "second tensor's offset inside the first tensor's data",
              ent_u32(b, 1, 56, ent_offset(b, 0) + 16))
    b = w()
    file_case("w-overlap-same", "weights-f32", "TensorOutOfBounds",
              "both tensors at the same offset", ent_u32(b, 1, 56, ent_offset(b, 0)))
    b = w()
    o0 = ent_offset(b, 0)
    ent_u32(b, 0, 56, o0 + 64, crc=False)
    file_case("w-out-of-order", "weights-f32", "TensorOutOfBounds",
              "the second tensor's data placed before the first's, both in bounds",
              ent_u32(b, 1, 56, o0))
    file_case("w-offset-misaligned", "weights-f32", "Misaligned",
              "first tensor's offset 4 bytes past a 16-byte boundary",
              ent_u32(w(), 0, 56, ent_offset(w(), 0) + 4))
    b = w()
    for k in range(4):
        ent_u32(b, 0, 36 + 4 * k, 0xFFFFFFFF, crc=False)
    file_case("w-dims-overflow", "weights-f32", "BadTensorEntry",
              "dims 4 x 0xFFFFFFFF: their product overflows usize", fix_crc(b))
    b = w()
    struct.pack_into("<BB", b, entry_at(0) + 32, F32, 3)
    for k, d in enumerate([1 << 20, 1 << 20, 1 << 22, 0, 0]):
        ent_u32(b, 0, 36 + 4 * k, d, crc=False)
    file_case("w-dims-bytes-overflow", "weights-f32", "BadTensorEntry",
              "dims 2^20 x 2^20 x 2^22: 2^62 elements, whose byte count overflows", fix_crc(b))
    file_case("w-length-mismatch", "weights-f32", "BadTensorEntry",
              "first tensor's length 4 bytes short of 432 x 4", ent_u32(w(), 0, 60, 1724))
    b = w()
    b[entry_at(0) + 32] = 6
    file_case("w-dtype-6", "weights-f32", "BadTensorEntry", "dtype code 6 (unknown)", fix_crc(b))
    b = w()
    b[entry_at(0) + 33] = 6
    file_case("w-rank-6", "weights-f32", "BadTensorEntry", "rank 6 (at most 5)", fix_crc(b))
    b = w()
    b[entry_at(0) + 34] = 1
    file_case("w-reserved", "weights-f32", "BadTensorEntry", "reserved entry bytes not zero",
              fix_crc(b))
    file_case("w-dim-past-rank", "weights-f32", "BadTensorEntry",
              "a nonzero dimension past the rank", ent_u32(w(), 0, 36 + 16, 1))
    file_case("w-name-not-utf8", "weights-f32", "BadTensorEntry", "tensor name bytes ff fe",
              set_name(w(), 0, b"\xff\xfe.0.0.weight"))
    file_case("w-name-no-nul", "weights-f32", "BadTensorEntry",
              "tensor name of 32 bytes, no NUL", set_name(w(), 0, b"e" * 32))
    file_case("w-name-empty", "weights-f32", "BadTensorEntry", "empty tensor name",
              set_name(w(), 0, b""))
    file_case("w-name-junk-after-nul", "weights-f32", "BadTensorEntry",
              "bytes after the name's NUL", set_name(w(), 0, b"enc.0.0.weight\0x"))
    file_case("w-renamed", "weights-f32", "MissingTensor",
              "first tensor named enc.9.9.weight", set_name(w(), 0, b"enc.9.9.weight"))
    b = blob([Tensor("enc.0.0.weight", F32, [16, 27], pattern(432)),
              Tensor("enc.0.0.bias", F32, [16], pattern(16))])
    file_case("w-wrong-shape", "weights-f32", "WrongShape",
              "first tensor 16 x 27 instead of 16 x 3 x 3 x 3", b)
    b = blob([Tensor("enc.0.0.weight", I32, [16, 3, 3, 3], [0] * 432),
              Tensor("enc.0.0.bias", F32, [16], pattern(16))])
    file_case("w-wrong-dtype", "weights-f32", "WrongDtype", "first tensor i32 instead of f32", b)
    for tag, v in [("nan", NAN), ("inf", INF), ("neg-inf", -INF),
                   ("snan", f32_bits(0x7F800001))]:
        vals = pattern(432)
        vals[100] = v
        b = blob([Tensor("enc.0.0.weight", F32, [16, 3, 3, 3], vals),
                  Tensor("enc.0.0.bias", F32, [16], pattern(16))])
        file_case("w-weight-%s" % tag, "weights-f32", "NonFiniteWeight",
                  "a %s in the first tensor" % tag, b)
    file_case("w-to-vocab-parser", "vocab", "BadMagic",
              "a weights blob given to the vocabulary parser", w())


def int8_cases():
    file_case("q-prefix-valid", "weights-int8", "MissingTensor",
              "control: valid quantisation tables, the input LUT missing", q_tables())
    file_case("q-precision-f32", "weights-int8", "WrongPrecision",
              "the quantisation tables in an f32 blob, given to the int8 parser",
              q_tables(precision=0))
    scale = [0.05] * Q_COUNT
    for tag, v in [("zero", 0.0), ("neg-zero", -0.0), ("negative", -0.05), ("nan", NAN),
                   ("inf", INF)]:
        s = list(scale)
        s[17] = v
        file_case("q-scale-%s" % tag, "weights-int8", "BadQuantParam",
                  "activation scale %d is %s" % (17, tag), q_tables(scale=s))
    for tag, v in [("zero", 0.0), ("inf", INF), ("nan", NAN)]:
        inv = [20.0] * Q_COUNT
        inv[3] = v
        file_case("q-inv-%s" % tag, "weights-int8", "BadQuantParam",
                  "1 / scale of activation 3 is %s" % tag, q_tables(inv=inv))
    for v in [128, -129]:
        z = [0] * Q_COUNT
        z[200] = v
        file_case("q-zero-point-%d" % v, "weights-int8", "BadQuantParam",
                  "zero point %d outside int8" % v, q_tables(zero=z))
    file_case("q-scale-short", "weights-int8", "WrongShape",
              "q.scale with %d entries instead of %d" % (Q_COUNT - 1, Q_COUNT),
              q_tables(scale_dims=(Q_COUNT - 1,)))
    file_case("q-zero-f32", "weights-int8", "WrongDtype", "q.zero stored as f32",
              q_tables(zero_dtype=F32))


def vocab_cases():
    v = vocab
    file_case("v-valid", "vocab", "Ok", "control: two entries (person, box)", v())
    file_case("v-valid-int8", "vocab", "Ok", "control: int8 vocabulary with q and k biases",
              v(precision=1))
    names16 = [b"person", b"vegetation", b"terrain"] + [b"novel%d" % i for i in range(13)]
    file_case("v-valid-16", "vocab", "Ok", "control: 16 entries, the most", v(names=names16))
    file_case("v-17-entries", "vocab", "VocabTooLarge", "17 entries",
              v(names=[b"c%d" % i for i in range(17)]))
    file_case("v-0-entries", "vocab", "VocabTooLarge", "0 entries",
              v(names=[], roles=[]))
    for tag, raw in [("not-utf8", b"\xff\xfe"), ("overlong-utf8", b"\xc0\xaf"),
                     ("lone-surrogate", b"\xed\xa0\x80"), ("cut-utf8", b"caf\xc3")]:
        file_case("v-name-%s" % tag, "vocab", "BadVocabEntry",
                  "entry name bytes %s: not UTF-8" % raw.hex(" "), v(names=[b"person", raw]))
    file_case("v-name-too-long", "vocab", "BadVocabEntry",
              "entry name of 32 bytes, no NUL (at most 31)",
              v(names=[b"person", b"b"], raw_names=b"person".ljust(32, b"\0") + b"x" * 32))
    file_case("v-name-empty", "vocab", "BadVocabEntry", "empty entry name",
              v(names=[b"person", b""]))
    file_case("v-name-junk-after-nul", "vocab", "BadVocabEntry",
              "bytes after an entry name's NUL", v(names=[b"person", b"box\0junk"]))
    for tag, roles in [("4", [1, 4]), ("255", [255, 0]), ("duplicate", [2, 2])]:
        file_case("v-role-%s" % tag, "vocab", "BadVocabEntry",
                  "roles %s" % roles, v(roles=roles))
    file_case("v-m-width-31", "vocab", "VocabDimension", "m is Nc x 31, the model's is 32",
              v(m_width=31))
    file_case("v-gram-32x31", "vocab", "VocabDimension", "gram is 32 x 31", v(gram=(32, 31)))
    file_case("v-guidance-rows", "vocab", "VocabDimension",
              "guidance has 3 rows for 2 entries", v(guidance_rows=3))
    file_case("v-int8-bias-short", "vocab", "VocabDimension",
              "int8 q and k biases of 15 values for 2 x 8", v(precision=1, bias_len=15))
    for key, idx, val, tag in [("m", 3, NAN, "nan-m"), ("guidance", 9, INF, "inf-guidance"),
                               ("b_sq", 0, -INF, "neg-inf-b_sq"), ("t_norm", 1, NAN, "nan-t_norm")]:
        file_case("v-%s" % tag, "vocab", "NonFiniteWeight", "%s[%d] = %s" % (key, idx, val),
                  v(nan=(key, idx, val)))
    file_case("v-names-width-16", "vocab", "BadVocabEntry", "names field Nc x 16",
              v(names_width=16))
    file_case("v-names-i8", "vocab", "WrongDtype", "names stored as i8",
              v(names_dtype=I8))
    file_case("v-reordered", "vocab", "MissingTensor", "roles stored before names",
              v(order=[1, 0, 2, 3, 4, 5, 6, 7, 8, 9]))
    file_case("v-missing-guidance", "vocab", "MissingTensor", "no guidance tensor",
              v(drop=("guidance",)))
    file_case("v-int8-missing-biases", "vocab", "MissingTensor",
              "int8 vocabulary without q_bias and k_bias",
              v(precision=1, drop=("q_bias", "k_bias")))
    file_case("v-extra-tensor", "vocab", "BadTensorEntry", "a tensor after guidance",
              v(extra=True))
    file_case("v-magic-weights", "vocab", "BadMagic", "a weights magic O3NW",
              hdr(v(), "magic", b"O3NW"))
    file_case("v-preset-paper", "vocab", "WrongPreset", "preset id 2 (paper)",
              hdr(v(), "preset", PAPER_ID))
    file_case("v-shape-hash", "vocab", "ShapeHashMismatch", "shape hash with bit 31 flipped",
              hdr(v(), "shape_hash", TINY_HASH ^ 0x80000000))
    file_case("v-version-0", "vocab", "UnsupportedVersion", "format version 0",
              hdr(v(), "version", 0))
    b = v()
    b[30] ^= 0x80
    file_case("v-checksum-flipped", "vocab", "BadChecksum", "stored CRC with bit 23 flipped", b)
    b = v()
    file_case("v-cut-half", "vocab", "Truncated", "the first half only", b[:len(b) // 2])


def model_recipes():
    mid = "data:psm1.0.ln1.weight"
    recipe("rf-valid", "model-f32", "-", "weights-f32", "Ok", "control: the converted model")
    recipe("rf-in-partition", "model-f32", "pad=65536:ff", "weights-f32", "Ok",
           "control: the model followed by 64 KiB of erased flash (only total_len is read)")
    recipe("rf-at-4", "model-f32", "shift=4", "weights-f32", "Ok",
           "control: the blob 4 bytes past a 16-byte boundary (4-byte alignment suffices)")
    recipe("rf-at-1", "model-f32", "shift=1", "weights-f32", "Misaligned",
           "the blob 1 byte past a 16-byte boundary: f32 views cannot be zero-copy")
    recipe("rf-at-2", "model-f32", "shift=2", "weights-f32", "Misaligned",
           "the blob 2 bytes past a 16-byte boundary")
    recipe("rf-half-written", "model-f32", "fill@%s..end=ff" % mid, "weights-f32", "BadChecksum",
           "an update that stopped at the P-SMamba weights: the rest still erased (0xFF)")
    recipe("rf-half-old", "model-f32", "fill@%s..end=00" % mid, "weights-f32", "BadChecksum",
           "the rest of the partition zeroed")
    recipe("rf-cut-mid", "model-f32", "cut@%s" % mid, "weights-f32", "Truncated",
           "the bytes end at the P-SMamba weights")
    recipe("rf-cut-last", "model-f32", "cut@end-1", "weights-f32", "Truncated",
           "the last byte missing")
    recipe("rf-bit-flip", "model-f32", "xor@data:unet.d1.conv_x.weight+7=04", "weights-f32",
           "BadChecksum", "one bit flipped deep in the data")
    recipe("rf-checksum-flipped", "model-f32", "xor@28=01", "weights-f32", "BadChecksum",
           "stored CRC with bit 0 flipped")
    recipe("rf-nan-last", "model-f32", "set@data:oca.head.bias=0000c07f crc", "weights-f32",
           "NonFiniteWeight", "a NaN in the last tensor, checksum updated")
    recipe("rf-inf-mid", "model-f32", "set@data:psm2.0.ln1.weight+4=0000807f crc",
           "weights-f32", "NonFiniteWeight", "+inf in a LayerNorm weight, checksum updated")
    recipe("rf-offset-past-end", "model-f32", "set@entry:oca.head.bias+56=f0ffffff crc",
           "weights-f32", "TensorOutOfBounds", "the last tensor's offset 0xFFFFFFF0")
    recipe("rf-overlap", "model-f32",
           "set@entry:enc.1.0.bias+56=u32:data:enc.1.0.weight crc", "weights-f32",
           "TensorOutOfBounds", "a bias pointed at the weight before it")
    recipe("rf-offset-misaligned", "model-f32",
           "set@entry:enc.0.1.weight+56=u32:data:enc.0.1.weight+4 crc", "weights-f32",
           "Misaligned", "a tensor offset 4 bytes past its 16-byte boundary")
    recipe("rf-renamed", "model-f32",
           "set@entry:enc.1.1.weight=%s crc" % b"enc.9.9.weight".hex(), "weights-f32",
           "MissingTensor", "enc.1.1.weight renamed enc.9.9.weight (the table order is the format)")
    recipe("rf-count-388", "model-f32", "set@16=84010000 crc", "weights-f32", "MissingTensor",
           "tensor count 388: the last tensor dropped from the table")
    recipe("rf-precision-int8", "model-f32", "set@6=0100 crc", "weights-f32", "WrongPrecision",
           "the f32 model labelled int8")
    recipe("rf-int8-model", "model-int8", "-", "weights-f32", "WrongPrecision",
           "a valid int8 model given to the f32 parser")
    recipe("rf-calibration", "calib-default", "-", "weights-f32", "BadMagic",
           "a calibration blob given to the weights parser")

    recipe("ri-valid", "model-int8", "-", "weights-int8", "Ok", "control: the quantised model")
    recipe("ri-f32-model", "model-f32", "-", "weights-int8", "WrongPrecision",
           "a valid f32 model given to the int8 parser")
    recipe("ri-half-written", "model-int8", "fill@%s..end=ff" % mid, "weights-int8",
           "BadChecksum", "an update that stopped at the P-SMamba weights")
    recipe("ri-cut-mid", "model-int8", "cut@%s" % mid, "weights-int8", "Truncated",
           "the bytes end at the P-SMamba weights")
    recipe("ri-scale-zero", "model-int8", "set@data:q.scale+40=00000000 crc", "weights-int8",
           "BadQuantParam", "activation scale 10 is zero")
    recipe("ri-multiplier-small", "model-int8", "set@data:enc.0.0.rq=01000000 crc",
           "weights-int8", "BadQuantParam", "a requantisation multiplier of 1 (below 2^30)")
    recipe("ri-multiplier-negative", "model-int8", "set@data:dec.0.0.rq+8=00000080 crc",
           "weights-int8", "BadQuantParam", "a multiplier of i32::MIN")
    recipe("ri-shift-31", "model-int8", "set@data:enc.0.0.rq+4=1f000000 crc", "weights-int8",
           "BadQuantParam", "a requantisation shift of 31 (at most 30)")
    recipe("ri-shift-minus-32", "model-int8", "set@data:head.cls.rq+4=e0ffffff crc",
           "weights-int8", "BadQuantParam", "a shift of -32 (at least -31)")
    recipe("ri-deq-nan", "model-int8", "set@data:psm1.0.ssm.x_proj.deq=0000c07f crc",
           "weights-int8", "BadQuantParam", "a NaN dequantisation scale")
    recipe("ri-deq-negative", "model-int8", "set@data:psm1.1.ssm.x_proj.deq+4=000080bf crc",
           "weights-int8", "BadQuantParam", "a dequantisation scale of -1")
    recipe("ri-island-nan", "model-int8", "set@data:psm1.0.ln1.weight=0000c07f crc",
           "weights-int8", "NonFiniteWeight", "a NaN in an f32 island (LayerNorm weight)")
    recipe("ri-lut-dtype", "model-int8", "set@entry:lut.input+32=03 crc", "weights-int8",
           "WrongDtype", "the input LUT stored as u8")


def calib_recipes():
    c = "calib-default"
    recipe("c-valid", c, "-", "calib", "Ok", "control: the default calibration")
    recipe("c-mask-2", c, "set@data:cube.mask=02 crc", "calib", "CalibrationIndexOutOfRange",
           "a cube mask of 2")
    recipe("c-cube-u-384", c, "set@data:cube.u+2=8001 crc", "calib",
           "CalibrationIndexOutOfRange", "a cube pixel column of 384 (width 384)")
    recipe("c-cyl-v-96", c, "set@data:cyl.v+100=6000 crc", "calib",
           "CalibrationIndexOutOfRange", "a cylinder pixel row of 96 (height 96)")
    recipe("c-cyl-mask-ff", c, "set@data:cyl.mask+7=ff crc", "calib",
           "CalibrationIndexOutOfRange", "a cylinder mask of 255")
    recipe("c-l2-cell-2880", c, "set@data:p2c_l2.cell=400b crc", "calib",
           "CalibrationIndexOutOfRange", "a level-2 polar cell of 2880 (32 x 90 cells)")
    recipe("c-l3-cell-minus-2", c, "set@data:p2c_l3.cell=feff crc", "calib",
           "CalibrationIndexOutOfRange", "a level-3 polar cell of -2")
    recipe("c-l2-slot-2", c, "set@data:p2c_l2.slot=02 crc", "calib",
           "CalibrationIndexOutOfRange", "a level-2 height slot of 2 (2 slots)")
    recipe("c-l3-slot-1", c, "set@data:p2c_l3.slot=01 crc", "calib",
           "CalibrationIndexOutOfRange", "a level-3 height slot of 1 (1 slot)")
    recipe("c-image-97", c, "set@data:image_size=6100 crc", "calib", "WrongImageSize",
           "tables made for a 97-row image")
    recipe("c-half-written", c, "fill@data:cyl.u..end=ff", "calib", "BadChecksum",
           "an update that stopped at the cylinder tables")
    recipe("c-cut", c, "cut@data:cyl.v", "calib", "Truncated",
           "the bytes end at the cylinder rows")
    recipe("c-u-as-i16", c, "set@entry:cube.u+32=05 crc", "calib", "WrongDtype",
           "cube.u stored as i16")
    recipe("c-vocab-magic", c, "set@0=4f334e56 crc", "calib", "BadMagic",
           "a calibration labelled as a vocabulary")


def build():
    CASES.clear()
    weights_cases()
    int8_cases()
    vocab_cases()
    model_recipes()
    calib_recipes()
    names = [c[0] for c in CASES]
    assert len(names) == len(set(names)), "duplicate case names"
    files = {"cases/%s.bin" % c[0]: c[6] for c in CASES if c[6] is not None}
    lines = [
        "# The malformed-input corpus: one case a line, tab-separated. Written by gen.py;",
        "# run by tests/tests/malformed.rs (README.md: the columns and the recipe grammar).",
        "case\tbase\tops\tparser\texpect\twhy",
    ]
    for name, base, ops, parser, expect, why, _ in CASES:
        assert "\t" not in why and "\n" not in why
        lines.append("\t".join([name, base, ops, parser, expect, why]))
    files["MANIFEST.tsv"] = ("\n".join(lines) + "\n").encode()
    return files


def main():
    files = build()
    check = "--check" in sys.argv[1:]
    present = {str(p.relative_to(HERE)) for p in (HERE / "cases").glob("*.bin")}
    present.add("MANIFEST.tsv")
    stale = sorted(present - set(files))
    differ = sorted(k for k, v in files.items()
                    if not (HERE / k).is_file() or (HERE / k).read_bytes() != v)
    if check:
        if stale or differ:
            print("malformed corpus out of date (run tests/malformed/gen.py):",
                  ", ".join(stale + differ))
            return 1
        print("malformed corpus up to date: %d cases, %d files" % (len(CASES), len(files) - 1))
        return 0
    (HERE / "cases").mkdir(exist_ok=True)
    for k in stale:
        (HERE / k).unlink()
    for k, v in files.items():
        (HERE / k).write_bytes(v)
    size = sum(len(v) for v in files.values())
    print("wrote %d cases (%d files, %d bytes)" % (len(CASES), len(files) - 1, size))
    return 0


if __name__ == "__main__":
    sys.exit(main())
