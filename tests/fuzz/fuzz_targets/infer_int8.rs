//! The int8 pass as the firmware calls it (`qpipeline::frame_slot`, then
//! `infer_int8_in_arena`) on a fuzzed image with the int8 model, vocabulary and calibration of
//! `work/` (`seed.sh`) parsed once: it must succeed and give valid labels for any pixels. An
//! input of another length than the image is first checked to give `WrongImageSize` from
//! `infer_int8`, then repeated to the image's length and run.
#![no_main]

use std::sync::{Mutex, OnceLock};

use libfuzzer_sys::fuzz_target;
use o3n_core::plan::QARENA_BYTES;
use o3n_core::qpipeline::{frame_slot, infer_int8, infer_int8_in_arena};
use o3n_core::qweights::QWeights;
use o3n_core::{Calibration, Error, Vocab, TINY};

struct Setup {
    weights: QWeights<'static>,
    vocab: Vocab<'static>,
    cal: Calibration<'static>,
    arena: Mutex<Vec<u128>>,
}

fn setup() -> &'static Setup {
    static S: OnceLock<Setup> = OnceLock::new();
    S.get_or_init(|| Setup {
        weights: QWeights::parse(o3n_fuzz::work_blob("model-int8.o3n")).expect("int8 model"),
        vocab: Vocab::parse(o3n_fuzz::work_blob("vocab-int8.o3v"), &TINY).expect("vocabulary"),
        cal: Calibration::parse(o3n_fuzz::work_blob("calib.o3c"), &TINY).expect("calibration"),
        arena: Mutex::new(vec![0u128; QARENA_BYTES.div_ceil(16)]),
    })
}

fuzz_target!(|data: &[u8]| {
    let s = setup();
    let mut arena = s.arena.lock().expect("arena");
    let arena: &mut [u8] = bytemuck::cast_slice_mut(&mut arena[..]);
    let n = TINY.image_bytes();
    if data.len() != n {
        let mut labels = vec![0u8; TINY.grid_voxels()];
        let r = infer_int8(&s.weights, data, &s.cal, &s.vocab, arena, &mut labels);
        assert_eq!(r.err(), Some(Error::WrongImageSize));
    }
    let image = o3n_fuzz::image_of(data, n);
    frame_slot(&s.vocab, arena).expect("frame slot").copy_from_slice(&image);
    let (_, labels) =
        infer_int8_in_arena(&s.weights, &s.cal, &s.vocab, arena, &mut ()).expect("int8 pass");
    assert_eq!(labels.len(), TINY.grid_voxels());
    o3n_fuzz::assert_labels(labels, s.vocab.len());
});
