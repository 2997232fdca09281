//! The status every entry point returns: one code per [`o3n_core::Error`] variant (1 to 26, in
//! the core's order), the C boundary's own (64 and up), and their messages.

use core::ffi::{c_char, CStr};

use o3n_core::Error;

/// What a call did. `O3N_STATUS_OK` is 0; every other code is an error, and the call changed
/// nothing the caller can rely on (outputs are unspecified, handles stay closed).
#[repr(i32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum O3nStatus {
    /// Success.
    Ok = 0,
    /// The blob ends before its header, tensor table or a tensor's data does.
    Truncated = 1,
    /// The first four bytes are not the magic of the expected blob kind.
    BadMagic = 2,
    /// The format version is not one this library reads.
    UnsupportedVersion = 3,
    /// The blob was made for another preset.
    WrongPreset = 4,
    /// The blob was made for other shapes of the same preset.
    ShapeHashMismatch = 5,
    /// The stored checksum does not match the blob's bytes.
    BadChecksum = 6,
    /// The blob holds the other precision (an f32 blob where int8 is wanted, or the reverse).
    WrongPrecision = 7,
    /// A tensor-table entry is malformed.
    BadTensorEntry = 8,
    /// A tensor lies outside the blob or overlaps another.
    TensorOutOfBounds = 9,
    /// A tensor or the blob is not aligned (blobs need 16-byte alignment).
    Misaligned = 10,
    /// The blob lacks a tensor the model needs.
    MissingTensor = 11,
    /// A tensor has the wrong shape.
    WrongShape = 12,
    /// A tensor has the wrong dtype.
    WrongDtype = 13,
    /// A weight is NaN or infinite.
    NonFiniteWeight = 14,
    /// An int8 quantisation parameter is out of range.
    BadQuantParam = 15,
    /// The arena is smaller than the pass needs (`o3n_arena_bytes`).
    ArenaTooSmall = 16,
    /// The vocabulary has more than 16 entries, or none.
    VocabTooLarge = 17,
    /// The vocabulary's matrices do not have the model's dimension.
    VocabDimension = 18,
    /// A vocabulary entry is malformed.
    BadVocabEntry = 19,
    /// A calibration table holds an index outside its grid.
    CalibrationIndexOutOfRange = 20,
    /// The image is not `O3N_IMAGE_BYTES` long.
    WrongImageSize = 21,
    /// The labels buffer is not `O3N_LABELS_BYTES` long.
    WrongOutputSize = 22,
    /// The vocabulary was compiled for another model.
    VocabModelMismatch = 23,
    /// The arena does not start at a 4-byte aligned address.
    ArenaMisaligned = 24,
    /// The block callback returned non-zero: the pass stopped.
    Stopped = 25,
    /// A bug in the core (its memory plan was violated); please report it.
    Internal = 26,
    /// A pointer argument that must not be null is null.
    NullPointer = 64,
    /// A handle pointer is not aligned to `O3N_HANDLE_ALIGN` bytes.
    MisalignedBuffer = 65,
    /// An output buffer is shorter than the call needs (the logits: `O3N_LOGITS_LEN`).
    ShortBuffer = 66,
    /// A handle was not opened (or its open failed), or is a handle of another kind.
    NotOpen = 67,
    /// A buffer the pass writes (arena, labels, logits) overlaps one it reads or another it
    /// writes.
    OverlappingBuffers = 68,
    /// A core error this version of the C API has no code for (not expected: the API and the
    /// core are built together).
    UnknownError = 127,
}

impl From<Error> for O3nStatus {
    fn from(e: Error) -> Self {
        match e {
            Error::Truncated => O3nStatus::Truncated,
            Error::BadMagic => O3nStatus::BadMagic,
            Error::UnsupportedVersion => O3nStatus::UnsupportedVersion,
            Error::WrongPreset => O3nStatus::WrongPreset,
            Error::ShapeHashMismatch => O3nStatus::ShapeHashMismatch,
            Error::BadChecksum => O3nStatus::BadChecksum,
            Error::WrongPrecision => O3nStatus::WrongPrecision,
            Error::BadTensorEntry => O3nStatus::BadTensorEntry,
            Error::TensorOutOfBounds => O3nStatus::TensorOutOfBounds,
            Error::Misaligned => O3nStatus::Misaligned,
            Error::MissingTensor => O3nStatus::MissingTensor,
            Error::WrongShape => O3nStatus::WrongShape,
            Error::WrongDtype => O3nStatus::WrongDtype,
            Error::NonFiniteWeight => O3nStatus::NonFiniteWeight,
            Error::BadQuantParam => O3nStatus::BadQuantParam,
            Error::ArenaTooSmall => O3nStatus::ArenaTooSmall,
            Error::VocabTooLarge => O3nStatus::VocabTooLarge,
            Error::VocabDimension => O3nStatus::VocabDimension,
            Error::BadVocabEntry => O3nStatus::BadVocabEntry,
            Error::CalibrationIndexOutOfRange => O3nStatus::CalibrationIndexOutOfRange,
            Error::WrongImageSize => O3nStatus::WrongImageSize,
            Error::WrongOutputSize => O3nStatus::WrongOutputSize,
            Error::VocabModelMismatch => O3nStatus::VocabModelMismatch,
            Error::ArenaMisaligned => O3nStatus::ArenaMisaligned,
            Error::Stopped => O3nStatus::Stopped,
            Error::Internal => O3nStatus::Internal,
            _ => O3nStatus::UnknownError,
        }
    }
}

