//! `o3n footprint`: per block MACs, weight bytes and live activation bytes, and the arena peak,
//! for the f32 and the int8 pass of a preset — all derived from the same `const` shapes, weight
//! tree and memory plan the core runs.

use o3n_core::blob::Name;
use o3n_core::plan::{buffers_for, plan_for, step};
use o3n_core::weights::{Conv, Family, Int8, Layer, LutFn, ModelT, QConv, QLin, Source, F32};
use o3n_core::Preset;
use serde_json::{json, Value};

/// The blocks of the SPEC table, with the plan steps each spans.
pub const BLOCKS: [(&str, &[u16]); 14] = [
    ("00_input", &[step::NORM]),
    ("01_encoder", &step::ENC),
    (
        "02_decoder",
        &[
            step::DEC8A,
            step::DEC8B,
            step::HEAD8,
            step::DEC4A,
            step::DEC4B,
            step::HEAD4,
            step::DEC2A,
            step::DEC2B,
            step::HEAD2,
        ],
    ),
    ("03_flosp_cube", &[step::FLOSP_CUBE]),
    ("04_flosp_cylinder", &[step::FLOSP_CYL]),
    ("05_psm_stage1", &[step::PSM1]),
    ("06_psm_stage2", &[step::PDOWN, step::PSM2]),
    ("07_voxelise", &[step::VOXELISE]),
    ("08_unet", &[step::PROCESS1, step::DOWN1, step::PROCESS2, step::DOWN2, step::UP2, step::UP1]),
    ("09_occupancy_head", &[step::HEAD, step::HEAD_UP]),
    ("10_distiller", &[step::DISTILL]),
    ("11_cost", &[step::COST]),
    ("12_oca", &[step::OCA]),
    ("13_merge", &[step::MERGE]),
];

/// The block a tensor belongs to, from its name; `None` for host-only tensors (the distiller's
/// last layer, the NMA prototypes and the text-guidance layer: folded into vocabularies).
pub fn block_of(name: &str) -> Option<&'static str> {
    let first = name.split('.').next().unwrap_or("");
    Some(match first {
        _ if name.starts_with("dist.3")
            || name.starts_with("nma.")
            || name.starts_with("oca.guidance") =>
        {
            return None
        }
        "lut" => "00_input",
        "enc" => "01_encoder",
        "dec" => "02_decoder",
        "cyl" => "04_flosp_cylinder",
        "psm1" => "05_psm_stage1",
        "pdown" | "psm2" => "06_psm_stage2",
        "vox1" | "vox2" => "07_voxelise",
        "unet" => "08_unet",
        "head" => "09_occupancy_head",
        "dist" => "10_distiller",
        "oca" => "12_oca",
        _ => return None,
    })
}

fn name_of(name: Name<'_>) -> String {
    let mut s = String::new();
    // Writing to a String cannot fail.
    let _ = name.write_to(&mut s);
    s
}

/// Sums the bytes the device reads per block, as the weight tree asks for them.
#[derive(Default)]
struct Bytes {
    int8: bool,
    per_block: std::collections::BTreeMap<&'static str, usize>,
    host_only: usize,
}

impl Bytes {
    fn add(&mut self, name: &str, bytes: usize) {
        match block_of(name) {
            Some(b) => *self.per_block.entry(b).or_default() += bytes,
            None => self.host_only += bytes,
        }
    }
    fn add_f32(&mut self, name: Name<'_>, shape: &[usize]) {
        let n = name_of(name);
        self.add(&n, 4 * shape.iter().product::<usize>());
    }
    fn layer(&mut self, name: Name<'_>, wshape: &[usize], cout: usize, l: Layer, extra: usize) {
        let n = name_of(name);
        let w: usize = wshape.iter().product();
        let bytes = if self.int8 {
            w + 4 * cout + extra * cout
        } else {
            4 * w + if l.bias { 4 * cout } else { 0 }
        };
        self.add(&n, bytes);
    }
}

impl<'a> Source<'a, F32> for Bytes {
    fn conv(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<Conv<'a>, o3n_core::Error> {
        self.layer(name, wshape, cout, l, 0);
        Ok(Conv::default())
    }
    fn to_f32(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<Conv<'a>, o3n_core::Error> {
        self.layer(name, wshape, cout, l, 0);
        Ok(Conv::default())
    }
    fn lut(&mut self, _: Name<'_>, _: LutFn, _: u16, _: u16) -> Result<(), o3n_core::Error> {
        Ok(())
    }
    fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], o3n_core::Error> {
        self.add_f32(name, shape);
        Ok(&[])
    }
}

