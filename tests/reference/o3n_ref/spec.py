"""Shapes and constants of the `tiny` preset (SPEC sections 1, 3, 4, 6).

Everything else in the reference derives its sizes from here, and `shapes()` is the SPEC
table that every block's output is asserted against.
"""
import math

# Section 1: grids.
NX, NY, NZ = 64, 64, 8            # output grid
VOXEL = 0.4                        # metres
XY_MIN, XY_MAX = -12.8, 12.8
Z_EXTENT = 3.2                     # z_max - z_min (8 voxels of 0.4 m); z_min is calibration
QUADOCC_Z = (-1.2, 2.0)
CYL_RANGE = 12.8
CYL1 = (32, 90)                    # stage 1 polar grid R x P
CYL2 = (16, 45)                    # stage 2
CYL_Z = 8

# Section 3: the image and widths.
H, W = 96, 384
BAND_DEG = (-60.0, 30.0)
MEAN = (123.971, 123.564, 164.785)
STD = (84.271, 88.170, 72.966)
ENC_WIDTHS = (16, 24, 32, 48)
F2D = 16                           # FLoSP feature width
FEATURE_SCALES = (2, 4, 8)
F3D = 16
CUBE_SCALE = 2                     # FLoSP cube at 1/2 of the output grid: 32 x 32 x 4
C1, C2 = 16, 32                    # PsM widths
DEPTHS = (2, 4)
D_O = 8
DIST_HIDDEN = 32
EMB = 512
OCC_CLASSES = 5                    # empty, person, vegetation, terrain, unknown
MAX_VOCAB = 16

# Section 1: QuadOcc ids and the occupancy head's channels.
QUADOCC = ("empty", "vehicle", "person", "road", "building", "vegetation", "terrain")
BASE_CHANNEL = {"person": 1, "vegetation": 2, "terrain": 3}
NOVEL = ("vehicle", "road", "building")

# Section 7: label codes.
LABEL_EMPTY = 255
LABEL_UNNAMED = 254

# Section 8: NMA.
NMA_BETA = 0.1
NMA_LAMBDA = 1.0


def cube_dims(scale):
    """Cube grid at 1/scale of the output grid."""
    return NX // scale, NY // scale, NZ // scale


def dt_rank(c):
    return math.ceil(c / 16)


def shapes(nc):
    """The SPEC section-3 table: fixture name -> shape (channel-first)."""
    x1, y1, z1 = cube_dims(CUBE_SCALE)
    r1, p1 = CYL1
    r2, p2 = CYL2
    s = {
        "00_input": (3, H, W),
        "01_encoder_1_2": (ENC_WIDTHS[0], H // 2, W // 2),
        "01_encoder_1_4": (ENC_WIDTHS[1], H // 4, W // 4),
        "01_encoder_1_8": (ENC_WIDTHS[2], H // 8, W // 8),
        "01_encoder_1_16": (ENC_WIDTHS[3], H // 16, W // 16),
        "02_decoder_1_2": (F2D, H // 2, W // 2),
        "02_decoder_1_4": (F2D, H // 4, W // 4),
        "02_decoder_1_8": (F2D, H // 8, W // 8),
        "03_flosp_cube": (F3D, x1, y1, z1),
        "04_flosp_cylinder": (C1, r1, p1),
        "05_psm_stage1": (C1, r1, p1),
        "06_psm_stage2": (C2, r2, p2),
        "07_voxelise_l2": (2 * F3D, x1 // 2, y1 // 2, z1 // 2),
        "07_voxelise_l3": (4 * F3D, x1 // 4, y1 // 4, z1 // 4),
        "08_unet": (F3D, x1, y1, z1),
        "09_occupancy_logits": (OCC_CLASSES, NX, NY, NZ),
        "10_distiller_hidden": (DIST_HIDDEN, x1, y1, z1),
        "11_cost": (nc, x1, y1, z1),
        "12_oca": (nc, x1, y1, z1),
        "13_labels": (NX, NY, NZ),
    }
    return s
