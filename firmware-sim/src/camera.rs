//! A camera driver over any [`SpiDevice`]: reads one ERP frame ([`crate::frame`]'s protocol)
//! straight into the caller's buffer (on the firmware, the frame slot inside the arena), so no
//! frame buffer of its own is needed.

use core::fmt;

use embedded_hal::spi::{Operation, SpiDevice};

use crate::frame::{
    Header, HeaderError, BYTES_PER_PIXEL, CMD_CAPTURE, CMD_ROW, CRC32, HEADER_BYTES,
};

/// What went wrong reading a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
#[cfg_attr(target_os = "none", derive(defmt::Format))]
pub enum CameraError<E> {
    /// The SPI device failed.
    Spi(E),
    /// The header is malformed.
    Header(HeaderError),
    /// The frame's size is not the one the driver was made for.
    WrongFrameSize {
        /// Width in the header.
        width: u16,
        /// Height in the header.
        height: u16,
    },
    /// The rows do not match the header's payload checksum.
    PayloadChecksum,
    /// The destination buffer is not `width x height x 3` bytes.
    WrongBufferSize,
}

impl<E: fmt::Debug> fmt::Display for CameraError<E> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CameraError::Spi(e) => write!(f, "SPI error: {e:?}"),
            CameraError::Header(e) => write!(f, "{e}"),
            CameraError::WrongFrameSize { width, height } => {
                write!(f, "frame is {width} x {height}, not the size this driver reads")
            }
            CameraError::PayloadChecksum => f.write_str("frame payload checksum mismatch"),
            CameraError::WrongBufferSize => f.write_str("buffer is not width x height x 3 bytes"),
        }
    }
}

impl<E: fmt::Debug> core::error::Error for CameraError<E> {}

impl<E> From<HeaderError> for CameraError<E> {
    fn from(e: HeaderError) -> Self {
        CameraError::Header(e)
    }
}

/// A camera on an SPI device that delivers `width x height` RGB888 frames.
pub struct Camera<SPI> {
    spi: SPI,
    width: u16,
    height: u16,
}

impl<SPI: SpiDevice> Camera<SPI> {
    /// A driver for frames of `width x height` pixels.
    pub fn new(spi: SPI, width: u16, height: u16) -> Self {
        Camera { spi, width, height }
    }

    /// Bytes of one frame (the size [`Camera::read_frame`] wants).
    pub const fn frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize * BYTES_PER_PIXEL
    }

    /// Capture one frame and read its rows into `dst` (`height x width x 3` u8, row-major).
    ///
    /// # Shapes
    /// `dst`: exactly [`Camera::frame_bytes`] bytes.
    ///
    /// # Errors
    /// [`CameraError::WrongBufferSize`] before any SPI traffic; [`CameraError::Spi`],
    /// [`CameraError::Header`] and [`CameraError::WrongFrameSize`] after the header (no row is
    /// read then); [`CameraError::PayloadChecksum`] after the last row (`dst` then holds the bad
    /// rows).
    pub fn read_frame(&mut self, dst: &mut [u8]) -> Result<Header, CameraError<SPI::Error>> {
        if dst.len() != self.frame_bytes() {
            return Err(CameraError::WrongBufferSize);
        }
        let mut raw = [0u8; HEADER_BYTES];
        self.spi
            .transaction(&mut [Operation::Write(&[CMD_CAPTURE]), Operation::Read(&mut raw)])
            .map_err(CameraError::Spi)?;
        let header = Header::decode(&raw)?;
        if (header.width, header.height) != (self.width, self.height) {
            return Err(CameraError::WrongFrameSize { width: header.width, height: header.height });
        }
        let mut crc = CRC32.digest();
        for (r, row) in (0u16..).zip(dst.chunks_exact_mut(header.row_bytes())) {
            let [lo, hi] = r.to_le_bytes();
            self.spi
                .transaction(&mut [Operation::Write(&[CMD_ROW, lo, hi]), Operation::Read(row)])
                .map_err(CameraError::Spi)?;
            crc.update(row);
        }
        if crc.finalize() != header.payload_crc {
            return Err(CameraError::PayloadChecksum);
        }
        Ok(header)
    }

    /// Give the SPI device back.
    pub fn release(self) -> SPI {
        self.spi
    }
}

#[cfg(test)]
mod tests {
    use std::vec;
    use std::vec::Vec;

    use embedded_hal::spi::{ErrorKind, ErrorType};
    use embedded_hal_mock::eh1::spi::{Mock, Transaction as T};

    use super::*;
    use crate::frame::{crc32, HeaderError};

    const W: u16 = 5;
    const H: u16 = 3;

    fn rows() -> Vec<u8> {
        (0..usize::from(W) * usize::from(H) * 3).map(|i| (i * 37 % 251) as u8).collect()
    }

    /// The transactions of one frame whose header is `header` and whose rows are `rows`
    /// (only the first `n_rows` are expected).
    fn frame_tx(header: [u8; HEADER_BYTES], rows: &[u8], n_rows: usize) -> Vec<T<u8>> {
        let mut t = vec![
            T::transaction_start(),
            T::write_vec(vec![CMD_CAPTURE]),
            T::read_vec(header.to_vec()),
            T::transaction_end(),
        ];
        for (r, row) in rows.chunks(usize::from(W) * 3).take(n_rows).enumerate() {
            let [lo, hi] = (r as u16).to_le_bytes();
            t.extend([
                T::transaction_start(),
                T::write_vec(vec![CMD_ROW, lo, hi]),
                T::read_vec(row.to_vec()),
                T::transaction_end(),
            ]);
        }
        t
    }