impl<'a> Source<'a, Int8> for Bytes {
    fn conv(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<QConv<'a>, o3n_core::Error> {
        self.layer(name, wshape, cout, l, 8);
        Ok(QConv::default())
    }
    fn to_f32(
        &mut self,
        name: Name<'_>,
        wshape: &[usize],
        cout: usize,
        l: Layer,
    ) -> Result<QLin<'a>, o3n_core::Error> {
        self.layer(name, wshape, cout, l, 4);
        Ok(QLin::default())
    }
    fn lut(
        &mut self,
        name: Name<'_>,
        f: LutFn,
        _: u16,
        _: u16,
    ) -> Result<&'a [i8], o3n_core::Error> {
        let n = name_of(name);
        self.add(&n, if f == LutFn::Input { 768 } else { 256 });
        Ok(&[])
    }
    fn f32(&mut self, name: Name<'_>, shape: &[usize]) -> Result<&'a [f32], o3n_core::Error> {
        self.add_f32(name, shape);
        Ok(&[])
    }
}

fn weight_bytes<F>(p: &Preset, int8: bool) -> Bytes
where
    for<'a> F: Family<'a>,
    for<'a> Bytes: Source<'a, F>,
{
    let mut b = Bytes { int8, ..Bytes::default() };
    // The recorder never fails.
    let _ = ModelT::<F>::build(&mut b, p);
    b
}

/// Multiply-accumulates per block (every nominal tap; the folded distiller and cost as the
/// core runs them), for `nc` vocabulary entries.
pub fn block_macs(p: &Preset, nc: usize) -> Vec<(&'static str, u64)> {
    let [h, w] = p.image;
    let e = p.enc;
    let px = |s: usize| (h / s) * (w / s);
    let mut enc = 0;
    let mut cin = 3;
    for (i, &c) in e.iter().enumerate() {
        let n = px(2 << i);
        enc += c * cin * 9 * n + c * c * 9 * n;
        cin = c;
    }
    let mut dec = 0;
    for (k, s) in [8usize, 4, 2].iter().enumerate() {
        let (deep, c) = (e[3 - k], e[2 - k]);
        dec += (deep + c) * c * 9 * px(*s) + c * c * 9 * px(*s) + c * p.f2d * px(*s);
    }
    let l1 = p.cyl1[0] * p.cyl1[1];
    let l2 = p.cyl2[0] * p.cyl2[1];
    let psm = |c: usize, l: usize| {
        let d = 2 * c;
        let r = c.div_ceil(16);
        9 * c * l
            + 2 * d * c * l
            + 9 * d * l
            + (r + 2) * d * l
            + r * d * l
            + 3 * d * l
            + 27 * d * l
            + 2 * d * l
            + c * d * l
            + 9 * c * l
            + 8 * c * c * l
    };
    let (c1, c2) = (p.psm[0], p.psm[1]);
    let s1 = p.depth[0] * psm(c1, l1);
    let s2 = c1 * c1 * l1 + 9 * c1 * l2 + 2 * c1 * c1 * l2 + p.depth[1] * psm(c2, l2);
    let f = p.f3d;
    let v1 = p.cube_voxels();
    let vox = (v1 / 8) * 2 * f * c1 + (v1 / 64) * 4 * f * c2;
    let bottleneck = |c: usize, v: usize| {
        let q = c / 4;
        c * q * v + 3 * 3 * q * q * v + q * c * v
    };
    let down = |c: usize, v: usize| {
        let q = c / 4;
        c * q * v
            + 3 * q * q * v / 2
            + 2 * q * q * v / 4
            + 3 * q * q * v / 4
            + 2 * 2 * q * q * v / 8
            + 3 * q * q * v / 8
            + 8 * c * 2 * c * v / 8
            + q * 2 * c * v / 8
    };
    let unet = 3 * bottleneck(f, v1)
        + down(f, v1)
        + 3 * bottleneck(2 * f, v1 / 8)
        + down(2 * f, v1 / 8)
        + 27 * 4 * f * 2 * f * (v1 / 64)
        + 27 * 2 * f * f * (v1 / 8);
    let aspp = |c: usize, v: usize| 3 * (2 * 27 * c * v + 2 * c * c * v);
    let g = p.grid_voxels();
    let head = 27 * f * f * v1 + aspp(f, v1) + 27 * f * (f / 2) * v1 + (f / 2) * p.occ_classes * g;
    let hd = p.dist_hidden;
    let dist = f * hd * v1 + 2 * hd * hd * v1;
    let oc = p.cube(p.oca_scale);
    let vo = oc[0] * oc[1] * oc[2];
    let cost = (hd * hd + 2 * hd + nc * hd) * vo;
    let d = p.d_o;
    let oca = 8 * f * vo
        + nc * (27 * d * vo + (d + 8) * d * vo + aspp(d, vo) + 27 * d * vo)
        + vo * nc * (2 * (d + 8) * d + d * d + 3 * d * d + 4 * d * d);
    vec![
        ("00_input", 0),
        ("01_encoder", enc as u64),
        ("02_decoder", dec as u64),
        ("03_flosp_cube", 0),
        ("04_flosp_cylinder", (p.f2d * p.cyl_z * c1 * l1) as u64),
        ("05_psm_stage1", s1 as u64),
        ("06_psm_stage2", s2 as u64),
        ("07_voxelise", vox as u64),
        ("08_unet", unet as u64),
        ("09_occupancy_head", head as u64),
        ("10_distiller", dist as u64),
        ("11_cost", cost as u64),
        ("12_oca", oca as u64),
        ("13_merge", 0),
    ]
}

