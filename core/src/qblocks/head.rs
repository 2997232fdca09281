//! Block 9 in int8: the occupancy head, and the argmax the merge reads.

use super::unet::{aspp, conv3d};
use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv3d::Conv3d;
use crate::ops::conv_transpose3d::ConvTranspose3dX2;
use crate::ops::pointwise::Pointwise;
use crate::qops::conv_transpose3d::conv_transpose3d_x2_planes_q;
use crate::qops::pointwise::pointwise_q;
use crate::qops::Requant;
use crate::qtensor as qt;
use crate::schedule::Volume;
pub use crate::schedule::HEAD_UP_PLANES as UP_PLANES;
use crate::span::Span;
use crate::weights::QModel;

/// The buffers of the head's first phase (conv3x3x3 and ASPP-dw).
pub struct Buffers<'b> {
    /// `F x cube`: V3D, the input.
    pub v3d: QTensor<'b>,
    /// `F x cube`: the conv3x3x3.
    pub conv: &'b mut [i8],
    /// `F x cube`: the ASPP's output.
    pub aspp: &'b mut [i8],
    /// The ASPP's three temporaries, `F x cube`.
    pub temps: [&'b mut [i8]; 3],
}

/// The buffers of the head's second phase (the up conv and the 1x1, a slab at a time).
pub struct Tail<'b> {
    /// `F x cube`: the ASPP's output, the input.
    pub aspp: QTensor<'b>,
    /// `F/2 x` [`UP_PLANES`] `x 2Y x 2Z`: one slab of the up conv.
    pub up: &'b mut [i8],
    /// `classes x grid`: the logits (tensor [`qt::HEAD_LOGITS`]).
    pub logits: &'b mut [i8],
}

/// The first phase of the occupancy head on V3D (`level`: F channels over the cube): the
/// conv3x3x3 R and ASPP-dw, into `b.aspp`.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the plan's.
pub fn features<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    m: &QModel<'_>,
    level: Volume,
    b: Buffers<'_>,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let Buffers { v3d, conv, aspp: acc, temps } = b;
    let dense = (Conv3d::dense(c, c, size, [3, 3, 3]), true);
    conv3d(cx, &m.head_conv, dense, v3d, (&mut *conv, qt::HEAD_CONV))?;
    cx.report(qt::HEAD_CONV, conv);
    let conv = QTensor { data: conv, id: qt::HEAD_CONV };
    aspp(cx, &m.head_aspp, level, conv, &mut *acc, temps, qt::HEAD_ASPP)
}

