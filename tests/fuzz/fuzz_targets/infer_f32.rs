//! The f32 pass (`o3n_core::infer`) on a fuzzed image with the f32 model, vocabulary and
//! calibration of `work/` (`seed.sh`) parsed once: it must succeed and give valid labels for
//! any pixels. An input of another length than the image is first
//! checked to give `WrongImageSize`, then repeated to the image's length and run.
#![no_main]

use std::sync::{Mutex, OnceLock};

use libfuzzer_sys::fuzz_target;
use o3n_core::plan::ARENA_BYTES;
use o3n_core::{infer, Calibration, Error, Vocab, Weights, TINY};

struct Setup {
    weights: Weights<'static>,
    vocab: Vocab<'static>,
    cal: Calibration<'static>,
    arena: Mutex<Vec<u128>>,
}

fn setup() -> &'static Setup {
    static S: OnceLock<Setup> = OnceLock::new();
    S.get_or_init(|| Setup {
        weights: Weights::parse(o3n_fuzz::work_blob("model-f32.o3n")).expect("f32 model"),
        vocab: Vocab::parse(o3n_fuzz::work_blob("vocab-f32.o3v"), &TINY).expect("vocabulary"),
        cal: Calibration::parse(o3n_fuzz::work_blob("calib.o3c"), &TINY).expect("calibration"),
        arena: Mutex::new(vec![0u128; ARENA_BYTES.div_ceil(16)]),
    })
}

fuzz_target!(|data: &[u8]| {
    let s = setup();
    let mut arena = s.arena.lock().expect("arena");
    let arena: &mut [u8] = bytemuck::cast_slice_mut(&mut arena[..]);
    let mut labels = vec![0u8; TINY.grid_voxels()];
    let n = TINY.image_bytes();
    if data.len() != n {
        let r = infer(&s.weights, data, &s.cal, &s.vocab, arena, &mut labels);
        assert_eq!(r.err(), Some(Error::WrongImageSize));
    }
    let image = o3n_fuzz::image_of(data, n);
    infer(&s.weights, &image, &s.cal, &s.vocab, arena, &mut labels).expect("f32 pass");
    o3n_fuzz::assert_labels(&labels, s.vocab.len());
});
