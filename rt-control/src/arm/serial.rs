//! Serial-port backend for the arm link, on the `serialport` crate (raw
//! mode, 8N1, no flow control). Reads only what `bytes_to_read` reports, so
//! the cycle never waits and never takes the allocating timeout path.
//!
//! ```no_run
//! use mobiscan_rt_control::arm::{ArmLink, serial::SerialLink};
//! let mut link = SerialLink::builder("/dev/ttyUSB0", 1_000_000).open().unwrap();
//! let mut buf = [0u8; 256];
//! let _n = link.read(&mut buf).unwrap();
//! ```

use super::{ArmLink, LinkError};
use serialport::SerialPort;
use std::io::{ErrorKind, Read, Write};
use std::time::Duration;

/// Builder for [`SerialLink`].
#[derive(Debug, Clone)]
pub struct SerialLinkBuilder {
    path: String,
    baud: u32,
}

/// Why the port did not open.
#[derive(Debug, thiserror::Error)]
#[error("cannot open serial port {path}: {cause}")]
pub struct OpenError {
    /// Device path.
    pub path: String,
    /// Cause (shown in the message, not chained).
    pub cause: serialport::Error,
}

impl SerialLinkBuilder {
    /// Opens the port.
    ///
    /// # Errors
    /// [`OpenError`].
    pub fn open(self) -> Result<SerialLink, OpenError> {
        let port = serialport::new(&self.path, self.baud)
            .timeout(Duration::ZERO)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .open_native()
            .map_err(|cause| OpenError {
                path: self.path.clone(),
                cause,
            })?;
        // Bytes a previous user of the port left unread are not ours: the
        // protocol starts with our Hello. (Best effort: a port that cannot
        // be flushed is still usable, and the framing resynchronises.)
        let _ = SerialPort::clear(&port, serialport::ClearBuffer::Input);
        Ok(SerialLink { port })
    }
}

/// An open serial port.
#[derive(Debug)]
pub struct SerialLink {
    port: serialport::TTYPort,
}

impl SerialLink {
    /// Starts a builder.
    pub fn builder(path: &str, baud: u32) -> SerialLinkBuilder {
        SerialLinkBuilder {
            path: path.to_string(),
            baud,
        }
    }
}

fn map_io(e: std::io::Error) -> LinkError {
    match e.kind() {
        ErrorKind::BrokenPipe | ErrorKind::NotConnected | ErrorKind::UnexpectedEof => {
            LinkError::Disconnected
        }
        _ if e.raw_os_error() == Some(libc::EIO) => LinkError::Disconnected,
        _ => LinkError::Io(e),
    }
}

impl ArmLink for SerialLink {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, LinkError> {
        let avail = match self.port.bytes_to_read() {
            Ok(n) => n as usize,
            Err(_) => return Err(LinkError::Disconnected),
        };
        if avail == 0 {
            return Ok(0);
        }
        let n = avail.min(buf.len());
        match self.port.read(&mut buf[..n]) {
            Ok(0) => Err(LinkError::Disconnected),
            Ok(k) => Ok(k),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                Ok(0)
            }
            Err(e) => Err(map_io(e)),
        }
    }

    fn write(&mut self, bytes: &[u8]) -> Result<usize, LinkError> {
        if bytes.is_empty() {
            return Ok(0);
        }
        match self.port.write(bytes) {
            Ok(k) => Ok(k),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                Ok(0)
            }
            Err(e) => Err(map_io(e)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pty_pair_carries_bytes_both_ways() {
        let (mut master, slave) = serialport::TTYPort::pair().unwrap();
        let name = slave.name().unwrap();
        let mut link = SerialLink::builder(&name, 115_200).open().unwrap();
        master.write_all(&[0x11, 0x00, 0x22]).unwrap();
        let mut buf = [0u8; 8];
        let mut got = Vec::new();
        for _ in 0..200 {
            let n = link.read(&mut buf).unwrap();
            got.extend_from_slice(&buf[..n]);
            if got.len() >= 3 {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        assert_eq!(got, vec![0x11, 0x00, 0x22]);
        assert_eq!(link.write(&[7, 8]).unwrap(), 2);
        master.set_timeout(Duration::from_secs(2)).unwrap();
        let mut back = [0u8; 2];
        master.read_exact(&mut back).unwrap();
        assert_eq!(back, [7, 8]);
        drop(slave);
    }
}
