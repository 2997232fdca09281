//! The model's weights: one tree of zero-copy views, built once from the blob by walking its
//! tensor table in forward order (`docs/FORMAT.md`, `docs/TENSORS.md`).
//!
//! The tree is generic over the precision [`Family`]: [`F32`] (every layer f32) or [`Int8`]
//! (conv and linear layers int8 with int32 biases and requantisation multipliers; the f32
//! islands of SPEC section 10 keep f32 parameters; 256-entry tables for nonlinearities). One
//! builder, [`ModelT::build`], asks a [`Source`] for every tensor in order, so the same code
//! parses a blob in the core and tells the host converter which tensors to write, in which
//! order, shape and quantisation ([`Layer`] says which activation a layer reads and writes).

use core::fmt::Debug;

use crate::blob::{Cursor, Dtype, Name, Part};
use crate::error::Error;
use crate::preset::Preset;
use crate::qtensor as qt;

/// A precision: the types its layers are stored as.
pub trait Family<'a>: Copy + Debug + Default {
    /// A conv or linear layer whose output stays in this precision.
    type Conv: Copy + Debug + Default;
    /// A linear layer whose output enters an f32 island (the scan's `x_proj`, OCA's q, k, v).
    type ToF32: Copy + Debug + Default;
    /// A 256-entry lookup table (int8 only).
    type Lut: Copy + Debug + Default;
}

/// Every layer in f32.
#[derive(Clone, Copy, Debug, Default)]
pub struct F32;

/// Layers in int8 (SPEC section 10, `docs/QUANTIZATION.md`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Int8;

impl<'a> Family<'a> for F32 {
    type Conv = Conv<'a>;
    type ToF32 = Conv<'a>;
    type Lut = ();
}

impl<'a> Family<'a> for Int8 {
    type Conv = QConv<'a>;
    type ToF32 = QLin<'a>;
    type Lut = &'a [i8];
}

/// An f32 conv or linear layer; `b` is empty for a layer without bias.
#[derive(Clone, Copy, Debug, Default)]
pub struct Conv<'a> {
    /// Weight, PyTorch layout.
    pub w: &'a [f32],
    /// Bias (empty when the layer has none).
    pub b: &'a [f32],
}

impl<'a> Conv<'a> {
    /// The bias, or `None` for a bias-free layer.
    pub fn bias(&self) -> Option<&'a [f32]> {
        if self.b.is_empty() {
            None
        } else {
            Some(self.b)
        }
    }
}

/// An int8 conv or linear layer.
#[derive(Clone, Copy, Debug, Default)]
pub struct QConv<'a> {
    /// Weight, int8 symmetric per output channel, PyTorch layout.
    pub w: &'a [i8],
    /// Bias at the accumulator's scale `s_x s_w[o]` (zeros for a bias-free layer).
    pub bias: &'a [i32],
    /// Requantisation per output channel: `(multiplier, shift)` pairs.
    pub rq: &'a [i32],
}

/// An int8 linear layer whose accumulators are dequantised into an f32 island.
#[derive(Clone, Copy, Debug, Default)]
pub struct QLin<'a> {
    /// Weight, int8.
    pub w: &'a [i8],
    /// Bias at the accumulator's scale.
    pub bias: &'a [i32],
    /// `s_x s_w[o]`: accumulator to real value, per output.
    pub deq: &'a [f32],
}

/// A LayerNorm's affine parameters.
#[derive(Clone, Copy, Debug, Default)]
pub struct Norm<'a> {
    /// Scale.
    pub gamma: &'a [f32],
    /// Shift.
    pub beta: &'a [f32],
}

/// Which activations a layer reads and writes ([`crate::qtensor`] ids): what the host needs
/// to quantise it. `taps` is the AvgPool divisor folded into the multiplier (2 or 8 for the
/// Down shortcuts, 1 otherwise).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layer {
    /// Input activation.
    pub input: u16,
    /// Output activation (unused for a [`Family::ToF32`] layer).
    pub output: u16,
    /// AvgPool divisor.
    pub taps: u16,
    /// Whether the layer has a bias in the checkpoint.
    pub bias: bool,
    /// A second input read through the same weights (the decoder's skip map), or
    /// [`Layer::NONE`]: the layer's input scale is then the larger of the two, and the int8
    /// pass requantises the other map into it.
    pub also: u16,
}

impl Layer {
    /// No second input.
    pub const NONE: u16 = u16::MAX;
}

/// The nonlinearity a lookup table encodes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LutFn {
    /// The input normalisation of channel 0, 1, 2 (u8 pixel to the quantised input): 3 x 256.
    Input,
    /// `x sigmoid(x)`.
    Silu,
    /// GELU, tanh form.
    Gelu,
}