/// `s` with a NUL appended, as an array of `N = s.len() + 1` bytes (for the static C strings
/// of the core's messages).
const fn nul_terminated<const N: usize>(s: &str) -> [u8; N] {
    let b = s.as_bytes();
    let mut out = [0u8; N];
    let mut i = 0;
    while i < b.len() && i + 1 < N {
        out[i] = b[i];
        i += 1;
    }
    out
}

/// The core's message of `Error::$v` as a static C string (the core's text, not a copy of it).
macro_rules! core_message {
    ($v:ident) => {{
        const S: &str = Error::$v.message();
        const B: [u8; S.len() + 1] = nul_terminated::<{ S.len() + 1 }>(S);
        const C: &CStr = match CStr::from_bytes_with_nul(&B) {
            Ok(c) => c,
            Err(_) => c"(message)",
        };
        C
    }};
}

impl O3nStatus {
    /// The code's message.
    pub const fn message(self) -> &'static CStr {
        match self {
            O3nStatus::Ok => c"ok",
            O3nStatus::Truncated => core_message!(Truncated),
            O3nStatus::BadMagic => core_message!(BadMagic),
            O3nStatus::UnsupportedVersion => core_message!(UnsupportedVersion),
            O3nStatus::WrongPreset => core_message!(WrongPreset),
            O3nStatus::ShapeHashMismatch => core_message!(ShapeHashMismatch),
            O3nStatus::BadChecksum => core_message!(BadChecksum),
            O3nStatus::WrongPrecision => core_message!(WrongPrecision),
            O3nStatus::BadTensorEntry => core_message!(BadTensorEntry),
            O3nStatus::TensorOutOfBounds => core_message!(TensorOutOfBounds),
            O3nStatus::Misaligned => core_message!(Misaligned),
            O3nStatus::MissingTensor => core_message!(MissingTensor),
            O3nStatus::WrongShape => core_message!(WrongShape),
            O3nStatus::WrongDtype => core_message!(WrongDtype),
            O3nStatus::NonFiniteWeight => core_message!(NonFiniteWeight),
            O3nStatus::BadQuantParam => core_message!(BadQuantParam),
            O3nStatus::ArenaTooSmall => core_message!(ArenaTooSmall),
            O3nStatus::VocabTooLarge => core_message!(VocabTooLarge),
            O3nStatus::VocabDimension => core_message!(VocabDimension),
            O3nStatus::BadVocabEntry => core_message!(BadVocabEntry),
            O3nStatus::CalibrationIndexOutOfRange => core_message!(CalibrationIndexOutOfRange),
            O3nStatus::WrongImageSize => core_message!(WrongImageSize),
            O3nStatus::WrongOutputSize => core_message!(WrongOutputSize),
            O3nStatus::VocabModelMismatch => core_message!(VocabModelMismatch),
            O3nStatus::ArenaMisaligned => core_message!(ArenaMisaligned),
            O3nStatus::Stopped => core_message!(Stopped),
            O3nStatus::Internal => core_message!(Internal),
            O3nStatus::NullPointer => c"a pointer argument is null",
            O3nStatus::MisalignedBuffer => {
                c"a handle is not aligned to O3N_HANDLE_ALIGN bytes (declare it as its struct type)"
            }
            O3nStatus::ShortBuffer => c"an output buffer is shorter than the call needs",
            O3nStatus::NotOpen => {
                c"the handle is not open (its open failed or never ran) or is of another kind"
            }
            O3nStatus::OverlappingBuffers => {
                c"a buffer the pass writes overlaps another buffer of the call"
            }
            O3nStatus::UnknownError => c"an error this version of the C API has no code for",
        }
    }

    /// The status of a code, if it is one.
    pub const fn from_code(code: i32) -> Option<O3nStatus> {
        const ALL: [O3nStatus; 33] = [
            O3nStatus::Ok,
            O3nStatus::Truncated,
            O3nStatus::BadMagic,
            O3nStatus::UnsupportedVersion,
            O3nStatus::WrongPreset,
            O3nStatus::ShapeHashMismatch,
            O3nStatus::BadChecksum,
            O3nStatus::WrongPrecision,
            O3nStatus::BadTensorEntry,
            O3nStatus::TensorOutOfBounds,
            O3nStatus::Misaligned,
            O3nStatus::MissingTensor,
            O3nStatus::WrongShape,
            O3nStatus::WrongDtype,
            O3nStatus::NonFiniteWeight,
            O3nStatus::BadQuantParam,
            O3nStatus::ArenaTooSmall,
            O3nStatus::VocabTooLarge,
            O3nStatus::VocabDimension,
            O3nStatus::BadVocabEntry,
            O3nStatus::CalibrationIndexOutOfRange,
            O3nStatus::WrongImageSize,
            O3nStatus::WrongOutputSize,
            O3nStatus::VocabModelMismatch,
            O3nStatus::ArenaMisaligned,
            O3nStatus::Stopped,
            O3nStatus::Internal,
            O3nStatus::NullPointer,
            O3nStatus::MisalignedBuffer,
            O3nStatus::ShortBuffer,
            O3nStatus::NotOpen,
            O3nStatus::OverlappingBuffers,
            O3nStatus::UnknownError,
        ];
        let mut i = 0;
        while i < ALL.len() {
            if ALL[i] as i32 == code {
                return Some(ALL[i]);
            }
            i += 1;
        }
        None
    }
}

