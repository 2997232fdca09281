//! Block 0 (the input tables) and block 1 (the 2D encoder) in int8.

use super::{QContext, QTensor};
use crate::error::Error;
use crate::observer::Observer;
use crate::ops::conv2d::Conv2dErp;
use crate::qops::conv2d::conv2d_erp_q;
use crate::span::Span;
use crate::weights::QConv;

/// `x[c, y, x] = table_c[rgb[y, x, c]]`: the normalisation and its quantisation in one table
/// per channel (`tables`: `3 x 256`).
///
/// # Shapes
/// `rgb`: `h x w x 3` (u8, row-major); `out`: `3 x h x w`.
///
/// # Errors
/// [`Error::Internal`] for tables of the wrong length (the blob's parse rules it out).
pub fn normalise(tables: &[i8], rgb: &[u8], out: &mut [i8]) -> Result<(), Error> {
    let n = out.len() / 3;
    for (c, plane) in out.chunks_exact_mut(n.max(1)).take(3).enumerate() {
        let table = super::lut(tables.span(c * 256, 256)?)?;
        for (o, px) in plane.iter_mut().zip(rgb.chunks_exact(3)) {
            *o = px.get(c).map_or(0, |&b| table[usize::from(b)]);
        }
    }
    Ok(())
}

/// One conv3x3 R of the encoder, writing tensor `out_id`.
///
/// # Shapes
/// `x`: `cin x h x w`; `out`: `cout x h/stride x w/stride`.
pub fn conv<O: Observer>(
    cx: &QContext<'_, '_, O>,
    k: &QConv<'_>,
    shape: Conv2dErp,
    x: QTensor<'_>,
    out: &mut [i8],
    out_id: u16,
) {
    conv2d_erp_q(shape, x.data, cx.zero(x.id), k.w, k.bias, cx.requant(k, out_id, true), out);
}

/// The input tables against a naive per-pixel lookup, and the encoder conv against a naive
/// ERP 3x3 (zero rows, circular columns) with the reference output stage.
#[cfg(test)]
mod tests {
    use super::*;
    use crate::qblocks::tests::{biases, multipliers, pairs, ref_output, Record, Table};
    use crate::qops::testutil::Rng;
    use std::vec;
    use std::vec::Vec;

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn normalise_looks_each_channel_up_in_its_table() {
        let mut rng = Rng::new(101);
        for case in 0..50 {
            let (h, w) = (rng.range(1, 6), rng.range(1, 9));
            let tables = rng.i8s(3 * 256);
            let rgb: Vec<u8> = (0..h * w * 3).map(|_| rng.next_u64() as u8).collect();
            let mut got = vec![0x55; 3 * h * w];
            normalise(&tables, &rgb, &mut got).expect("tables of 768");
            for c in 0..3 {
                for y in 0..h {
                    for x in 0..w {
                        let b = rgb[(y * w + x) * 3 + c];
                        let want = tables[c * 256 + usize::from(b)];
                        assert_eq!(
                            got[(c * h + y) * w + x],
                            want,
                            "case {case}: c {c} y {y} x {x}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn normalise_by_hand_and_short_tables() {
        // Table c maps byte b to b - 100 c (wrapping): the planes must not be mixed up.
        let tables: Vec<i8> = (0..768i32).map(|i| (i % 256 - 100 * (i / 256)) as i8).collect();
        let rgb = [0, 1, 2, 255, 254, 253];
        let mut out = [0i8; 6];
        normalise(&tables, &rgb, &mut out).unwrap();
        // Planes c0, c1, c2 of pixels (0, 1, 2) and (255, 254, 253): 255 -> -1, 154 -> -102,
        // -198 -> 58, 53 -> 53 as i8.
        assert_eq!(out, [0, -1, -99, -102, 58, 53]);
        assert_eq!(normalise(&tables[..767], &rgb, &mut out), Err(Error::Internal));
    }

    /// Naive ERP 3x3: `sum (x[c, s i + kh - 1, (s j + kw - 1) mod w] - zx) w[o, c, kh, kw]`
    /// over the rows inside the image.
    fn erp_sums(s: Conv2dErp, x: &[i8], zx: i32, k: &[i8]) -> Vec<i64> {
        let (oh, ow) = (s.h / s.stride, s.w / s.stride);
        let mut out = vec![0i64; s.cout * oh * ow];
        for o in 0..s.cout {
            for i in 0..oh {
                for j in 0..ow {
                    let mut acc = 0i64;
                    for c in 0..s.cin {
                        for kh in 0..3 {
                            let r = (s.stride * i + kh) as i64 - 1;
                            if r < 0 || r >= s.h as i64 {
                                continue;
                            }
                            for kw in 0..3 {
                                let col = ((s.stride * j + kw) as i64 - 1).rem_euclid(s.w as i64);
                                let v = x[(c * s.h + r as usize) * s.w + col as usize];
                                let wv = k[((o * s.cin + c) * 3 + kh) * 3 + kw];
                                acc += (i64::from(v) - i64::from(zx)) * i64::from(wv);
                            }
                        }
                    }
                    out[(o * oh + i) * ow + j] = acc;
                }
            }
        }
        out
    }

    #[test]
    #[cfg_attr(miri, ignore = "slow under Miri (tests/miri.sh)")]
    fn conv_is_a_relu_erp_conv_on_the_tables_zero_points() {
        let mut rng = Rng::new(102);
        for case in 0..60 {
            let stride = rng.range(1, 3);
            let (h, w) = (2 * rng.range(1, 4), 2 * rng.range(1, 5));
            let s = Conv2dErp { cin: rng.range(1, 5), cout: rng.range(1, 5), h, w, stride };
            let table = Table::random(&mut rng, 4);
            let (x_id, out_id) = (rng.range(0, 4) as u16, rng.range(0, 4) as u16);
            let taps = 9 * s.cin;
            let k = rng.i8s(s.cout * taps);
            let bias = biases(&mut rng, s.cout, taps);
            let mult = multipliers(&mut rng, s.cout, taps);
            let rq = pairs(&mult);
            let x = rng.i8s(s.cin * h * w);
            let mut obs = Record::default();
            let cx = QContext::new(table.view(), &mut obs);
            let (zx, zy) = (cx.zero(x_id), cx.zero(out_id));
            let mut got = vec![0x55; s.cout * (h / stride) * (w / stride)];
            let layer = QConv { w: &k, bias: &bias, rq: &rq };
            conv(&cx, &layer, s, QTensor { data: &x, id: x_id }, &mut got, out_id);
            let sums = erp_sums(s, &x, zx, &k);
            let per = got.len() / s.cout;
            let want: Vec<i8> = sums
                .iter()
                .enumerate()
                .map(|(i, &sum)| ref_output(sum, bias[i / per], mult[i / per], zy, true))
                .collect();
            assert_eq!(got, want, "case {case}: {s:?}, ids {x_id} -> {out_id}");
        }
    }
}