/// Where the tree builder gets its tensors: a blob (the core) or the host converter.
pub trait Source<'a, F: Family<'a>> {
    /// A conv or linear layer `{name}.weight` of `wshape` with `cout` outputs.
    ///
    /// # Errors
    /// [`Error::MissingTensor`], [`Error::WrongShape`], [`Error::WrongDtype`],
    /// [`Error::NonFiniteWeight`], [`Error::BadQuantParam`], [`Error::Misaligned`].
    fn conv(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        layer: Layer,
    ) -> Result<F::Conv, Error>;
    /// A linear layer feeding an f32 island (errors as [`Source::conv`]).
    ///
    /// # Errors
    /// As [`Source::conv`].
    fn to_f32(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        layer: Layer,
    ) -> Result<F::ToF32, Error>;
    /// A lookup table from activation `input` to `output` (errors as [`Source::conv`]).
    ///
    /// # Errors
    /// As [`Source::conv`].
    fn lut(&mut self, name: Name<'_>, f: LutFn, input: u16, output: u16) -> Result<F::Lut, Error>;
    /// An f32 tensor of `shape` (both precisions: the f32 islands and host-only tensors).
    ///
    /// # Errors
    /// As [`Source::conv`].
    fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error>;
}

/// The selective-scan part of a P-SMamba block (SPEC section 4).
#[derive(Clone, Copy, Debug, Default)]
pub struct SsmT<'a, F: Family<'a>> {
    /// `in_proj`, `2D x C`, no bias: rows `[a; z]`.
    pub in_proj: F::Conv,
    /// Depthwise 3x3 on `a`, with bias.
    pub conv: F::Conv,
    /// SiLU after `conv` (int8).
    pub silu: F::Lut,
    /// `x_proj`, `(r + 2) x D`, no bias.
    pub x_proj: F::ToF32,
    /// `dt_proj` weight, `D x r`.
    pub dt_w: &'a [f32],
    /// `dt_proj` bias, `D`.
    pub dt_b: &'a [f32],
    /// `A_log`, `D x 1`.
    pub a_log: &'a [f32],
    /// Skip `D`, `D`.
    pub d: &'a [f32],
    /// State-fusion depthwise 3x3 kernels, dilations 1, 3, 5, no bias.
    pub fuse: [&'a [f32]; 3],
    /// LayerNorm on `y`.
    pub out_norm: Norm<'a>,
    /// `out_proj`, `C x D`, no bias.
    pub out_proj: F::Conv,
}

/// One P-SMamba block.
#[derive(Clone, Copy, Debug, Default)]
pub struct PsmBlockT<'a, F: Family<'a>> {
    /// First depthwise 3x3 (with bias).
    pub dw1: F::Conv,
    /// LayerNorm before the SSM.
    pub ln1: Norm<'a>,
    /// The SSM.
    pub ssm: SsmT<'a, F>,
    /// Second depthwise 3x3.
    pub dw2: F::Conv,
    /// LayerNorm before the MLP.
    pub ln2: Norm<'a>,
    /// MLP `C -> 4C`.
    pub fc1: F::Conv,
    /// GELU after `fc1` (int8).
    pub gelu: F::Lut,
    /// MLP `4C -> C`.
    pub fc2: F::Conv,
}

/// MonoScene's Bottleneck3D, stride 1.
#[derive(Clone, Copy, Debug, Default)]
pub struct BottleneckT<'a, F: Family<'a>> {
    /// 1x1 `c -> c/4`.
    pub conv1: F::Conv,
    /// (1,1,3) along z.
    pub conv_z: F::Conv,
    /// (1,3,1) along y.
    pub conv_y: F::Conv,
    /// (3,1,1) along x.
    pub conv_x: F::Conv,
    /// 1x1 `c/4 -> c`.
    pub conv5: F::Conv,
}

/// The strided Bottleneck3D `Down(c -> 2c)` with its AvgPool shortcuts.
#[derive(Clone, Copy, Debug, Default)]
pub struct DownT<'a, F: Family<'a>> {
    /// 1x1 `c -> c/4`.
    pub conv1: F::Conv,
    /// (1,1,3) stride (1,1,2).
    pub conv_z: F::Conv,
    /// 1x1 after AvgPool (1,2,1) of `o2`.
    pub sc2: F::Conv,
    /// (1,3,1) stride (1,2,1).
    pub conv_y: F::Conv,
    /// 1x1 after AvgPool (2,1,1) of `s2`.
    pub sc3: F::Conv,
    /// 1x1 after AvgPool (2,1,1) of `o3`.
    pub sc4: F::Conv,
    /// (3,1,1) stride (2,1,1).
    pub conv_x: F::Conv,
    /// 1x1 `c -> 2c` after AvgPool3d(2) of the input.
    pub sc_res: F::Conv,
    /// 1x1 `c/4 -> 2c`.
    pub conv5: F::Conv,
}

/// ASPP-dw with dilations 1, 2, 3: per branch `[dw1, pw1, dw2, pw2]`.
#[derive(Clone, Copy, Debug, Default)]
pub struct AsppT<'a, F: Family<'a>> {
    /// Branches for dilation 1, 2, 3.
    pub branch: [[F::Conv; 4]; 3],
}

/// Occupancy Cost Aggregation (SPEC section 6).
#[derive(Clone, Copy, Debug, Default)]
pub struct OcaT<'a, F: Family<'a>> {
    /// `gs = R(1x1(V3D -> 8))`.
    pub gs: F::Conv,
    /// Conv3d(1 -> d_o, k3) on each class slice.
    pub embed: F::Conv,
    /// 1x1 `[x; gs] -> d_o`.
    pub fuse: F::Conv,
    /// ASPP-dw(d_o).
    pub aspp: AsppT<'a, F>,
    /// Text guidance `512 -> 8`, f32 (host only: folded into the vocabulary).
    pub guidance: Conv<'a>,
    /// LayerNorm before q, k, v.
    pub ln1: Norm<'a>,
    /// q projection, `d_o x (d_o + 8)` (int8: the first `d_o` columns act on the token).
    pub q: F::ToF32,
    /// k projection.
    pub k: F::ToF32,
    /// v projection, `d_o x d_o`.
    pub v: F::ToF32,
    /// LayerNorm before the MLP.
    pub ln2: Norm<'a>,
    /// MLP `d_o -> 2 d_o`.
    pub fc1: F::Conv,
    /// MLP `2 d_o -> d_o`.
    pub fc2: F::Conv,
    /// Conv3d(d_o -> 1, k3) per class.
    pub head: F::Conv,
}

/// Every weight of O3N-tiny, in forward order.
#[derive(Clone, Copy, Debug, Default)]
pub struct ModelT<'a, F: Family<'a>> {
    /// Input normalisation table (int8).
    pub input: F::Lut,
    /// Encoder stages, `[conv s2, conv]` each.
    pub enc: [[F::Conv; 2]; 4],
    /// Decoder steps to 1/8, 1/4, 1/2, two convs each.
    pub dec: [[F::Conv; 2]; 3],
    /// Linear 1x1 heads at 1/2, 1/4, 1/8.
    pub heads: [F::Conv; 3],
    /// Cylinder Z collapse `128 -> 16`.
    pub collapse: F::Conv,
    /// P-SMamba stage 1.
    pub psm1: [PsmBlockT<'a, F>; 2],
    /// Polar down: pw1, dw (s2), pw2.
    pub pdown: [F::Conv; 3],
    /// P-SMamba stage 2.
    pub psm2: [PsmBlockT<'a, F>; 4],
    /// Voxelise 1x1s to l2 and l3.
    pub vox: [F::Conv; 2],
    /// UNet Process at level 1.
    pub p1: [BottleneckT<'a, F>; 3],
    /// UNet Down 1 -> 2.
    pub d1: DownT<'a, F>,
    /// UNet Process at level 2.
    pub p2: [BottleneckT<'a, F>; 3],
    /// UNet Down 2 -> 3.
    pub d2: DownT<'a, F>,
    /// ConvTranspose3d 64 -> 32.
    pub up2: F::Conv,
    /// ConvTranspose3d 32 -> 16.
    pub up1: F::Conv,
    /// Occupancy head conv3x3x3.
    pub head_conv: F::Conv,
    /// Occupancy head ASPP.
    pub head_aspp: AsppT<'a, F>,
    /// Occupancy head ConvTranspose3d 16 -> 8.
    pub head_up: F::Conv,
    /// Occupancy head 1x1 8 -> 5.
    pub head_cls: F::Conv,
    /// Distiller 1x1s to the hidden h.
    pub dist: [F::Conv; 3],
    /// Distiller's last layer `32 -> 512`, f32 (host only: folded into the vocabulary).
    pub dist_out: Conv<'a>,
    /// NMA prototypes, 6 x 512 (host only).
    pub prototypes: &'a [f32],
    /// OCA.
    pub oca: OcaT<'a, F>,
}

/// The f32 weight tree.
pub type Model<'a> = ModelT<'a, F32>;
/// The int8 weight tree.
pub type QModel<'a> = ModelT<'a, Int8>;
/// An f32 P-SMamba block.
pub type PsmBlock<'a> = PsmBlockT<'a, F32>;
/// An f32 bottleneck.
pub type Bottleneck<'a> = BottleneckT<'a, F32>;
/// An f32 Down.
pub type Down<'a> = DownT<'a, F32>;
/// An f32 ASPP.
pub type Aspp<'a> = AsppT<'a, F32>;
/// The f32 OCA.
pub type Oca<'a> = OcaT<'a, F32>;

const MAX_PARTS: usize = 6;

/// Builds tensor names from a prefix without allocating.
struct B<'s, S, F> {
    src: &'s mut S,
    _family: core::marker::PhantomData<F>,
}

fn name_with<'n>(prefix: &[Part<'n>], leaf: &'n str, buf: &mut [Part<'n>; MAX_PARTS]) -> usize {
    let n = prefix.len().min(MAX_PARTS - 1);
    buf[..n].copy_from_slice(&prefix[..n]);
    buf[n] = Part::Text(leaf);
    n + 1
}

const fn layer(input: u16, output: u16) -> Layer {
    Layer { input, output, taps: 1, bias: true, also: Layer::NONE }
}

const fn nobias(input: u16, output: u16) -> Layer {
    Layer { input, output, taps: 1, bias: false, also: Layer::NONE }
}

const fn pooled(input: u16, output: u16, taps: u16) -> Layer {
    Layer { input, output, taps, bias: true, also: Layer::NONE }
}

const fn concat(input: u16, also: u16, output: u16) -> Layer {
    Layer { input, output, taps: 1, bias: true, also }
}

impl<'a, F: Family<'a>, S: Source<'a, F>> B<'_, S, F> {
    fn f32(
        &mut self,
        prefix: &[Part<'_>],
        leaf: &str,
        shape: &[usize],
    ) -> Result<&'a [f32], Error> {
        let mut parts = [Part::Text(""); MAX_PARTS];
        let n = name_with(prefix, leaf, &mut parts);
        self.src.f32(Name { parts: &parts[..n] }, shape)
    }

