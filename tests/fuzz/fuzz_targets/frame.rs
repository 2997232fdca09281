//! The firmware's camera driver (`o3n_firmware_sim::camera::Camera`, made for the `tiny`
//! preset's 384 x 96 frames as the firmware makes it) reading a fuzzed camera: its frame memory
//! is the input, the bytes a camera sends (the 24-byte header, then the rows: the layout of the
//! frame files the QEMU firmware reads, `o3n_firmware_sim::frame`). It must return the frame or
//! one of its typed errors, never panic, and each outcome must be the right one: a frame only
//! when header and rows check out (and then the rows exactly), a header error only with the
//! error `Header::decode` gives and before any row, an SPI error only when the input ran out.
//!
//! The fake device is an `embedded_hal::spi::SpiDevice` that answers like the firmware's
//! `FileCamera`: `CAPTURE` returns the header from byte 0, `ROW r` the row from byte
//! `24 + r x 1152`, and a read past the end of the input fails. It also checks the driver's
//! side of the protocol: `CAPTURE` first, then the rows in order, one command and one read per
//! transaction.
//!
//! Each input runs three times: as given; with the header checksum rewritten to match (a fuzzed
//! header almost never carries its own CRC-32, and every other check sits behind it); and with
//! the payload checksum also rewritten over the rows the input holds, so that a mutated frame
//! can get all the way through.
#![no_main]

use embedded_hal::spi::{self, ErrorKind, ErrorType, Operation, SpiDevice};
use libfuzzer_sys::fuzz_target;
use o3n_core::TINY;
use o3n_firmware_sim::camera::{Camera, CameraError};
use o3n_firmware_sim::frame::{crc32, Header, BYTES_PER_PIXEL, CMD_CAPTURE, CMD_ROW, HEADER_BYTES};

/// The frame size the firmware's driver is made for (the preset's image).
const W: u16 = TINY.image[1] as u16;
const H: u16 = TINY.image[0] as u16;
const ROW: usize = W as usize * BYTES_PER_PIXEL;
const PAYLOAD: usize = ROW * H as usize;

/// The input ran out: the fake device's only error.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Short;

impl spi::Error for Short {
    fn kind(&self) -> ErrorKind {
        ErrorKind::Other
    }
}

/// A camera whose frame memory is `data`.
struct FuzzCamera<'a> {
    data: &'a [u8],
    /// Transactions so far.
    transactions: usize,
}

impl ErrorType for FuzzCamera<'_> {
    type Error = Short;
}

impl SpiDevice for FuzzCamera<'_> {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), Short> {
        self.transactions += 1;
        let [Operation::Write(cmd), Operation::Read(buf)] = ops else {
            panic!("transaction {}: not one command and one read", self.transactions);
        };
        // The driver's side of the protocol: CAPTURE, then ROW 0, 1, ... in order.
        let at = match (self.transactions, &cmd[..]) {
            (1, [CMD_CAPTURE]) => {
                assert_eq!(buf.len(), HEADER_BYTES, "CAPTURE reads the header");
                0
            }
            (n, [CMD_ROW, lo, hi]) if n >= 2 => {
                let r = usize::from(u16::from_le_bytes([*lo, *hi]));
                assert_eq!(r, n - 2, "rows are asked for in order");
                assert!(r < usize::from(H), "row {r} past the last");
                assert_eq!(buf.len(), ROW, "a row is width x 3 bytes");
                HEADER_BYTES + r * ROW
            }
            (n, c) => panic!("transaction {n}: unexpected command {c:02x?}"),
        };
        let src = self.data.get(at..at + buf.len()).ok_or(Short)?;
        buf.copy_from_slice(src);
        Ok(())
    }
}

/// Reads one frame from `data` and checks the outcome against the input.
fn read_and_check(data: &[u8], dst: &mut [u8]) {
    let mut camera = Camera::new(FuzzCamera { data, transactions: 0 }, W, H);
    assert_eq!(camera.frame_bytes(), dst.len());
    let result = camera.read_frame(dst);
    let n = camera.release().transactions;
    let header = data.get(..HEADER_BYTES).map(|h| {
        let h: &[u8; HEADER_BYTES] = h.try_into().expect("24 bytes");
        Header::decode(h)
    });
    match result {
        Ok(h) => {
            assert_eq!(header, Some(Ok(h)));
            assert_eq!((h.width, h.height), (W, H));
            assert_eq!(n, 1 + usize::from(H));
            let rows = &data[HEADER_BYTES..HEADER_BYTES + PAYLOAD];
            assert!(dst == rows, "the frame differs from the rows sent");
            assert_eq!(crc32(rows), h.payload_crc);
        }
        Err(CameraError::Spi(Short)) => {
            // Only when the input holds less than the header and the rows read so far.
            assert!(data.len() < HEADER_BYTES + (n - 1) * ROW, "SPI error with the bytes there");
            if n > 1 {
                assert!(matches!(header, Some(Ok(h)) if (h.width, h.height) == (W, H)));
            }
        }
        Err(CameraError::Header(e)) => {
            assert_eq!(header, Some(Err(e)));
            assert_eq!(n, 1, "a row was read after a bad header");
        }
        Err(CameraError::WrongFrameSize { width, height }) => {
            assert!(matches!(header, Some(Ok(h)) if (h.width, h.height) == (width, height)));
            assert_ne!((width, height), (W, H));
            assert_eq!(n, 1, "a row was read after a header of another size");
        }
        Err(CameraError::PayloadChecksum) => {
            assert_eq!(n, 1 + usize::from(H));
            let Some(Ok(h)) = header else { panic!("rows read without a good header") };
            assert_ne!(crc32(dst), h.payload_crc);
        }
        // WrongBufferSize (the buffer is right) or a variant this target does not know yet.
        Err(e) => panic!("unexpected {e:?}"),
    }
}

fuzz_target!(|data: &[u8]| {
    let mut dst = vec![0u8; PAYLOAD];
    read_and_check(data, &mut dst);
    if data.len() < HEADER_BYTES {
        return;
    }
    let mut fixed = data.to_vec();
    let seal = |b: &mut [u8]| {
        let hc = crc32(&b[0..20]);
        b[20..24].copy_from_slice(&hc.to_le_bytes());
    };
    seal(&mut fixed);
    if fixed[20..24] != data[20..24] {
        read_and_check(&fixed, &mut dst);
    }
    let end = fixed.len().min(HEADER_BYTES + PAYLOAD);
    let pc = crc32(&fixed[HEADER_BYTES..end]);
    fixed[16..20].copy_from_slice(&pc.to_le_bytes());
    seal(&mut fixed);
    if fixed[..] != data[..] {
        read_and_check(&fixed, &mut dst);
    }
});