/// The message of status `code` as a static NUL-terminated string (never null; a code that
/// is no status gets "unknown status code").
#[no_mangle]
pub extern "C" fn o3n_status_message(code: i32) -> *const c_char {
    match O3nStatus::from_code(code) {
        Some(s) => s.message().as_ptr(),
        None => c"unknown status code".as_ptr(),
    }
}

/// `Ok(())` as [`O3nStatus::Ok`], an error as its code.
pub(crate) fn status_of(r: Result<(), O3nStatus>) -> O3nStatus {
    match r {
        Ok(()) => O3nStatus::Ok,
        Err(s) => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every core error, in the core's order (a variant added there and not here fails the
    /// exhaustive `From` through `UnknownError`).
    pub(crate) const CORE_ERRORS: [Error; 26] = [
        Error::Truncated,
        Error::BadMagic,
        Error::UnsupportedVersion,
        Error::WrongPreset,
        Error::ShapeHashMismatch,
        Error::BadChecksum,
        Error::WrongPrecision,
        Error::BadTensorEntry,
        Error::TensorOutOfBounds,
        Error::Misaligned,
        Error::MissingTensor,
        Error::WrongShape,
        Error::WrongDtype,
        Error::NonFiniteWeight,
        Error::BadQuantParam,
        Error::ArenaTooSmall,
        Error::VocabTooLarge,
        Error::VocabDimension,
        Error::BadVocabEntry,
        Error::CalibrationIndexOutOfRange,
        Error::WrongImageSize,
        Error::WrongOutputSize,
        Error::VocabModelMismatch,
        Error::ArenaMisaligned,
        Error::Stopped,
        Error::Internal,
    ];

    #[test]
    fn each_core_error_has_its_own_code_and_the_core_message() {
        for (i, e) in CORE_ERRORS.iter().enumerate() {
            let s = O3nStatus::from(*e);
            assert_eq!(s as i32, i as i32 + 1, "{e:?}");
            assert_eq!(s.message().to_str().unwrap(), e.message(), "{e:?}");
            assert_eq!(O3nStatus::from_code(s as i32), Some(s));
        }
    }

    #[test]
    fn every_code_has_a_message_and_unknown_codes_are_said_so() {
        for code in -1..200 {
            // SAFETY: o3n_status_message returns a static NUL-terminated string for any code.
            let m = unsafe { CStr::from_ptr(o3n_status_message(code)) }.to_str().unwrap();
            match O3nStatus::from_code(code) {
                Some(s) => assert_eq!(m, s.message().to_str().unwrap()),
                None => assert_eq!(m, "unknown status code"),
            }
            assert!(!m.is_empty());
        }
    }
}