    fn conv(
        &mut self,
        prefix: &[Part<'_>],
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<F::Conv, Error> {
        self.src.conv(Name { parts: prefix }, wshape, cout, l)
    }

    fn norm(&mut self, prefix: &[Part<'_>], c: usize) -> Result<Norm<'a>, Error> {
        Ok(Norm { gamma: self.f32(prefix, "weight", &[c])?, beta: self.f32(prefix, "bias", &[c])? })
    }

    fn host_conv(
        &mut self,
        prefix: &[Part<'_>],
        wshape: &[usize],
        cout: usize,
    ) -> Result<Conv<'a>, Error> {
        Ok(Conv { w: self.f32(prefix, "weight", wshape)?, b: self.f32(prefix, "bias", &[cout])? })
    }

    fn psm(
        &mut self,
        stage: &str,
        i: usize,
        c: usize,
        x_in: u16,
        base: u16,
    ) -> Result<PsmBlockT<'a, F>, Error> {
        use qt::psm as q;
        use Part::{Index as I, Text as T};
        let d = 2 * c;
        let r = c.div_ceil(16);
        let p = |leaf: &'static str| [T(stage), I(i), T(leaf)];
        let s = |leaf: &'static str| [T(stage), I(i), T("ssm"), T(leaf)];
        let dw1 = self.conv(&p("dw1"), &[c, 1, 3, 3], c, layer(x_in, base + q::DW1))?;
        let ln1 = self.norm(&p("ln1"), c)?;
        // in_proj's rows [a; z] go to two activations: the int8 source gives each row the
        // multiplier of its own output (the host reads `output` as A, `output + 1` as Z).
        let in_proj =
            self.conv(&s("in_proj"), &[2 * d, c], 2 * d, nobias(base + q::LN1, base + q::A))?;
        let conv = self.conv(&s("conv"), &[d, 1, 3, 3], d, layer(base + q::A, base + q::CONV))?;
        let silu =
            self.src.lut(Name { parts: &s("silu") }, LutFn::Silu, base + q::CONV, base + q::U)?;
        let x_proj = self.src.to_f32(
            Name { parts: &s("x_proj") },
            &[r + 2, d],
            r + 2,
            nobias(base + q::U, 0),
        )?;
        let dt_w = self.f32(&s("dt_proj"), "weight", &[d, r])?;
        let dt_b = self.f32(&s("dt_proj"), "bias", &[d])?;
        let a_log = self.f32(&[T(stage), I(i), T("ssm")], "A_log", &[d, 1])?;
        let dskip = self.f32(&[T(stage), I(i), T("ssm")], "D", &[d])?;
        let mut fuse: [&'a [f32]; 3] = [&[]; 3];
        for (f, name) in fuse.iter_mut().zip(["fuse1", "fuse3", "fuse5"]) {
            *f = self.f32(&s(name), "weight", &[d, 1, 3, 3])?;
        }
        let out_norm = self.norm(&s("out_norm"), d)?;
        let out_proj =
            self.conv(&s("out_proj"), &[c, d], c, nobias(base + q::GATED, base + q::OUT))?;
        let ssm = SsmT {
            in_proj,
            conv,
            silu,
            x_proj,
            dt_w,
            dt_b,
            a_log,
            d: dskip,
            fuse,
            out_norm,
            out_proj,
        };
        let dw2 = self.conv(&p("dw2"), &[c, 1, 3, 3], c, layer(base + q::X2, base + q::DW2))?;
        let ln2 = self.norm(&p("ln2"), c)?;
        let mlp = |leaf: &'static str| [T(stage), I(i), T("mlp"), T(leaf)];
        let fc1 =
            self.conv(&mlp("fc1"), &[4 * c, c], 4 * c, layer(base + q::LN2, base + q::FC1))?;
        let gelu = self.src.lut(
            Name { parts: &mlp("gelu") },
            LutFn::Gelu,
            base + q::FC1,
            base + q::GELU,
        )?;
        let fc2 = self.conv(&mlp("fc2"), &[c, 4 * c], c, layer(base + q::GELU, base + q::FC2))?;
        Ok(PsmBlockT { dw1, ln1, ssm, dw2, ln2, fc1, gelu, fc2 })
    }

    fn pw3(
        &mut self,
        prefix: &[Part<'_>],
        cin: usize,
        cout: usize,
        l: Layer,
    ) -> Result<F::Conv, Error> {
        self.conv(prefix, &[cout, cin, 1, 1, 1], cout, l)
    }

    fn axis(
        &mut self,
        prefix: &[Part<'_>],
        c: usize,
        axis: usize,
        l: Layer,
    ) -> Result<F::Conv, Error> {
        let mut k = [c, c, 1, 1, 1];
        k[2 + axis] = 3;
        self.conv(prefix, &k, c, l)
    }

    fn bottleneck(
        &mut self,
        lvl: &str,
        i: usize,
        c: usize,
        x: u16,
        q0: u16,
    ) -> Result<BottleneckT<'a, F>, Error> {
        use Part::{Index as I, Text as T};
        let q = c / 4;
        let p = |leaf: &'static str| [T("unet"), T(lvl), I(i), T(leaf)];
        use qt::bottleneck as k;
        let t = |k: u16| q0 + k;
        Ok(BottleneckT {
            conv1: self.pw3(&p("conv1"), c, q, layer(x, t(k::O1)))?,
            conv_z: self.axis(&p("conv_z"), q, 2, layer(t(k::O1), t(k::O2)))?,
            conv_y: self.axis(&p("conv_y"), q, 1, layer(t(k::O2), t(k::CONV_Y)))?,
            conv_x: self.axis(&p("conv_x"), q, 0, layer(t(k::O3), t(k::CONV_X)))?,
            conv5: self.pw3(&p("conv5"), q, c, layer(t(k::O4), t(k::CONV5)))?,
        })
    }

    fn down(&mut self, lvl: &str, c: usize, x: u16, q0: u16) -> Result<DownT<'a, F>, Error> {
        use Part::Text as T;
        let q = c / 4;
        let p = |leaf: &'static str| [T("unet"), T(lvl), T(leaf)];
        use qt::down as k;
        let t = |k: u16| q0 + k;
        Ok(DownT {
            conv1: self.pw3(&p("conv1"), c, q, layer(x, t(k::O1)))?,
            conv_z: self.axis(&p("conv_z"), q, 2, layer(t(k::O1), t(k::O2)))?,
            sc2: self.pw3(&p("sc2"), q, q, pooled(t(k::O2), t(k::S2), 2))?,
            conv_y: self.axis(&p("conv_y"), q, 1, layer(t(k::O2), t(k::CONV_Y)))?,
            sc3: self.pw3(&p("sc3"), q, q, pooled(t(k::S2), t(k::S3), 2))?,
            sc4: self.pw3(&p("sc4"), q, q, pooled(t(k::O3), t(k::S4), 2))?,
            conv_x: self.axis(&p("conv_x"), q, 0, layer(t(k::O3), t(k::CONV_X)))?,
            sc_res: self.pw3(&p("sc_res"), c, 2 * c, pooled(x, t(k::RES), 8))?,
            conv5: self.pw3(&p("conv5"), q, 2 * c, layer(t(k::O4), t(k::CONV5)))?,
        })
    }

    fn aspp(&mut self, block: &str, c: usize, x: u16, q0: u16) -> Result<AsppT<'a, F>, Error> {
        use qt::aspp as k;
        use Part::{Index as I, Text as T};
        let mut a = AsppT::default();
        for (bi, br) in a.branch.iter_mut().enumerate() {
            let d = bi + 1;
            let qb = q0 + k::BRANCH * bi as u16;
            let p = |leaf: &'static str| [T(block), T("aspp"), I(d), T(leaf)];
            br[0] = self.conv(&p("dw1"), &[c, 1, 3, 3, 3], c, layer(x, qb + k::DW1))?;
            br[1] = self.pw3(&p("pw1"), c, c, layer(qb + k::DW1, qb + k::PW1))?;
            br[2] = self.conv(&p("dw2"), &[c, 1, 3, 3, 3], c, layer(qb + k::PW1, qb + k::DW2))?;
            br[3] = self.pw3(&p("pw2"), c, c, layer(qb + k::DW2, qb + k::PW2))?;
        }
        Ok(a)
    }
}

impl<'a, F: Family<'a>> ModelT<'a, F> {
    /// Build the tree from `src`, taking every tensor in forward order.
    ///
    /// # Errors
    /// Whatever the source returns for a tensor that is missing, misnamed, mis-shaped, of
    /// another dtype, not finite, or with a bad quantisation parameter.
    pub fn build<S: Source<'a, F>>(src: &mut S, p: &Preset) -> Result<Self, Error> {
        use Part::{Index as I, Text as T};
        let mut b = B { src, _family: core::marker::PhantomData };
        let input_name = Name { parts: &[T("lut"), T("input")] };
        let input = b.src.lut(input_name, LutFn::Input, qt::INPUT, qt::INPUT)?;
        let mut m = ModelT { input, ..ModelT::default() };
        let mut cin = 3;
        let mut x = qt::INPUT;
        for (i, stage) in m.enc.iter_mut().enumerate() {
            let c = p.enc[i];
            let q = qt::ENC + 2 * i as u16;
            stage[0] = b.conv(&[T("enc"), I(i), I(0)], &[c, cin, 3, 3], c, layer(x, q))?;
            stage[1] = b.conv(&[T("enc"), I(i), I(1)], &[c, c, 3, 3], c, layer(q, q + 1))?;
            cin = c;
            x = q + 1;
        }
        let mut deep = p.enc[3];
        for (i, step) in m.dec.iter_mut().enumerate() {
            let c = p.enc[2 - i];
            let q = qt::DEC + 2 * i as u16;
            // The concat reads the deep map and the skip map (encoder stage 2 - i).
            let skip = qt::ENC + 2 * (2 - i as u16) + 1;
            step[0] =
                b.conv(&[T("dec"), I(i), I(0)], &[c, deep + c, 3, 3], c, concat(x, skip, q))?;
            step[1] = b.conv(&[T("dec"), I(i), I(1)], &[c, c, 3, 3], c, layer(q, q + 1))?;
            deep = c;
            x = q + 1;
        }
        for (i, (h, name)) in m.heads.iter_mut().zip(["head_2", "head_4", "head_8"]).enumerate() {
            let from = qt::DEC + 2 * (2 - i as u16) + 1;
            *h = b.conv(
                &[T("dec"), T(name)],
                &[p.f2d, p.enc[i], 1, 1],
                p.f2d,
                layer(from, qt::HEAD + i as u16),
            )?;
        }
        let (c1, c2) = (p.psm[0], p.psm[1]);
        m.collapse = b.conv(
            &[T("cyl"), T("collapse")],
            &[c1, p.f2d * p.cyl_z, 1, 1],
            c1,
            layer(qt::CYL_GATHER, qt::CYL),
        )?;
        let mut x = qt::CYL;
        let mut base = qt::PSM;
        for (i, blk) in m.psm1.iter_mut().enumerate() {
            *blk = b.psm("psm1", i, c1, x, base)?;
            x = base + qt::psm::X4;
            base += qt::psm::COUNT;
        }
        let stage1 = x;
        m.pdown[0] = b.conv(&[T("pdown"), T("pw1")], &[c1, c1, 1, 1], c1, layer(x, qt::PDOWN))?;
        m.pdown[1] =
            b.conv(&[T("pdown"), T("dw")], &[c1, 1, 3, 3], c1, layer(qt::PDOWN, qt::PDOWN + 1))?;
        m.pdown[2] = b.conv(
            &[T("pdown"), T("pw2")],
            &[c2, c1, 1, 1],
            c2,
            layer(qt::PDOWN + 1, qt::PDOWN + 2),
        )?;
        let mut x = qt::PDOWN + 2;
        for (i, blk) in m.psm2.iter_mut().enumerate() {
            *blk = b.psm("psm2", i, c2, x, base)?;
            x = base + qt::psm::X4;
            base += qt::psm::COUNT;
        }
        let f = p.f3d;
        m.vox[0] = b.conv(&[T("vox1")], &[4 * f, c1, 1, 1], 4 * f, layer(stage1, qt::VOX))?;
        m.vox[1] = b.conv(&[T("vox2")], &[4 * f, c2, 1, 1], 4 * f, layer(x, qt::VOX + 1))?;
        let bc = qt::bottleneck::COUNT;
        let mut x = qt::VC1;
        for (i, bn) in m.p1.iter_mut().enumerate() {
            let q0 = qt::BOTTLENECK + bc * i as u16;
            *bn = b.bottleneck("p1", i, f, x, q0)?;
            x = q0 + qt::bottleneck::OUT;
        }
        m.d1 = b.down("d1", f, x, qt::DOWN)?;
        let mut x = qt::SKIP;
        for (i, bn) in m.p2.iter_mut().enumerate() {
            let q0 = qt::BOTTLENECK + bc * (3 + i as u16);
            *bn = b.bottleneck("p2", i, 2 * f, x, q0)?;
            x = q0 + qt::bottleneck::OUT;
        }
        m.d2 = b.down("d2", 2 * f, x, qt::DOWN + qt::down::COUNT)?;
        m.up2 = b.conv(
            &[T("unet"), T("up2")],
            &[4 * f, 2 * f, 3, 3, 3],
            2 * f,
            layer(qt::SKIP + 1, qt::UP + qt::up::UP2),
        )?;
        let (up2_sum, up1) = (qt::UP + qt::up::UP2_SUM, qt::UP + qt::up::UP1);
        m.up1 = b.conv(&[T("unet"), T("up1")], &[2 * f, f, 3, 3, 3], f, layer(up2_sum, up1))?;
        let v3d = qt::V3D;
        m.head_conv =
            b.conv(&[T("head"), T("conv")], &[f, f, 3, 3, 3], f, layer(v3d, qt::HEAD_CONV))?;
        m.head_aspp = b.aspp("head", f, qt::HEAD_CONV, qt::HEAD_ASPP)?;
        m.head_up = b.conv(
            &[T("head"), T("up")],
            &[f, f / 2, 3, 3, 3],
            f / 2,
            layer(qt::HEAD_ASPP + qt::aspp::SUM, qt::HEAD_UP),
        )?;
        m.head_cls = b.pw3(
            &[T("head"), T("cls")],
            f / 2,
            p.occ_classes,
            layer(qt::HEAD_UP, qt::HEAD_LOGITS),
        )?;
        let h = p.dist_hidden;
        m.dist[0] = b.pw3(&[T("dist"), I(0)], f, h, layer(v3d, qt::DIST))?;
        m.dist[1] = b.pw3(&[T("dist"), I(1)], h, h, layer(qt::DIST, qt::DIST + 1))?;
        m.dist[2] = b.pw3(&[T("dist"), I(2)], h, h, layer(qt::DIST + 1, qt::DIST + 2))?;
        m.dist_out = b.host_conv(&[T("dist"), I(3)], &[p.emb, h, 1, 1, 1], p.emb)?;
        m.prototypes = b.f32(&[T("nma")], "prototypes", &[6, p.emb])?;
        let d = p.d_o;
        let o = |k: u16| qt::OCA + k;
        use qt::oca as q;
        m.oca.gs = b.pw3(&[T("oca"), T("gs")], f, 8, layer(v3d, o(q::GS)))?;
        m.oca.embed =
            b.conv(&[T("oca"), T("embed")], &[d, 1, 3, 3, 3], d, layer(qt::COST, o(q::EMBED)))?;
        // `[x; gs]` shares one quantisation (EMBED and GS tied at calibration).
        m.oca.fuse = b.pw3(&[T("oca"), T("fuse")], d + 8, d, layer(o(q::EMBED), o(q::FUSE)))?;
        m.oca.aspp = b.aspp("oca", d, o(q::FUSE), o(q::ASPP))?;
        m.oca.guidance = b.host_conv(&[T("oca"), T("guidance")], &[8, p.emb], 8)?;
        m.oca.ln1 = b.norm(&[T("oca"), T("ln1")], d)?;
        m.oca.q = b.src.to_f32(
            Name { parts: &[T("oca"), T("q")] },
            &[d, d + 8],
            d,
            layer(o(q::LN1), 0),
        )?;
        m.oca.k = b.src.to_f32(
            Name { parts: &[T("oca"), T("k")] },
            &[d, d + 8],
            d,
            layer(o(q::LN1), 0),
        )?;
        m.oca.v =
            b.src.to_f32(Name { parts: &[T("oca"), T("v")] }, &[d, d], d, layer(o(q::LN1), 0))?;
        m.oca.ln2 = b.norm(&[T("oca"), T("ln2")], d)?;
        m.oca.fc1 = b.conv(
            &[T("oca"), T("mlp"), T("fc1")],
            &[2 * d, d],
            2 * d,
            layer(o(q::LN2), o(q::FC1)),
        )?;
        m.oca.fc2 =
            b.conv(&[T("oca"), T("mlp"), T("fc2")], &[d, 2 * d], d, layer(o(q::FC1), o(q::FC2)))?;
        m.oca.head =
            b.conv(&[T("oca"), T("head")], &[1, d, 3, 3, 3], 1, layer(o(q::X2), o(q::HEAD)))?;
        Ok(m)
    }
}

/// Reads an f32 blob's tensors.
struct F32Cursor<'c, 'a>(&'c mut Cursor<'a>);

/// The next entry as a finite f32 tensor of `shape` (both precisions' f32 tensors).
fn take_finite<'a>(
    c: &mut Cursor<'a>,
    name: Name<'_>,
    shape: &[usize],
) -> Result<&'a [f32], Error> {
    let data = c.take(name, Dtype::F32, shape)?.f32s()?;
    if data.iter().any(|x| !x.is_finite()) {
        return Err(Error::NonFiniteWeight);
    }
    Ok(data)
}

fn with_leaf<R>(name: Name<'_>, leaf: &str, f: impl FnOnce(Name<'_>) -> R) -> R {
    let mut parts = [Part::Text(""); MAX_PARTS];
    let n = name_with(name.parts, leaf, &mut parts);
    f(Name { parts: &parts[..n] })
}

