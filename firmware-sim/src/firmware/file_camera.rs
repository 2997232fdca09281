//! The QEMU side of the camera: an [`SpiDevice`] whose frame memory is a host file, read with
//! semihosting. The file holds the bytes a camera sends (the header, then the rows, as
//! `o3n_firmware_sim::frame` lays them out); each command moves the read position to what it
//! asks for, and each read returns the bytes from there.

use embedded_hal::spi::{self, ErrorKind, ErrorType, Operation, SpiDevice};
use o3n_firmware_sim::frame::{BYTES_PER_PIXEL, CMD_CAPTURE, CMD_ROW, HEADER_BYTES};
use semihosting::fs::File;
use semihosting::io::{Read as _, Seek as _, SeekFrom};

/// What the file camera can fail with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, defmt::Format)]
pub enum FileSpiError {
    /// The host file could not be read (short, missing).
    Io,
    /// A command this camera does not know, or a row past its last.
    BadCommand,
}

impl spi::Error for FileSpiError {
    fn kind(&self) -> ErrorKind {
        ErrorKind::Other
    }
}

/// A camera of `width x height` RGB888 pixels whose frame is the file's bytes.
pub struct FileCamera {
    file: File,
    width: u16,
    height: u16,
}

impl FileCamera {
    /// The camera over an open file.
    pub fn new(file: File, width: u16, height: u16) -> Self {
        FileCamera { file, width, height }
    }

    fn command(&mut self, cmd: &[u8]) -> Result<(), FileSpiError> {
        let at = match *cmd {
            [CMD_CAPTURE] => 0,
            [CMD_ROW, lo, hi] if u16::from_le_bytes([lo, hi]) < self.height => {
                let row_bytes = usize::from(self.width) * BYTES_PER_PIXEL;
                HEADER_BYTES + usize::from(u16::from_le_bytes([lo, hi])) * row_bytes
            }
            _ => return Err(FileSpiError::BadCommand),
        };
        self.file.seek(SeekFrom::Start(at as u64)).map_err(|_| FileSpiError::Io)?;
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8]) -> Result<(), FileSpiError> {
        self.file.read_exact(buf).map_err(|_| FileSpiError::Io)
    }
}

impl ErrorType for FileCamera {
    type Error = FileSpiError;
}

impl SpiDevice for FileCamera {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), FileSpiError> {
        for op in ops {
            match op {
                Operation::Write(cmd) => self.command(cmd)?,
                Operation::Read(buf) => self.read(buf)?,
                // Full duplex: the camera answers a command only in the reads after it.
                Operation::Transfer(read, write) => {
                    self.command(write)?;
                    read.fill(0);
                }
                Operation::TransferInPlace(buf) => {
                    self.command(buf)?;
                    buf.fill(0);
                }
                Operation::DelayNs(_) => {}
            }
        }
        Ok(())
    }
}
