//! The model's weights: a tree of zero-copy `&[f32]` views, built once from the blob by walking
//! its tensor table in forward order (`docs/FORMAT.md`, `docs/TENSORS.md`).
//!
//! The tree is built through a [`Source`], so the same code that parses a blob also tells the
//! host converter which tensors to write, in which order and shape
//! ([`tensor_list`] for host tools). After [`Weights::parse`] every accessor is a field read.

use crate::blob::{Blob, Cursor, Dtype, Kind, Name, Part, Precision};
use crate::error::Error;
use crate::preset::{Preset, TINY};

/// Where the tree builder gets its tensors: a blob (the core) or a recorder (host tools).
pub trait Source<'a> {
    /// The next f32 tensor, which must be called `name` and have `shape`.
    ///
    /// # Errors
    /// [`Error::MissingTensor`], [`Error::WrongShape`], [`Error::WrongDtype`],
    /// [`Error::NonFiniteWeight`], [`Error::Misaligned`].
    fn take(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error>;
}

impl<'a> Source<'a> for Cursor<'a> {
    fn take(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error> {
        let data = Cursor::take(self, name, Dtype::F32, shape)?.f32s()?;
        if data.iter().any(|x| !x.is_finite()) {
            return Err(Error::NonFiniteWeight);
        }
        Ok(data)
    }
}

/// A conv or linear layer with a bias.
#[derive(Clone, Copy, Debug, Default)]
pub struct Conv<'a> {
    /// Weight, PyTorch layout.
    pub w: &'a [f32],
    /// Bias.
    pub b: &'a [f32],
}

/// A LayerNorm's affine parameters.
#[derive(Clone, Copy, Debug, Default)]
pub struct Norm<'a> {
    /// Scale.
    pub gamma: &'a [f32],
    /// Shift.
    pub beta: &'a [f32],
}

/// The selective-scan part of a P-SMamba block (SPEC section 4).
#[derive(Clone, Copy, Debug, Default)]
pub struct Ssm<'a> {
    /// `in_proj`, `2D x C`, no bias.
    pub in_proj: &'a [f32],
    /// Depthwise 3x3 on `a`, with bias.
    pub conv: Conv<'a>,
    /// `x_proj`, `(r + 2) x D`, no bias.
    pub x_proj: &'a [f32],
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
    pub out_proj: &'a [f32],
}

/// One P-SMamba block.
#[derive(Clone, Copy, Debug, Default)]
pub struct PsmBlock<'a> {
    /// First depthwise 3x3 (with bias).
    pub dw1: Conv<'a>,
    /// LayerNorm before the SSM.
    pub ln1: Norm<'a>,
    /// The SSM.
    pub ssm: Ssm<'a>,
    /// Second depthwise 3x3.
    pub dw2: Conv<'a>,
    /// LayerNorm before the MLP.
    pub ln2: Norm<'a>,
    /// MLP `C -> 4C`.
    pub fc1: Conv<'a>,
    /// MLP `4C -> C`.
    pub fc2: Conv<'a>,
}

/// MonoScene's Bottleneck3D, stride 1.
#[derive(Clone, Copy, Debug, Default)]
pub struct Bottleneck<'a> {
    /// 1x1 `c -> c/4`.
    pub conv1: Conv<'a>,
    /// (1,1,3) along z.
    pub conv_z: Conv<'a>,
    /// (1,3,1) along y.
    pub conv_y: Conv<'a>,
    /// (3,1,1) along x.
    pub conv_x: Conv<'a>,
    /// 1x1 `c/4 -> c`.
    pub conv5: Conv<'a>,
}

/// The strided Bottleneck3D `Down(c -> 2c)` with its AvgPool shortcuts.
#[derive(Clone, Copy, Debug, Default)]
pub struct Down<'a> {
    /// 1x1 `c -> c/4`.
    pub conv1: Conv<'a>,
    /// (1,1,3) stride (1,1,2).
    pub conv_z: Conv<'a>,
    /// 1x1 after AvgPool (1,2,1) of `o2`.
    pub sc2: Conv<'a>,
    /// (1,3,1) stride (1,2,1).
    pub conv_y: Conv<'a>,
    /// 1x1 after AvgPool (2,1,1) of `s2`.
    pub sc3: Conv<'a>,
    /// 1x1 after AvgPool (2,1,1) of `o3`.
    pub sc4: Conv<'a>,
    /// (3,1,1) stride (2,1,1).
    pub conv_x: Conv<'a>,
    /// 1x1 `c -> 2c` after AvgPool3d(2) of the input.
    pub sc_res: Conv<'a>,
    /// 1x1 `c/4 -> 2c`.
    pub conv5: Conv<'a>,
}