impl<'a> F32Cursor<'_, 'a> {
    fn take_f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error> {
        take_finite(self.0, name, shape)
    }

    fn layer(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<Conv<'a>, Error> {
        let w = with_leaf(name, "weight", |n| self.take_f32(n, wshape))?;
        let b = if l.bias { with_leaf(name, "bias", |n| self.take_f32(n, &[cout]))? } else { &[] };
        Ok(Conv { w, b })
    }
}

impl<'a> Source<'a, F32> for F32Cursor<'_, 'a> {
    fn conv(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<Conv<'a>, Error> {
        self.layer(name, wshape, cout, l)
    }
    fn to_f32(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<Conv<'a>, Error> {
        self.layer(name, wshape, cout, l)
    }
    fn lut(&mut self, _name: Name<'_>, _f: LutFn, _i: u16, _o: u16) -> Result<(), Error> {
        Ok(())
    }
    fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error> {
        self.take_f32(name, shape)
    }
}

/// Reads an int8 blob's tensors.
struct Int8Cursor<'c, 'a>(&'c mut Cursor<'a>);

impl<'a> Int8Cursor<'_, 'a> {
    fn weight_bias(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
    ) -> Result<(&'a [i8], &'a [i32]), Error> {
        let w = with_leaf(name, "weight", |n| self.0.take(n, Dtype::I8, wshape))?.i8s()?;
        let b = with_leaf(name, "bias", |n| self.0.take(n, Dtype::I32, &[cout]))?.i32s()?;
        Ok((w, b))
    }
}