    fn good_header(rows: &[u8]) -> [u8; HEADER_BYTES] {
        Header::for_rows(W, H, rows).unwrap().encode()
    }

    fn reseal(mut b: [u8; HEADER_BYTES]) -> [u8; HEADER_BYTES] {
        let hc = crc32(&b[0..20]);
        b[20..24].copy_from_slice(&hc.to_le_bytes());
        b
    }

    /// Read one frame from `tx` and check every expected transaction happened.
    fn read(tx: &[T<u8>]) -> (Result<Header, CameraError<ErrorKind>>, Vec<u8>) {
        let mut cam = Camera::new(Mock::new(tx), W, H);
        let mut dst = vec![0u8; cam.frame_bytes()];
        let r = cam.read_frame(&mut dst);
        cam.release().done();
        (r, dst)
    }

    #[test]
    fn reads_a_good_frame_into_the_buffer() {
        let rows = rows();
        let (r, dst) = read(&frame_tx(good_header(&rows), &rows, usize::from(H)));
        let h = r.unwrap();
        assert_eq!((h.width, h.height, h.payload_crc), (W, H, crc32(&rows)));
        assert_eq!(dst, rows);
    }

    #[test]
    fn a_corrupt_header_is_rejected_before_any_row() {
        let rows = rows();
        let mut bad = good_header(&rows);
        bad[8] ^= 0x40;
        let (r, _) = read(&frame_tx(bad, &rows, 0));
        assert_eq!(r, Err(CameraError::Header(HeaderError::HeaderChecksum)));
    }

    #[test]
    fn a_bad_magic_version_or_format_is_rejected() {
        let rows = rows();
        for (at, v, want) in [
            (0, b'J', HeaderError::BadMagic),
            (4, 7, HeaderError::UnsupportedVersion),
            (6, 3, HeaderError::UnsupportedFormat),
            (13, 1, HeaderError::InconsistentLength),
        ] {
            let mut b = good_header(&rows);
            b[at] = v;
            let (r, _) = read(&frame_tx(reseal(b), &rows, 0));
            assert_eq!(r, Err(CameraError::Header(want)), "byte {at}");
        }
    }

    #[test]
    fn a_frame_of_another_size_is_rejected() {
        let other: Vec<u8> = vec![1; 4 * 3 * 3];
        let h = Header::for_rows(4, 3, &other).unwrap().encode();
        let (r, _) = read(&frame_tx(h, &other, 0));
        assert_eq!(r, Err(CameraError::WrongFrameSize { width: 4, height: 3 }));
    }

    #[test]
    fn a_corrupt_row_fails_the_payload_checksum() {
        let rows = rows();
        let header = good_header(&rows);
        let mut sent = rows.clone();
        sent[17] ^= 0x01;
        let (r, dst) = read(&frame_tx(header, &sent, usize::from(H)));
        assert_eq!(r, Err(CameraError::PayloadChecksum));
        assert_eq!(dst, sent, "the rows read stay in the buffer");
    }

    #[test]
    fn a_wrong_buffer_is_rejected_without_spi_traffic() {
        let mut cam = Camera::new(Mock::new(&[]), W, H);
        let mut dst = vec![0u8; cam.frame_bytes() - 1];
        assert_eq!(cam.read_frame(&mut dst), Err(CameraError::WrongBufferSize));
        cam.release().done();
    }

    /// A device that fails on its `n`-th transaction.
    struct Failing {
        rows: Vec<u8>,
        calls: usize,
        fail_at: usize,
    }

    impl ErrorType for Failing {
        type Error = ErrorKind;
    }

    impl SpiDevice for Failing {
        fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), ErrorKind> {
            self.calls += 1;
            if self.calls == self.fail_at {
                return Err(ErrorKind::Overrun);
            }
            let header = Header::for_rows(W, H, &self.rows).unwrap().encode();
            let row = self.calls.saturating_sub(2);
            for op in ops {
                if let Operation::Read(buf) = op {
                    let src = if self.calls == 1 {
                        &header[..]
                    } else {
                        &self.rows[row * usize::from(W) * 3..][..buf.len()]
                    };
                    buf.copy_from_slice(src);
                }
            }
            Ok(())
        }
    }

    #[test]
    fn spi_errors_propagate() {
        for fail_at in [1, 2, 4] {
            let mut cam = Camera::new(Failing { rows: rows(), calls: 0, fail_at }, W, H);
            let mut dst = vec![0u8; cam.frame_bytes()];
            assert_eq!(cam.read_frame(&mut dst), Err(CameraError::Spi(ErrorKind::Overrun)));
            assert_eq!(cam.release().calls, fail_at, "stops at the failing transaction");
        }
        let mut cam = Camera::new(Failing { rows: rows(), calls: 0, fail_at: 0 }, W, H);
        let mut dst = vec![0u8; cam.frame_bytes()];
        assert!(cam.read_frame(&mut dst).is_ok());
        assert_eq!(dst, rows());
    }

    #[test]
    fn errors_display() {
        let e: CameraError<ErrorKind> = CameraError::WrongFrameSize { width: 4, height: 3 };
        assert_eq!(std::format!("{e}"), "frame is 4 x 3, not the size this driver reads");
        let e: CameraError<ErrorKind> = HeaderError::BadMagic.into();
        assert_eq!(std::format!("{e}"), "not a frame header (bad magic)");
    }
}