/// The second phase: the transposed up conv R and the 1x1 to the occupancy classes, into the
/// logits (`classes x grid`, the grid the cube doubled on every axis), [`UP_PLANES`] output x
/// planes at a time: the up conv's output is never stored whole (the 1x1 reads one voxel).
/// The up conv is reported a slab and a channel at a time, the logits whole.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the plan's.
pub fn logits<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    m: &QModel<'_>,
    level: Volume,
    classes: usize,
    b: Tail<'_>,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let Tail { aspp: acc, up: hu, logits } = b;
    let shape = ConvTranspose3dX2 { cin: c, cout: c / 2, size };
    let [ox, oy, oz] = shape.out_size();
    let (plane, grid) = (oy * oz, ox * oy * oz);
    if plane == 0 || shape.cout == 0 {
        return Err(Error::Internal);
    }
    let (up_k, cls_k) = (&m.head_up, &m.head_cls);
    let x = acc.data.head(c * level.voxels())?;
    let logits = logits.head_mut(classes * grid)?;
    let (up_rq, zu) = (cx.requant(up_k, qt::HEAD_UP, true), cx.zero(qt::HEAD_UP));
    let cls_rq = cx.requant(cls_k, qt::HEAD_LOGITS, false);
    let mut x0 = 0;
    while x0 < ox {
        let planes = x0..(x0 + UP_PLANES).min(ox);
        // (At least one plane: `max` lets the compiler see it.)
        let n = (planes.len() * plane).max(1);
        let slab = hu.head_mut(shape.cout * n)?;
        conv_transpose3d_x2_planes_q(
            shape,
            x,
            cx.zero(acc.id),
            up_k.w,
            up_k.bias,
            up_rq,
            (planes.clone(), &mut *slab),
        );
        for ch in slab.chunks_exact(n) {
            cx.report(qt::HEAD_UP, ch);
        }
        // The 1x1 one class (one row of its weights) at a time: each class's logits of the
        // slab are contiguous in the channel-first output.
        let rows =
            cls_k.w.chunks_exact(shape.cout).zip(cls_k.bias).zip(cls_rq.mult.chunks_exact(2));
        for (o, ((w, b), mult)) in rows.enumerate().take(classes) {
            let out = logits.span_mut(o * grid + planes.start * plane, n)?;
            let rq = Requant { mult, ..cls_rq };
            let one = Pointwise { cin: shape.cout, cout: 1, n };
            pointwise_q(one, slab, zu, w, core::slice::from_ref(b), rq, out);
        }
        x0 = planes.end;
    }
    cx.report(qt::HEAD_LOGITS, logits);
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::qblocks::decoder::tests::Layer;
    use crate::qblocks::tests::{Record, Table};
    use crate::qops::testutil::Rng;
    use crate::qops::QParams;
    use crate::schedule::vox;
    use crate::weights::AsppT;
    use std::vec;
    use std::vec::Vec;

    /// Naive dense 3x3x3 of `k` (`[cout, cin, 3, 3, 3]`) on `x` (`cin x X x Y x Z`, z fastest,
    /// zero point `zx`), stride 1, taps outside the volume skipped (real zeros).
    pub(crate) fn conv333(
        k: &Layer,
        x: &[i8],
        zx: i32,
        (cin, size): (usize, [usize; 3]),
        (zy, relu): (i32, bool),
    ) -> Vec<i8> {
        let ([sx, sy, sz], n, cout) = (size, vox(size), k.bias.len());
        assert_eq!((x.len(), k.w.len()), (cin * n, cout * cin * 27), "naive 3x3x3 shapes");
        let inside = |i: usize, t: usize, s: usize| (i + t).checked_sub(1).filter(|&p| p < s);
        let mut y = vec![0i8; cout * n];
        for o in 0..cout {
            for (ix, iy, iz) in
                (0..sx).flat_map(|a| (0..sy).flat_map(move |b| (0..sz).map(move |c| (a, b, c))))
            {
                let mut sum = 0i64;
                for c in 0..cin {
                    for t in 0..27 {
                        let (tx, ty, tz) = (t / 9, t / 3 % 3, t % 3);
                        let (Some(px), Some(py), Some(pz)) =
                            (inside(ix, tx, sx), inside(iy, ty, sy), inside(iz, tz, sz))
                        else {
                            continue;
                        };
                        let q = i64::from(x[c * n + (px * sy + py) * sz + pz]) - i64::from(zx);
                        sum += q * i64::from(k.w[(o * cin + c) * 27 + t]);
                    }
                }
                y[o * n + (ix * sy + iy) * sz + iz] = k.out(o, sum, zy, relu);
            }
        }
        y
    }

    /// The head's four layers of `c` channels and `classes` logits.
    struct HeadLayers {
        conv: Layer,
        aspp: [[Layer; 4]; 3],
        up: Layer,
        cls: Layer,
    }

    impl HeadLayers {
        fn random(rng: &mut Rng, c: usize, classes: usize) -> Self {
            let conv = Layer::random(rng, c, 27 * c);
            let mut branch = || {
                [(c, 27), (c, c), (c, 27), (c, c)]
                    .map(|(cout, taps)| Layer::random(rng, cout, taps))
            };
            let aspp = [branch(), branch(), branch()];
            // The transposed conv: `cin x cout x 27` weights, one multiplier per output.
            let up = Layer::random(rng, c / 2, 27 * c);
            let cls = Layer::random(rng, classes, c / 2);
            Self { conv, aspp, up, cls }
        }

        fn model(&self) -> QModel<'_> {
            QModel {
                head_conv: self.conv.conv(),
                head_aspp: AsppT {
                    branch: self.aspp.each_ref().map(|b| b.each_ref().map(Layer::conv)),
                },
                head_up: self.up.conv(),
                head_cls: self.cls.conv(),
                ..QModel::default()
            }
        }
    }

    /// The head's buffers (filled with 0x55), `short` of them one element short (1 to 4: the
    /// conv, the ASPP's, the up conv's, the logits; 0 none).
    struct HeadBuffers {
        conv: Vec<i8>,
        acc: Vec<i8>,
        temps: [Vec<i8>; 3],
        up: Vec<i8>,
        logits: Vec<i8>,
    }

    impl HeadBuffers {
        fn new(Volume { c, size }: Volume, classes: usize, short: usize) -> Self {
            let n = vox(size);
            let cut = |k: usize, len: usize| vec![0x55; len - usize::from(k == short)];
            Self {
                conv: cut(1, c * n),
                acc: cut(2, c * n),
                temps: [0; 3].map(|_| vec![0x55; c * n]),
                up: cut(3, c / 2 * UP_PLANES.min(2 * size[0]) * 4 * size[1] * size[2]),
                logits: cut(4, classes * 8 * n),
            }
        }

        fn run(
            &mut self,
            cx: &mut QContext<'_, '_, Record>,
            m: &QModel<'_>,
            (level, classes): (Volume, usize),
            x: &[i8],
        ) -> Result<(), Error> {
            let [ta, tb, tc] = &mut self.temps;
            let b = Buffers {
                v3d: QTensor { data: x, id: qt::V3D },
                conv: &mut self.conv,
                aspp: &mut self.acc,
                temps: [ta, tb, tc],
            };
            features(cx, m, level, b)?;
            let aspp = QTensor { data: &self.acc, id: qt::HEAD_ASPP + qt::aspp::SUM };
            let b = Tail { aspp, up: &mut self.up, logits: &mut self.logits };
            logits(cx, m, level, classes, b)
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn occupancy_runs_the_four_stages_in_order_on_the_cube() {
        let mut rng = Rng::new(901);
        for case in 0..6 {
            let (c, classes) = (2 * rng.range(1, 4), rng.range(1, 6));
            // Up to 12 output x planes: more than one slab of the up conv.
            let size = [rng.range(1, 7), rng.range(1, 4), rng.range(1, 3)];
            let level = Volume { c, size };
            let n = vox(size);
            let layers = HeadLayers::random(&mut rng, c, classes);
            let table = Table::random(&mut rng, usize::from(qt::HEAD_LOGITS) + 1);
            let x = rng.i8s(c * n);
            let mut b = HeadBuffers::new(level, classes, 0);
            let mut obs = Record::default();
            let mut cx = QContext::new(table.view(), &mut obs);
            let q: Vec<QParams> = (0..=qt::HEAD_LOGITS).map(|id| cx.params(id)).collect();
            let z = |id: u16| q[usize::from(id)].zero;
            let (zx, zc, zu, zl) =
                (z(qt::V3D), z(qt::HEAD_CONV), z(qt::HEAD_UP), z(qt::HEAD_LOGITS));
            b.run(&mut cx, &layers.model(), (level, classes), &x).expect("buffers of the level");
            let want_conv = conv333(&layers.conv, &x, zx, (c, size), (zc, true));
            assert_eq!(b.conv, want_conv, "case {case}: the conv3x3x3 R");
            // The up conv, reported a slab of planes and a channel at a time, in order.
            let plane = 4 * size[1] * size[2];
            let ups: Vec<&Vec<i8>> =
                obs.tensors.iter().filter(|t| t.0 == qt::HEAD_UP).map(|t| &t.1).collect();
            let slabs = (2 * size[0]).div_ceil(UP_PLANES);
            assert_eq!(ups.len(), slabs * c / 2, "case {case}: one slice per slab and channel");
            let mut up = vec![0i8; c / 2 * 8 * n];
            for (k, slice) in ups.iter().enumerate() {
                let (slab, ch) = (k / (c / 2), k % (c / 2));
                let at = (ch * 2 * size[0] + slab * UP_PLANES) * plane;
                up[at..at + slice.len()].copy_from_slice(slice);
            }
            let mut want_up = vec![0i8; up.len()];
            let shape = ConvTranspose3dX2 { cin: c, cout: c / 2, size };
            let k = &layers.up;
            let za = z(qt::HEAD_ASPP + qt::aspp::SUM);
            let rq = Requant { mult: &k.rq, zero: zu, relu: true };
            crate::qops::conv_transpose3d::conv_transpose3d_x2_q(
                shape,
                &b.acc,
                za,
                &k.w,
                &k.bias,
                rq,
                &mut want_up,
            );
            assert_eq!(up, want_up, "case {case}: the up conv R");
            let want_logits = layers.cls.pw(&up, zu, 8 * n, (zl, false));
            assert_eq!(b.logits, want_logits, "case {case}: the classifier on the up conv");
            // Every head tensor in id order (which is the schedule's), the buffers as they
            // were left.
            let mut ids: Vec<u16> = obs.tensors.iter().map(|t| t.0).collect();
            ids.dedup();
            assert_eq!(ids, (qt::HEAD_CONV..=qt::HEAD_LOGITS).collect::<Vec<u16>>(), "case {case}");
            let last = obs.tensors.len() - 1;
            assert_eq!(obs.tensors[0].1, b.conv, "case {case}");
            assert_eq!(obs.tensors[last - 1 - ups.len()].1, b.acc, "case {case}: the ASPP's sum");
            assert_eq!(obs.tensors[last].1, b.logits, "case {case}");
            assert!(obs.tensors.iter().all(|t| t.2 == q[usize::from(t.0)]), "case {case}");
        }
    }

    #[test]
    fn occupancy_rejects_buffers_shorter_than_the_level() {
        let mut rng = Rng::new(902);
        let (classes, level) = (3, Volume { c: 2, size: [2, 1, 1] });
        let layers = HeadLayers::random(&mut rng, level.c, classes);
        let table = Table::random(&mut rng, usize::from(qt::HEAD_LOGITS) + 1);
        let x = rng.i8s(level.len());
        let mut obs = Record::default();
        let mut cx = QContext::new(table.view(), &mut obs);
        for short in 0..5 {
            let mut b = HeadBuffers::new(level, classes, short);
            let want = if short == 0 { Ok(()) } else { Err(Error::Internal) };
            let got = b.run(&mut cx, &layers.model(), (level, classes), &x);
            assert_eq!(got, want, "buffer {short} short");
        }
    }
}