impl<'a> Source<'a, Int8> for Int8Cursor<'_, 'a> {
    fn conv(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        _l: Layer,
    ) -> Result<QConv<'a>, Error> {
        let (w, bias) = self.weight_bias(name, wshape, cout)?;
        let rq = with_leaf(name, "rq", |n| self.0.take(n, Dtype::I32, &[cout, 2]))?.i32s()?;
        for pair in rq.chunks_exact(2) {
            let ok_m = pair[0] == 0 || (pair[0] >= 1 << 30);
            if !ok_m || !(-31..=30).contains(&pair[1]) {
                return Err(Error::BadQuantParam);
            }
        }
        Ok(QConv { w, bias, rq })
    }
    fn to_f32(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        _l: Layer,
    ) -> Result<QLin<'a>, Error> {
        let (w, bias) = self.weight_bias(name, wshape, cout)?;
        let deq = with_leaf(name, "deq", |n| self.0.take(n, Dtype::F32, &[cout]))?.f32s()?;
        if deq.iter().any(|x| !x.is_finite() || *x < 0.0) {
            return Err(Error::BadQuantParam);
        }
        Ok(QLin { w, bias, deq })
    }
    fn lut(&mut self, name: Name<'_>, f: LutFn, _i: u16, _o: u16) -> Result<&'a [i8], Error> {
        let shape: &[usize] = if f == LutFn::Input { &[3, 256] } else { &[256] };
        self.0.take(name, Dtype::I8, shape)?.i8s()
    }
    fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error> {
        take_finite(self.0, name, shape)
    }
}

