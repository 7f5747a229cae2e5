//! The arm link: a non-blocking byte transport ([`ArmLink`]) with a
//! serial-port backend ([`serial::SerialLink`]), and the protocol client
//! ([`client::ArmClient`]) speaking the framed protocol of
//! `docs/arm-protocol.md`.
//!
//! ```
//! use mobiscan_rt_control::arm::{ArmLink, MemoryLink};
//! let mut link = MemoryLink::default();
//! link.write(&[1, 2, 3]).unwrap();
//! assert_eq!(link.written, vec![1, 2, 3]);
//! link.incoming.extend([9, 8]);
//! let mut buf = [0u8; 4];
//! assert_eq!(link.read(&mut buf).unwrap(), 2);
//! ```

pub mod client;
pub mod serial;

/// Why a link operation failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The device went away (unplugged, hung up).
    #[error("arm link disconnected")]
    Disconnected,
    /// Any other OS error.
    #[error("arm link I/O error: {0}")]
    Io(std::io::Error),
}

/// A non-blocking byte stream to the arm controller.
pub trait ArmLink {
    /// Reads what is available (0 when nothing is).
    ///
    /// # Errors
    /// [`LinkError`].
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, LinkError>;
    /// Writes as much as the link accepts now.
    ///
    /// # Errors
    /// [`LinkError`].
    fn write(&mut self, bytes: &[u8]) -> Result<usize, LinkError>;
}

impl<L: ArmLink + ?Sized> ArmLink for Box<L> {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, LinkError> {
        (**self).read(buf)
    }
    fn write(&mut self, bytes: &[u8]) -> Result<usize, LinkError> {
        (**self).write(bytes)
    }
}

/// An in-memory link for tests and replay.
#[derive(Debug, Default, Clone)]
pub struct MemoryLink {
    /// Bytes the controller wrote.
    pub written: Vec<u8>,
    /// Bytes waiting to be read.
    pub incoming: std::collections::VecDeque<u8>,
}

impl ArmLink for MemoryLink {
    fn read(&mut self, buf: &mut [u8]) -> Result<usize, LinkError> {
        let mut n = 0;
        while n < buf.len() {
            let Some(b) = self.incoming.pop_front() else {
                break;
            };
            buf[n] = b;
            n += 1;
        }
        Ok(n)
    }

    fn write(&mut self, bytes: &[u8]) -> Result<usize, LinkError> {
        self.written.extend_from_slice(bytes);
        Ok(bytes.len())
    }
}
