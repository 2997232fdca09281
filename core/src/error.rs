//! The error type of every fallible call in the core.

use core::fmt;

/// What went wrong. Every bad input maps to its own variant; none of them panics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Error {
    /// The blob ends before its header, tensor table or a tensor's data does.
    Truncated,
    /// The first four bytes are not the magic of the expected blob kind.
    BadMagic,
    /// The format version is not one this core reads.
    UnsupportedVersion,
    /// The blob was made for another preset (`tiny`, `paper`).
    WrongPreset,
    /// The preset's shape hash differs: the blob was made for other shapes of the same preset.
    ShapeHashMismatch,
    /// The stored checksum does not match the blob's bytes.
    BadChecksum,
    /// The blob holds the other precision (an int8 blob where f32 is wanted, or the reverse).
    WrongPrecision,
    /// A tensor-table entry is malformed: a name that is not UTF-8 or not NUL-padded, an unknown
    /// dtype, a rank above 5, or dimensions whose product overflows.
    BadTensorEntry,
    /// A tensor's offset or length points outside the blob, overlaps another tensor or the table.
    TensorOutOfBounds,
    /// A tensor's offset is not aligned to 16 bytes, or the blob itself is not 4-byte aligned in
    /// memory (place it in an aligned buffer).
    Misaligned,
    /// The tensor table does not hold the tensor the model expects next (wrong name or order).
    MissingTensor,
    /// A tensor has the expected name but another shape.
    WrongShape,
    /// A tensor has the expected name but another dtype.
    WrongDtype,
    /// A weight is NaN or infinite.
    NonFiniteWeight,
    /// An int8 quantisation parameter is out of range (a multiplier below 2^30, a shift
    /// outside -31..=30, a negative or non-finite scale, a zero point outside -128..=127).
    BadQuantParam,
    /// The arena is smaller than the memory plan needs.
    ArenaTooSmall,
    /// The vocabulary has more entries than the preset allows (16) or none.
    VocabTooLarge,
    /// The vocabulary's matrices do not have the model's dimension.
    VocabDimension,
    /// A vocabulary entry is malformed: a name that is not UTF-8, too long, a role outside
    /// 0..=3, or two entries mapped to the same occupancy-head class.
    BadVocabEntry,
    /// A calibration table holds an index outside its grid (a pixel off the image, a polar cell
    /// or height slot out of range, a mask that is neither 0 nor 1).
    CalibrationIndexOutOfRange,
    /// The input image does not have the preset's size.
    WrongImageSize,
    /// An output buffer does not have the size the preset gives it.
    WrongOutputSize,
    /// The vocabulary was compiled against another model (its folded matrices would be wrong).
    VocabModelMismatch,
    /// The arena does not start at a 4-byte aligned address.
    ArenaMisaligned,
    /// An observer asked to stop the pass.
    Stopped,
    /// A bug in the core: the memory plan handed out overlapping or out-of-range buffers.
    Internal,
}

impl Error {
    /// One line saying what is wrong and what to do about it.
    pub const fn message(self) -> &'static str {
        match self {
            Error::Truncated => "blob is truncated (it ends before its header, table or data)",
            Error::BadMagic => "not an o3n blob of this kind (bad magic)",
            Error::UnsupportedVersion => "blob format version not supported by this build",
            Error::WrongPreset => "blob was made for another preset",
            Error::ShapeHashMismatch => "blob was made for other shapes of this preset",
            Error::BadChecksum => "blob checksum mismatch (corrupted or half-written)",
            Error::WrongPrecision => "blob has the other precision (f32 vs int8)",
            Error::BadTensorEntry => "malformed tensor-table entry",
            Error::TensorOutOfBounds => "tensor data lies outside the blob or overlaps another",
            Error::Misaligned => "tensor or blob not aligned (blobs need 16-byte alignment)",
            Error::MissingTensor => "blob lacks a tensor the model needs (wrong name or order)",
            Error::WrongShape => "a tensor has the wrong shape",
            Error::WrongDtype => "a tensor has the wrong dtype",
            Error::NonFiniteWeight => "a weight is NaN or infinite",
            Error::BadQuantParam => "an int8 quantisation parameter is out of range",
            Error::ArenaTooSmall => "arena is smaller than the memory plan needs",
            Error::VocabTooLarge => "vocabulary must have 1 to 16 entries",
            Error::VocabDimension => "vocabulary matrices do not match the model's dimension",
            Error::BadVocabEntry => "malformed vocabulary entry (name, role or duplicate class)",
            Error::CalibrationIndexOutOfRange => "calibration table index out of range",
            Error::WrongImageSize => "image does not have the preset's size",
            Error::WrongOutputSize => "output buffer does not have the preset's size",
            Error::VocabModelMismatch => {
                "vocabulary was compiled for another model (run o3n vocab again)"
            }
            Error::ArenaMisaligned => "arena must start at a 4-byte aligned address",
            Error::Stopped => "the observer stopped the pass",
            Error::Internal => "internal error in o3n-core (memory plan violated); please report",
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.message())
    }
}

impl core::error::Error for Error {}