/// Build the f32 tree from a blob cursor.
///
/// # Errors
/// As [`ModelT::build`].
pub fn build_f32<'a>(c: &mut Cursor<'a>, p: &Preset) -> Result<Model<'a>, Error> {
    ModelT::build(&mut F32Cursor(c), p)
}

/// Build the int8 tree from a blob cursor.
///
/// # Errors
/// As [`ModelT::build`].
pub fn build_int8<'a>(c: &mut Cursor<'a>, p: &Preset) -> Result<QModel<'a>, Error> {
    ModelT::build(&mut Int8Cursor(c), p)
}

/// Validated f32 weights of the `tiny` preset.
#[derive(Clone, Copy, Debug)]
pub struct Weights<'a> {
    /// The weight tree.
    pub model: Model<'a>,
    /// The blob's checksum field (vocabularies record it).
    pub checksum: u32,
}

impl<'a> Weights<'a> {
    /// Validate an f32 weights blob of the `tiny` preset, once; zero-copy afterwards.
    ///
    /// # Errors
    /// The container errors of [`crate::blob::Blob::parse`]; [`Error::WrongPrecision`] for an
    /// int8 blob; [`Error::MissingTensor`], [`Error::WrongShape`], [`Error::WrongDtype`],
    /// [`Error::NonFiniteWeight`] for any tensor; [`Error::BadTensorEntry`] for tensors beyond
    /// the model's.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, Error> {
        use crate::blob::{Blob, Kind, Precision};
        use crate::preset::TINY;
        let blob = Blob::parse(bytes, Kind::Weights, TINY.id, TINY.shape_hash())?;
        if blob.precision() != Precision::F32 {
            return Err(Error::WrongPrecision);
        }
        let mut c = blob.cursor();
        let model = build_f32(&mut c, &TINY)?;
        if !c.at_end() {
            return Err(Error::BadTensorEntry);
        }
        Ok(Weights { model, checksum: blob.header.checksum })
    }
}

