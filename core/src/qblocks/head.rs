//! Block 9 in int8: the occupancy head, and the argmax the merge reads.

use super::unet::{aspp, conv3d, pw, up};
use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv3d::Conv3d;
use crate::ops::conv_transpose3d::ConvTranspose3dX2;
use crate::ops::pointwise::Pointwise;
use crate::qtensor as qt;
use crate::schedule::Volume;
use crate::weights::QModel;

/// The head's buffers.
pub struct Buffers<'b> {
    /// `F x cube`: V3D, the input.
    pub v3d: QTensor<'b>,
    /// `F x cube`: the conv3x3x3.
    pub conv: &'b mut [i8],
    /// `F x cube`: the ASPP's output.
    pub aspp: &'b mut [i8],
    /// The ASPP's three temporaries, `F x cube`.
    pub temps: [&'b mut [i8]; 3],
    /// `F/2 x grid`: the up conv.
    pub up: &'b mut [i8],
    /// `classes x grid`: the logits (tensor [`qt::HEAD_LOGITS`]).
    pub logits: &'b mut [i8],
}

/// The occupancy logits of V3D (`level`: F channels over the cube); the grid is the cube
/// doubled on every axis.
///
/// # Errors
/// [`Error::Internal`] for buffers shorter than the plan's.
pub fn occupancy<O: Observer>(
    cx: &mut QContext<'_, '_, O>,
    m: &QModel<'_>,
    level: Volume,
    classes: usize,
    b: Buffers<'_>,
) -> Result<(), Error> {
    let Volume { c, size } = level;
    let Buffers { v3d, conv, aspp: acc, temps, up: hu, logits } = b;
    let dense = (Conv3d::dense(c, c, size, [3, 3, 3]), true);
    conv3d(cx, &m.head_conv, dense, v3d, (&mut *conv, qt::HEAD_CONV))?;
    cx.report(qt::HEAD_CONV, conv);
    let conv = QTensor { data: conv, id: qt::HEAD_CONV };
    aspp(cx, &m.head_aspp, level, conv, &mut *acc, temps, qt::HEAD_ASPP)?;
    let shape = ConvTranspose3dX2 { cin: c, cout: c / 2, size };
    let acc = QTensor { data: acc, id: qt::HEAD_ASPP + qt::aspp::SUM };
    up(cx, &m.head_up, shape, acc, (&mut *hu, qt::HEAD_UP))?;
    let cls = (Pointwise { cin: c / 2, cout: classes, n: 8 * level.voxels() }, false);
    let hu = QTensor { data: hu, id: qt::HEAD_UP };
    pw(cx, &m.head_cls, cls, hu, (&mut *logits, qt::HEAD_LOGITS))?;
    cx.report(qt::HEAD_LOGITS, logits);
    Ok(())
}

/// The occupancy head on a tiny cube: its first conv against a naive dense 3x3x3 R, its
/// classifier against a naive 1x1 of the up conv it reported, every tensor reported once in
/// schedule order; and the naive dense 3x3x3 the OCA tests share.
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
                up: cut(3, c / 2 * 8 * n),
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
                up: &mut self.up,
                logits: &mut self.logits,
            };
            occupancy(cx, m, level, classes, b)
        }
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn occupancy_runs_the_four_stages_in_order_on_the_cube() {
        let mut rng = Rng::new(901);
        for case in 0..6 {
            let (c, classes) = (2 * rng.range(1, 4), rng.range(1, 6));
            let size = [rng.range(1, 4), rng.range(1, 4), rng.range(1, 3)];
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
            let want_logits = layers.cls.pw(&b.up, zu, 8 * n, (zl, false));
            assert_eq!(b.logits, want_logits, "case {case}: the classifier on the up conv");
            // Every head tensor once, in id order (which is the schedule's), the buffers as
            // they were left.
            let ids: Vec<u16> = obs.tensors.iter().map(|t| t.0).collect();
            assert_eq!(ids, (qt::HEAD_CONV..=qt::HEAD_LOGITS).collect::<Vec<u16>>(), "case {case}");
            let last = obs.tensors.len() - 1;
            assert_eq!(obs.tensors[0].1, b.conv, "case {case}");
            assert_eq!(obs.tensors[last - 2].1, b.acc, "case {case}: the ASPP's sum");
            assert_eq!(obs.tensors[last - 1].1, b.up, "case {case}");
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