/// ASPP-dw with dilations 1, 2, 3: per branch `[dw1, pw1, dw2, pw2]`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Aspp<'a> {
    /// Branches for dilation 1, 2, 3.
    pub branch: [[Conv<'a>; 4]; 3],
}

/// Occupancy Cost Aggregation (SPEC section 6).
#[derive(Clone, Copy, Debug, Default)]
pub struct Oca<'a> {
    /// `gs = R(1x1(V3D -> 8))`.
    pub gs: Conv<'a>,
    /// Conv3d(1 -> d_o, k3) on each class slice.
    pub embed: Conv<'a>,
    /// 1x1 `[x; gs] -> d_o`.
    pub fuse: Conv<'a>,
    /// ASPP-dw(d_o).
    pub aspp: Aspp<'a>,
    /// Text guidance `512 -> 8` (host only: folded into the vocabulary).
    pub guidance: Conv<'a>,
    /// LayerNorm before q, k, v.
    pub ln1: Norm<'a>,
    /// q projection, `d_o x (d_o + 8)`.
    pub q: Conv<'a>,
    /// k projection.
    pub k: Conv<'a>,
    /// v projection, `d_o x d_o`.
    pub v: Conv<'a>,
    /// LayerNorm before the MLP.
    pub ln2: Norm<'a>,
    /// MLP `d_o -> 2 d_o`.
    pub fc1: Conv<'a>,
    /// MLP `2 d_o -> d_o`.
    pub fc2: Conv<'a>,
    /// Conv3d(d_o -> 1, k3) per class.
    pub head: Conv<'a>,
}

