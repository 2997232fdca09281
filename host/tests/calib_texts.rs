//! `o3n convert --int8 --calib-texts`: the calibration vocabulary reaches the ranges of the
//! cost volume and OCA, and nothing before them.

use std::path::Path;

use o3n_core::qtensor as qt;
use o3n_host::quantize::{calibrate_with, CalibTexts};
use o3n_host::texts::read_texts;

#[test]
fn calibration_texts_move_the_cost_and_oca_ranges_only() {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden");
    let ckpt = std::fs::read(golden.join("checkpoints/seed-7.safetensors")).expect("checkpoint");
    let f32_blob = o3n_host::convert::convert_f32(&ckpt).expect("convert");
    let case = golden.join("cases/a-default");
    let image =
        o3n_host::image_io::read_rgb_exact(&case.join("image.png"), o3n_core::TINY.image).unwrap();
    let images = [image];
    let (names, rows) = read_texts(&case.join("vocab/text.npy"), None).expect("texts");
    let protos = calibrate_with(&f32_blob, &images, CalibTexts::Prototypes).expect("calibrate");
    let texts =
        calibrate_with(&f32_blob, &images, CalibTexts::Texts { names: &names, rows: &rows })
            .expect("calibrate with texts");
    let range = |r: &o3n_host::quantize::Ranges, id: u16| (r.lo[id as usize], r.hi[id as usize]);
    for id in 0..qt::COST {
        assert_eq!(range(&protos, id), range(&texts, id), "tensor {id} is upstream of the cost");
    }
    let moved = (qt::COST..qt::COUNT).filter(|&id| range(&protos, id) != range(&texts, id)).count();
    assert!(moved >= 10, "only {moved} of the cost and OCA ranges moved");
    assert_ne!(range(&protos, qt::COST), range(&texts, qt::COST));
}