/// What [`tensor_list`] calls for every f32 tensor: its name and shape.
pub type Visit<'v> = dyn FnMut(Name<'_>, &[usize]) -> Result<(), Error> + 'v;

/// Visit every tensor of the f32 model, in order, as `(name, shape)` (host tools: the
/// converter writes them in this order).
///
/// # Errors
/// Whatever `visit` returns.
pub fn tensor_list(p: &Preset, visit: &mut Visit<'_>) -> Result<(), Error> {
    struct Rec<'r, 'v> {
        visit: &'r mut Visit<'v>,
    }
    impl Rec<'_, '_> {
        fn leaf(&mut self, name: Name<'_>, leaf: &str, shape: &[usize]) -> Result<(), Error> {
            with_leaf(name, leaf, |n| (self.visit)(n, shape))
        }
    }
    impl<'a> Source<'a, F32> for Rec<'_, '_> {
        fn conv(
            &mut self,
            name: Name<'_>,
            wshape: &[usize],
            cout: usize,
            l: Layer,
        ) -> Result<Conv<'a>, Error> {
            self.leaf(name, "weight", wshape)?;
            if l.bias {
                self.leaf(name, "bias", &[cout])?;
            }
            Ok(Conv::default())
        }
        fn to_f32(
            &mut self,
            name: Name<'_>,
            wshape: &[usize],
            cout: usize,
            l: Layer,
        ) -> Result<Conv<'a>, Error> {
            self.conv(name, wshape, cout, l)
        }
        fn lut(&mut self, _: Name<'_>, _: LutFn, _: u16, _: u16) -> Result<(), Error> {
            Ok(())
        }
        fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error> {
            (self.visit)(name, shape)?;
            Ok(&[])
        }
    }
    Model::build(&mut Rec { visit }, p).map(|_| ())
}