/// Every weight of O3N-tiny, in forward order.
#[derive(Clone, Copy, Debug, Default)]
pub struct Model<'a> {
    /// Encoder stages, `[conv s2, conv]` each.
    pub enc: [[Conv<'a>; 2]; 4],
    /// Decoder steps to 1/8, 1/4, 1/2, two convs each.
    pub dec: [[Conv<'a>; 2]; 3],
    /// Linear 1x1 heads at 1/2, 1/4, 1/8.
    pub heads: [Conv<'a>; 3],
    /// Cylinder Z collapse `128 -> 16`.
    pub collapse: Conv<'a>,
    /// P-SMamba stage 1.
    pub psm1: [PsmBlock<'a>; 2],
    /// Polar down: pw1, dw (s2), pw2.
    pub pdown: [Conv<'a>; 3],
    /// P-SMamba stage 2.
    pub psm2: [PsmBlock<'a>; 4],
    /// Voxelise 1x1s to l2 and l3.
    pub vox: [Conv<'a>; 2],
    /// UNet Process at level 1.
    pub p1: [Bottleneck<'a>; 3],
    /// UNet Down 1 -> 2.
    pub d1: Down<'a>,
    /// UNet Process at level 2.
    pub p2: [Bottleneck<'a>; 3],
    /// UNet Down 2 -> 3.
    pub d2: Down<'a>,
    /// ConvTranspose3d 64 -> 32.
    pub up2: Conv<'a>,
    /// ConvTranspose3d 32 -> 16.
    pub up1: Conv<'a>,
    /// Occupancy head conv3x3x3.
    pub head_conv: Conv<'a>,
    /// Occupancy head ASPP.
    pub head_aspp: Aspp<'a>,
    /// Occupancy head ConvTranspose3d 16 -> 8.
    pub head_up: Conv<'a>,
    /// Occupancy head 1x1 8 -> 5.
    pub head_cls: Conv<'a>,
    /// Distiller 1x1s to the hidden h.
    pub dist: [Conv<'a>; 3],
    /// Distiller's last layer `32 -> 512` (host only: folded into the vocabulary).
    pub dist_out: Conv<'a>,
    /// NMA prototypes, 6 x 512 (host only).
    pub prototypes: &'a [f32],
    /// OCA.
    pub oca: Oca<'a>,
}

/// Builds tensor names from a prefix without allocating.
struct B<'s, 'a, S: Source<'a>> {
    src: &'s mut S,
    _p: core::marker::PhantomData<&'a ()>,
}

const MAX_PARTS: usize = 6;

impl<'a, S: Source<'a>> B<'_, 'a, S> {
    fn t(&mut self, prefix: &[Part<'_>], leaf: &str, shape: &[usize]) -> Result<&'a [f32], Error> {
        let mut parts = [Part::Text(""); MAX_PARTS];
        let n = prefix.len().min(MAX_PARTS - 1);
        parts[..n].copy_from_slice(&prefix[..n]);
        parts[n] = Part::Text(leaf);
        self.src.take(Name { parts: &parts[..=n] }, shape)
    }

    /// `{prefix}.weight` of `wshape` and `{prefix}.bias` of `cout`.
    fn conv(
        &mut self,
        prefix: &[Part<'_>],
        wshape: &[usize],
        cout: usize,
    ) -> Result<Conv<'a>, Error> {
        Ok(Conv { w: self.t(prefix, "weight", wshape)?, b: self.t(prefix, "bias", &[cout])? })
    }

    fn norm(&mut self, prefix: &[Part<'_>], c: usize) -> Result<Norm<'a>, Error> {
        Ok(Norm { gamma: self.t(prefix, "weight", &[c])?, beta: self.t(prefix, "bias", &[c])? })
    }

    fn psm(&mut self, stage: &str, i: usize, c: usize) -> Result<PsmBlock<'a>, Error> {
        use Part::{Index as I, Text as T};
        let d = 2 * c;
        let r = c.div_ceil(16);
        let p = |leaf: &'static str| [T(stage), I(i), T(leaf)];
        let s = |leaf: &'static str| [T(stage), I(i), T("ssm"), T(leaf)];
        let dw1 = self.conv(&p("dw1"), &[c, 1, 3, 3], c)?;
        let ln1 = self.norm(&p("ln1"), c)?;
        let in_proj = self.t(&s("in_proj"), "weight", &[2 * d, c])?;
        let conv = self.conv(&s("conv"), &[d, 1, 3, 3], d)?;
        let x_proj = self.t(&s("x_proj"), "weight", &[r + 2, d])?;
        let dt_w = self.t(&s("dt_proj"), "weight", &[d, r])?;
        let dt_b = self.t(&s("dt_proj"), "bias", &[d])?;
        let a_log = self.t(&[T(stage), I(i), T("ssm")], "A_log", &[d, 1])?;
        let dskip = self.t(&[T(stage), I(i), T("ssm")], "D", &[d])?;
        let mut fuse: [&'a [f32]; 3] = [&[]; 3];
        for (f, name) in fuse.iter_mut().zip(["fuse1", "fuse3", "fuse5"]) {
            *f = self.t(&s(name), "weight", &[d, 1, 3, 3])?;
        }
        let out_norm = self.norm(&s("out_norm"), d)?;
        let out_proj = self.t(&s("out_proj"), "weight", &[c, d])?;
        let ssm =
            Ssm { in_proj, conv, x_proj, dt_w, dt_b, a_log, d: dskip, fuse, out_norm, out_proj };
        let dw2 = self.conv(&p("dw2"), &[c, 1, 3, 3], c)?;
        let ln2 = self.norm(&p("ln2"), c)?;
        let fc1 = self.conv(&[T(stage), I(i), T("mlp"), T("fc1")], &[4 * c, c], 4 * c)?;
        let fc2 = self.conv(&[T(stage), I(i), T("mlp"), T("fc2")], &[c, 4 * c], c)?;
        Ok(PsmBlock { dw1, ln1, ssm, dw2, ln2, fc1, fc2 })
    }

    fn pw3(&mut self, prefix: &[Part<'_>], cin: usize, cout: usize) -> Result<Conv<'a>, Error> {
        self.conv(prefix, &[cout, cin, 1, 1, 1], cout)
    }

    fn axis(&mut self, prefix: &[Part<'_>], c: usize, axis: usize) -> Result<Conv<'a>, Error> {
        let mut k = [c, c, 1, 1, 1];
        k[2 + axis] = 3;
        self.conv(prefix, &k, c)
    }

    fn bottleneck(&mut self, lvl: &str, i: usize, c: usize) -> Result<Bottleneck<'a>, Error> {
        use Part::{Index as I, Text as T};
        let q = c / 4;
        let p = |leaf: &'static str| [T("unet"), T(lvl), I(i), T(leaf)];
        Ok(Bottleneck {
            conv1: self.pw3(&p("conv1"), c, q)?,
            conv_z: self.axis(&p("conv_z"), q, 2)?,
            conv_y: self.axis(&p("conv_y"), q, 1)?,
            conv_x: self.axis(&p("conv_x"), q, 0)?,
            conv5: self.pw3(&p("conv5"), q, c)?,
        })
    }

    fn down(&mut self, lvl: &str, c: usize) -> Result<Down<'a>, Error> {
        use Part::Text as T;
        let q = c / 4;
        let p = |leaf: &'static str| [T("unet"), T(lvl), T(leaf)];
        Ok(Down {
            conv1: self.pw3(&p("conv1"), c, q)?,
            conv_z: self.axis(&p("conv_z"), q, 2)?,
            sc2: self.pw3(&p("sc2"), q, q)?,
            conv_y: self.axis(&p("conv_y"), q, 1)?,
            sc3: self.pw3(&p("sc3"), q, q)?,
            sc4: self.pw3(&p("sc4"), q, q)?,
            conv_x: self.axis(&p("conv_x"), q, 0)?,
            sc_res: self.pw3(&p("sc_res"), c, 2 * c)?,
            conv5: self.pw3(&p("conv5"), q, 2 * c)?,
        })
    }

    fn aspp(&mut self, block: &str, c: usize) -> Result<Aspp<'a>, Error> {
        use Part::{Index as I, Text as T};
        let mut a = Aspp::default();
        for (bi, br) in a.branch.iter_mut().enumerate() {
            let d = bi + 1;
            let p = |leaf: &'static str| [T(block), T("aspp"), I(d), T(leaf)];
            br[0] = self.conv(&p("dw1"), &[c, 1, 3, 3, 3], c)?;
            br[1] = self.pw3(&p("pw1"), c, c)?;
            br[2] = self.conv(&p("dw2"), &[c, 1, 3, 3, 3], c)?;
            br[3] = self.pw3(&p("pw2"), c, c)?;
        }
        Ok(a)
    }
}

impl<'a> Model<'a> {
    /// Build the tree from `src`, taking every tensor in forward order.
    ///
    /// # Errors
    /// Whatever the source returns for a tensor that is missing, misnamed, mis-shaped, of
    /// another dtype or not finite.
    pub fn build<S: Source<'a>>(src: &mut S, p: &Preset) -> Result<Self, Error> {
        use Part::{Index as I, Text as T};
        let mut b = B { src, _p: core::marker::PhantomData };
        let mut m = Model::default();
        let mut cin = 3;
        for (i, stage) in m.enc.iter_mut().enumerate() {
            let c = p.enc[i];
            stage[0] = b.conv(&[T("enc"), I(i), I(0)], &[c, cin, 3, 3], c)?;
            stage[1] = b.conv(&[T("enc"), I(i), I(1)], &[c, c, 3, 3], c)?;
            cin = c;
        }
        let mut deep = p.enc[3];
        for (i, step) in m.dec.iter_mut().enumerate() {
            let c = p.enc[2 - i];
            step[0] = b.conv(&[T("dec"), I(i), I(0)], &[c, deep + c, 3, 3], c)?;
            step[1] = b.conv(&[T("dec"), I(i), I(1)], &[c, c, 3, 3], c)?;
            deep = c;
        }
        for (i, (h, name)) in m.heads.iter_mut().zip(["head_2", "head_4", "head_8"]).enumerate() {
            *h = b.conv(&[T("dec"), T(name)], &[p.f2d, p.enc[i], 1, 1], p.f2d)?;
        }
        m.collapse =
            b.conv(&[T("cyl"), T("collapse")], &[p.psm[0], p.f2d * p.cyl_z, 1, 1], p.psm[0])?;
        for (i, blk) in m.psm1.iter_mut().enumerate() {
            *blk = b.psm("psm1", i, p.psm[0])?;
        }
        let (c1, c2) = (p.psm[0], p.psm[1]);
        m.pdown[0] = b.conv(&[T("pdown"), T("pw1")], &[c1, c1, 1, 1], c1)?;
        m.pdown[1] = b.conv(&[T("pdown"), T("dw")], &[c1, 1, 3, 3], c1)?;
        m.pdown[2] = b.conv(&[T("pdown"), T("pw2")], &[c2, c1, 1, 1], c2)?;
        for (i, blk) in m.psm2.iter_mut().enumerate() {
            *blk = b.psm("psm2", i, c2)?;
        }
        let f = p.f3d;
        m.vox[0] = b.conv(&[T("vox1")], &[2 * f * 2, c1, 1, 1], 2 * f * 2)?;
        m.vox[1] = b.conv(&[T("vox2")], &[4 * f, c2, 1, 1], 4 * f)?;
        for (i, bn) in m.p1.iter_mut().enumerate() {
            *bn = b.bottleneck("p1", i, f)?;
        }
        m.d1 = b.down("d1", f)?;
        for (i, bn) in m.p2.iter_mut().enumerate() {
            *bn = b.bottleneck("p2", i, 2 * f)?;
        }
        m.d2 = b.down("d2", 2 * f)?;
        m.up2 = b.conv(&[T("unet"), T("up2")], &[4 * f, 2 * f, 3, 3, 3], 2 * f)?;
        m.up1 = b.conv(&[T("unet"), T("up1")], &[2 * f, f, 3, 3, 3], f)?;
        m.head_conv = b.conv(&[T("head"), T("conv")], &[f, f, 3, 3, 3], f)?;
        m.head_aspp = b.aspp("head", f)?;
        m.head_up = b.conv(&[T("head"), T("up")], &[f, f / 2, 3, 3, 3], f / 2)?;
        m.head_cls = b.pw3(&[T("head"), T("cls")], f / 2, p.occ_classes)?;
        let h = p.dist_hidden;
        m.dist[0] = b.pw3(&[T("dist"), I(0)], f, h)?;
        m.dist[1] = b.pw3(&[T("dist"), I(1)], h, h)?;
        m.dist[2] = b.pw3(&[T("dist"), I(2)], h, h)?;
        m.dist_out = b.pw3(&[T("dist"), I(3)], h, p.emb)?;
        m.prototypes = b.t(&[T("nma")], "prototypes", &[6, p.emb])?;
        let d = p.d_o;
        m.oca.gs = b.pw3(&[T("oca"), T("gs")], f, 8)?;
        m.oca.embed = b.conv(&[T("oca"), T("embed")], &[d, 1, 3, 3, 3], d)?;
        m.oca.fuse = b.pw3(&[T("oca"), T("fuse")], d + 8, d)?;
        m.oca.aspp = b.aspp("oca", d)?;
        m.oca.guidance = b.conv(&[T("oca"), T("guidance")], &[8, p.emb], 8)?;
        m.oca.ln1 = b.norm(&[T("oca"), T("ln1")], d)?;
        m.oca.q = b.conv(&[T("oca"), T("q")], &[d, d + 8], d)?;
        m.oca.k = b.conv(&[T("oca"), T("k")], &[d, d + 8], d)?;
        m.oca.v = b.conv(&[T("oca"), T("v")], &[d, d], d)?;
        m.oca.ln2 = b.norm(&[T("oca"), T("ln2")], d)?;
        m.oca.fc1 = b.conv(&[T("oca"), T("mlp"), T("fc1")], &[2 * d, d], 2 * d)?;
        m.oca.fc2 = b.conv(&[T("oca"), T("mlp"), T("fc2")], &[d, 2 * d], d)?;
        m.oca.head = b.conv(&[T("oca"), T("head")], &[1, d, 3, 3, 3], 1)?;
        Ok(m)
    }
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
    /// The container errors of [`Blob::parse`]; [`Error::WrongPrecision`] for an int8 blob;
    /// [`Error::MissingTensor`], [`Error::WrongShape`], [`Error::WrongDtype`],
    /// [`Error::NonFiniteWeight`] for any tensor; [`Error::BadTensorEntry`] for tensors beyond
    /// the model's.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, Error> {
        let blob = Blob::parse(bytes, Kind::Weights, TINY.id, TINY.shape_hash())?;
        if blob.precision() != Precision::F32 {
            return Err(Error::WrongPrecision);
        }
        let mut c = blob.cursor();
        let model = Model::build(&mut c, &TINY)?;
        if !c.at_end() {
            return Err(Error::BadTensorEntry);
        }
        Ok(Weights { model, checksum: blob.header.checksum })
    }
}

/// What [`tensor_list`] calls for every tensor: its name and shape.
pub type Visit<'v> = dyn FnMut(Name<'_>, &[usize]) -> Result<(), Error> + 'v;

/// Visit every tensor the model takes, in order, as `(name, shape)` (host tools: the converter
/// writes them in this order).
///
/// # Errors
/// Whatever `visit` returns.
pub fn tensor_list(p: &Preset, visit: &mut Visit<'_>) -> Result<(), Error> {
    struct Rec<'v> {
        visit: &'v mut Visit<'v>,
    }
    impl<'a> Source<'a> for Rec<'_> {
        fn take(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], Error> {
            (self.visit)(name, shape)?;
            Ok(&[])
        }
    }
    Model::build(&mut Rec { visit }, p).map(|_| ())
}