/// The footprint of one mode as JSON.
fn mode(p: &Preset, nc: usize, int8: bool) -> Value {
    let bufs = buffers_for(p, nc, int8);
    let plan = plan_for(p, nc, int8);
    let bytes = if int8 { weight_bytes::<Int8>(p, true) } else { weight_bytes::<F32>(p, false) };
    let macs = block_macs(p, nc);
    let live_at = |s: u16| {
        bufs.iter().filter(|b| b.first <= s && s <= b.last).map(|b| b.bytes).sum::<usize>()
    };
    let blocks: Vec<Value> = BLOCKS
        .iter()
        .zip(&macs)
        .map(|((name, steps), (_, m))| {
            json!({
                "block": name,
                "macs": m,
                "weight_bytes": bytes.per_block.get(name).copied().unwrap_or(0),
                "live_activation_bytes": steps.iter().map(|&s| live_at(s)).max().unwrap_or(0),
            })
        })
        .collect();
    json!({
        "arena_bytes": plan.peak,
        "arena_bytes_without_reuse": plan.unshared,
        "weight_bytes": bytes.per_block.values().sum::<usize>(),
        "host_only_weight_bytes": bytes.host_only,
        "macs": macs.iter().map(|(_, m)| m).sum::<u64>(),
        "blocks": blocks,
    })
}

/// The whole report for `p` with `nc` vocabulary entries.
pub fn report(p: &Preset, nc: usize) -> Value {
    json!({
        "preset": p.name,
        "vocab_entries": nc,
        "f32": mode(p, nc, false),
        "int8": mode(p, nc, true),
        "notes": "weight_bytes: what the device reads (int8: weights, int32 biases, multipliers, f32 island parameters, tables); host_only_weight_bytes: the distiller's last layer, the prototypes and the guidance layer, folded into vocabularies; MACs count every nominal tap, the folded cost as the core runs it",
    })
}

/// The human table.
pub fn table(r: &Value) -> String {
    let mut s = format!(
        "footprint of preset {} with {} vocabulary entries\n\n",
        r["preset"].as_str().unwrap_or("?"),
        r["vocab_entries"]
    );
    s += "| block | MACs | f32 weights | f32 live | int8 weights | int8 live |\n|---|---:|---:|---:|---:|---:|\n";
    let (f, q) = (&r["f32"]["blocks"], &r["int8"]["blocks"]);
    for i in 0..BLOCKS.len() {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            f[i]["block"].as_str().unwrap_or(""),
            f[i]["macs"],
            f[i]["weight_bytes"],
            f[i]["live_activation_bytes"],
            q[i]["weight_bytes"],
            q[i]["live_activation_bytes"]
        );
    }
    for m in ["f32", "int8"] {
        let x = &r[m];
        s += &format!(
            "\n{m}: arena {} bytes (without buffer reuse {}), weights {} bytes (+ {} host-only), {} MACs",
            x["arena_bytes"], x["arena_bytes_without_reuse"], x["weight_bytes"], x["host_only_weight_bytes"], x["macs"]
        );
    }
    s + "\n"
}
