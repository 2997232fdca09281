//! The activation tensors the int8 pass stores as int8, each with its own quantisation
//! (scale, zero point). The f32 pass reports each of them to [`crate::Observer::tensor`] at the
//! same point of the schedule, so the host can calibrate their ranges on representative
//! images; the int8 blob then carries one `(scale, zero)` per id.
//!
//! Ids are grouped per block; repeated structures (encoder stages, P-SMamba blocks,
//! bottlenecks, ASPP branches) take a base id plus a named offset of their module
//! ([`psm`], [`bottleneck`], [`down`], [`aspp`], [`oca`], [`up`]).

/// Normalised input (block 0).
pub const INPUT: u16 = 0;
/// Encoder stage `i`, conv `j`: `ENC + 2 i + j`.
pub const ENC: u16 = 1;
/// Decoder step `k` (to 1/8, 1/4, 1/2), conv `j`: `DEC + 2 k + j`.
pub const DEC: u16 = 9;
/// Decoder heads at 1/2, 1/4, 1/8: `HEAD + h`.
pub const HEAD: u16 = 15;
/// FLoSP cube (block 3).
pub const VC1: u16 = 18;
/// FLoSP cylinder gather (the collapse's 128-channel input, never stored whole).
pub const CYL_GATHER: u16 = 19;
/// Cylinder collapse output (block 4).
pub const CYL: u16 = 20;
/// First P-SMamba tensor: block `b` (0..2 stage 1, 2..6 stage 2), tensor `k`: `PSM + 17 b + k`.
pub const PSM: u16 = 21;
/// Tensors of one P-SMamba block, in schedule order.
pub mod psm {
    /// `dw1(x)`.
    pub const DW1: u16 = 0;
    /// `x + dw1(x)`.
    pub const X1: u16 = 1;
    /// `LN1(x)`.
    pub const LN1: u16 = 2;
    /// `a` of `in_proj`.
    pub const A: u16 = 3;
    /// `z` of `in_proj`.
    pub const Z: u16 = 4;
    /// `dw3x3(a)` before SiLU.
    pub const CONV: u16 = 5;
    /// `u = SiLU(dw3x3(a))`.
    pub const U: u16 = 6;
    /// `LN(y) * SiLU(z)`, the `out_proj` input.
    pub const GATED: u16 = 7;
    /// `out_proj` output.
    pub const OUT: u16 = 8;
    /// `x + SSM(LN(x))`.
    pub const X2: u16 = 9;
    /// `dw2(x)`.
    pub const DW2: u16 = 10;
    /// `x + dw2(x)`.
    pub const X3: u16 = 11;
    /// `LN2(x)`.
    pub const LN2: u16 = 12;
    /// `fc1` before GELU.
    pub const FC1: u16 = 13;
    /// `GELU(fc1)`.
    pub const GELU: u16 = 14;
    /// `fc2` output.
    pub const FC2: u16 = 15;
    /// The block's output `x + MLP(LN(x))`.
    pub const X4: u16 = 16;
    /// Tensors per block.
    pub const COUNT: u16 = 17;
}
/// Polar down: `pw1`, `dw`, `pw2` (the stage-2 input): `PDOWN + k`.
pub const PDOWN: u16 = PSM + 6 * psm::COUNT;
/// Voxelised stage 1 (l2) and stage 2 (l3): `VOX + k`.
pub const VOX: u16 = PDOWN + 3;
/// First UNet bottleneck tensor: bottleneck `b` (0..3 level 1, 3..6 level 2), tensor `k` of
/// [`bottleneck`]: `BOTTLENECK + bottleneck::COUNT * b + k`.
pub const BOTTLENECK: u16 = VOX + 2;
/// Tensors of one Bottleneck3D (stride 1), in schedule order.
pub mod bottleneck {
    /// `R(conv1(x))`.
    pub const O1: u16 = 0;
    /// `conv_z(o1)`.
    pub const O2: u16 = 1;
    /// `conv_y(R(o2))`.
    pub const CONV_Y: u16 = 2;
    /// `conv_y + o2`.
    pub const O3: u16 = 3;
    /// `conv_x(R(o3))`.
    pub const CONV_X: u16 = 4;
    /// `conv_x + o2 + o3` (the int8 pass stores it with the ReLU that follows).
    pub const O4: u16 = 5;
    /// `conv5(R(o4))`.
    pub const CONV5: u16 = 6;
    /// The block's output `R(conv5 + x)`.
    pub const OUT: u16 = 7;
    /// Tensors per bottleneck.
    pub const COUNT: u16 = 8;
}
/// First Down tensor: down `d` (0, 1), tensor `k` of [`down`]: `DOWN + down::COUNT * d + k`.
pub const DOWN: u16 = BOTTLENECK + 6 * bottleneck::COUNT;
/// Tensors of one Down (the strided Bottleneck3D with its pooled shortcuts), in schedule order.
pub mod down {
    /// `R(conv1(x))`.
    pub const O1: u16 = 0;
    /// `conv_z(o1)`, stride 2 along z.
    pub const O2: u16 = 1;
    /// The y-pooled shortcut of `o2`.
    pub const S2: u16 = 2;
    /// `conv_y(R(o2))`, stride 2 along y.
    pub const CONV_Y: u16 = 3;
    /// `conv_y + s2`.
    pub const O3: u16 = 4;
    /// The x-pooled shortcut of `s2`.
    pub const S3: u16 = 5;
    /// The x-pooled shortcut of `o3`.
    pub const S4: u16 = 6;
    /// `conv_x(R(o3))`, stride 2 along x.
    pub const CONV_X: u16 = 7;
    /// `conv_x + s3 + s4` (the int8 pass stores it with the ReLU that follows).
    pub const O4: u16 = 8;
    /// `conv5(R(o4))`.
    pub const CONV5: u16 = 9;
    /// The residual: `AvgPool3d(2)` of `x`, then its 1x1.
    pub const RES: u16 = 10;
    /// The block's output `R(conv5 + res)`.
    pub const OUT: u16 = 11;
    /// Tensors per Down.
    pub const COUNT: u16 = 12;
}
/// `l2' = down1 + Phi1`, `l3' = down2 + Phi2`: `SKIP + k`.
pub const SKIP: u16 = DOWN + 2 * down::COUNT;
/// The two up steps of the UNet: `UP + k` for `k` of [`up`].
pub const UP: u16 = SKIP + 2;
/// Tensors of the UNet's up path, in schedule order.
pub mod up {
    /// `up2(l3')`.
    pub const UP2: u16 = 0;
    /// `up2(l3') + l2'`.
    pub const UP2_SUM: u16 = 1;
    /// `up1(.)`.
    pub const UP1: u16 = 2;
    /// `up1(.) + Vc1`: V3D, block 8's output.
    pub const V3D: u16 = 3;
    /// Tensors of the up path.
    pub const COUNT: u16 = 4;
}
/// V3D, the UNet's output (block 8).
pub const V3D: u16 = UP + up::V3D;
/// Occupancy head conv3x3x3.
pub const HEAD_CONV: u16 = UP + up::COUNT;
/// Head ASPP: `HEAD_ASPP + k` for `k` of [`aspp`].
pub const HEAD_ASPP: u16 = HEAD_CONV + 1;
/// Tensors of one ASPP-dw (the head's and OCA's), in schedule order.
pub mod aspp {
    /// Branch `d`'s first tensor is `BRANCH * d` (d = 0, 1, 2 for dilations 1, 2, 3).
    pub const BRANCH: u16 = 4;
    /// Depthwise 3x3x3 (in a branch).
    pub const DW1: u16 = 0;
    /// `R(pw1(dw1))` (in a branch).
    pub const PW1: u16 = 1;
    /// Second depthwise (in a branch).
    pub const DW2: u16 = 2;
    /// `pw2(dw2)`: the branch's result.
    pub const PW2: u16 = 3;
    /// `R(x + sum of the branches)`: the ASPP's output.
    pub const SUM: u16 = 3 * BRANCH;
    /// Tensors per ASPP.
    pub const COUNT: u16 = SUM + 1;
}
/// Head ConvTranspose output.
pub const HEAD_UP: u16 = HEAD_ASPP + aspp::COUNT;
/// The 5 occupancy logits (block 9).
pub const HEAD_LOGITS: u16 = HEAD_UP + 1;
/// Distiller hidden layers 0, 1, 2 (2 is block 10's output): `DIST + k`.
pub const DIST: u16 = HEAD_LOGITS + 1;
/// The cost volume (block 11).
pub const COST: u16 = DIST + 3;
/// OCA tensors: `OCA + k`, see [`oca`].
pub const OCA: u16 = COST + 1;
/// Tensors of the OCA, in schedule order (one quantisation shared by all classes).
pub mod oca {
    /// `gs = R(1x1(V3D))`.
    pub const GS: u16 = 0;
    /// `R(embed(C_l))`.
    pub const EMBED: u16 = 1;
    /// `R(fuse([x; gs]))`.
    pub const FUSE: u16 = 2;
    /// OCA's ASPP: `ASPP + k` for `k` of [`super::aspp`].
    pub const ASPP: u16 = 3;
    /// `LN1(x)` per token.
    pub const LN1: u16 = 16;
    /// `x + o`.
    pub const X1: u16 = 17;
    /// `LN2(x)`.
    pub const LN2: u16 = 18;
    /// `R(fc1)`.
    pub const FC1: u16 = 19;
    /// `fc2`.
    pub const FC2: u16 = 20;
    /// `x + MLP(LN(x))`.
    pub const X2: u16 = 21;
    /// `head(x)` per class.
    pub const HEAD: u16 = 22;
    /// `p = softmax(head + C)` (block 12).
    pub const P: u16 = 23;
    /// Tensors of the OCA.
    pub const COUNT: u16 = 24;
}
/// Number of quantised activation tensors.
pub const COUNT: u16 = OCA + oca::COUNT;

#[test]
fn ids_are_dense_and_in_schedule_order() {
    assert_eq!(PDOWN, PSM + 6 * psm::COUNT);
    assert_eq!(oca::LN1, oca::ASPP + aspp::COUNT);
    assert_eq!(DIST, HEAD_UP + 2);
    assert_eq!(COUNT, 250);
}
