//! SDO client (CiA 301 §7.2.4): expedited and segmented upload/download
//! for one server node, with response timeout, retries and abort handling.
//! Fixed-capacity buffers; no allocation.
//!
//! ```
//! use mobiscan_rt_control::sdo::{SdoClient, SdoJob, SdoStep};
//! use mobiscan_shared::canopen::SdoResponse;
//! let mut c = SdoClient::new(5, 50_000_000, 2);
//! let req = c.start(SdoJob::write_u16(0x1017, 0, 50), 0).unwrap();
//! assert_eq!(req.id, 0x605);
//! let step = c.on_response(&SdoResponse::DownloadAck { index: 0x1017, sub: 0 }, 1_000);
//! assert!(matches!(step, SdoStep::Done(Ok(_))));
//! ```

use heapless::Vec as HVec;
use mobiscan_shared::canopen::{CanFrame, SdoRequest, SdoResponse, abort};

/// Largest segmented payload handled.
pub const MAX_DATA: usize = 64;

/// One SDO transfer to perform.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SdoJob {
    /// Expedited download of 1..=4 bytes.
    Write {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Data.
        data: [u8; 4],
        /// Length.
        len: u8,
    },
    /// Segmented download.
    WriteSegmented {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Data.
        data: HVec<u8, MAX_DATA>,
    },
    /// Upload (expedited or segmented, as the server chooses).
    Read {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
}

impl SdoJob {
    /// Writes a u8.
    pub fn write_u8(index: u16, sub: u8, v: u8) -> Self {
        Self::Write {
            index,
            sub,
            data: [v, 0, 0, 0],
            len: 1,
        }
    }
    /// Writes a u16.
    pub fn write_u16(index: u16, sub: u8, v: u16) -> Self {
        let b = v.to_le_bytes();
        Self::Write {
            index,
            sub,
            data: [b[0], b[1], 0, 0],
            len: 2,
        }
    }
    /// Writes a u32.
    pub fn write_u32(index: u16, sub: u8, v: u32) -> Self {
        Self::Write {
            index,
            sub,
            data: v.to_le_bytes(),
            len: 4,
        }
    }
    /// The object addressed.
    pub fn object(&self) -> (u16, u8) {
        match self {
            Self::Write { index, sub, .. }
            | Self::WriteSegmented { index, sub, .. }
            | Self::Read { index, sub } => (*index, *sub),
        }
    }
}

/// A finished transfer's value.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SdoValue {
    /// A download completed.
    Written,
    /// Uploaded bytes.
    Data(HVec<u8, MAX_DATA>),
}

impl SdoValue {
    /// The uploaded bytes as a little-endian u32 (zero-extended).
    pub fn as_u32(&self) -> Option<u32> {
        match self {
            Self::Data(d) if !d.is_empty() && d.len() <= 4 => {
                let mut b = [0u8; 4];
                b[..d.len()].copy_from_slice(d);
                Some(u32::from_le_bytes(b))
            }
            _ => None,
        }
    }
}

/// Why a transfer failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// The server aborted with this code.
    #[error("SDO abort 0x{code:08x} on 0x{index:04x}:{sub}")]
    Abort {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
        /// Abort code.
        code: u32,
    },
    /// No response after all retries.
    #[error("SDO timeout on 0x{index:04x}:{sub}")]
    Timeout {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// The server answered something that does not fit the transfer
    /// (wrong object, toggle, size); the client aborted.
    #[error("SDO protocol error on 0x{index:04x}:{sub}")]
    Protocol {
        /// Index.
        index: u16,
        /// Sub-index.
        sub: u8,
    },
    /// A new job while one is running.
    #[error("SDO client busy")]
    Busy,
}

/// What the caller must do after an event.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SdoStep {
    /// Send this frame.
    Send(CanFrame),
    /// Send this abort frame, and the transfer is over with this error.
    AbortAndDone(CanFrame, SdoError),
    /// The transfer is over.
    Done(Result<SdoValue, SdoError>),
    /// A response that belongs to no transfer: ignore and count it.
    Unexpected,
    /// Nothing to do.
    Idle,
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Phase {
    Idle,
    Initiate,
    DownloadSegments { offset: usize, toggle: bool },
    UploadSegments { toggle: bool, expected: usize },
}

/// An SDO client for one node.
#[derive(Debug, Clone)]
pub struct SdoClient {
    node: u8,
    timeout_ns: u64,
    max_retries: u8,
    job: Option<SdoJob>,
    phase: Phase,
    last_request: Option<CanFrame>,
    sent_at: u64,
    retries: u8,
    upload: HVec<u8, MAX_DATA>,
}

impl SdoClient {
    /// A client for `node`.
    pub fn new(node: u8, timeout_ns: u64, max_retries: u8) -> Self {
        Self {
            node,
            timeout_ns,
            max_retries,
            job: None,
            phase: Phase::Idle,
            last_request: None,
            sent_at: 0,
            retries: 0,
            upload: HVec::new(),
        }
    }

    /// Whether a transfer is running.
    pub fn busy(&self) -> bool {
        self.phase != Phase::Idle
    }

    /// Starts a transfer; returns the first request to send.
    ///
    /// # Errors
    /// [`SdoError::Busy`].
    pub fn start(&mut self, job: SdoJob, now: u64) -> Result<CanFrame, SdoError> {
        if self.busy() {
            return Err(SdoError::Busy);
        }
        let req = match &job {
            SdoJob::Write {
                index,
                sub,
                data,
                len,
            } => SdoRequest::DownloadExpedited {
                index: *index,
                sub: *sub,
                data: *data,
                len: *len,
            },
            SdoJob::WriteSegmented { index, sub, data } => SdoRequest::DownloadInitiate {
                index: *index,
                sub: *sub,
                size: data.len() as u32,
            },
            SdoJob::Read { index, sub } => SdoRequest::UploadInitiate {
                index: *index,
                sub: *sub,
            },
        };
        let frame = req.to_frame(self.node);
        self.job = Some(job);
        self.phase = Phase::Initiate;
        self.last_request = Some(frame);
        self.sent_at = now;
        self.retries = 0;
        self.upload.clear();
        Ok(frame)
    }

    fn finish(&mut self, r: Result<SdoValue, SdoError>) -> SdoStep {
        self.phase = Phase::Idle;
        self.job = None;
        self.last_request = None;
        SdoStep::Done(r)
    }

    fn protocol_abort(&mut self, code: u32) -> SdoStep {
        let (index, sub) = self.job.as_ref().map_or((0, 0), SdoJob::object);
        self.phase = Phase::Idle;
        self.job = None;
        self.last_request = None;
        SdoStep::AbortAndDone(
            SdoRequest::Abort { index, sub, code }.to_frame(self.node),
            SdoError::Protocol { index, sub },
        )
    }

    fn send(&mut self, req: SdoRequest, now: u64) -> SdoStep {
        let f = req.to_frame(self.node);
        self.last_request = Some(f);
        self.sent_at = now;
        self.retries = 0;
        SdoStep::Send(f)
    }

    fn next_download_segment(&mut self, offset: usize, toggle: bool, now: u64) -> SdoStep {
        let Some(SdoJob::WriteSegmented { data, .. }) = &self.job else {
            return self.protocol_abort(abort::GENERAL);
        };
        let n = (data.len() - offset).min(7);
        let mut seg = [0u8; 7];
        seg[..n].copy_from_slice(&data[offset..offset + n]);
        let last = offset + n >= data.len();
        self.phase = Phase::DownloadSegments {
            offset: offset + n,
            toggle,
        };
        self.send(
            SdoRequest::DownloadSegment {
                toggle,
                data: seg,
                len: n as u8,
                last,
            },
            now,
        )
    }

    /// Feeds a response from this node's server.
    pub fn on_response(&mut self, resp: &SdoResponse, now: u64) -> SdoStep {
        let Some(job) = self.job.clone() else {
            return SdoStep::Unexpected;
        };
        let (index, sub) = job.object();
        if let SdoResponse::Abort {
            index: ai,
            sub: asub,
            code,
        } = *resp
        {
            if (ai, asub) != (index, sub)
                && !matches!(
                    self.phase,
                    Phase::DownloadSegments { .. } | Phase::UploadSegments { .. }
                )
            {
                return SdoStep::Unexpected;
            }
            return self.finish(Err(SdoError::Abort { index, sub, code }));
        }
        match (&self.phase, &job, resp) {
            (
                Phase::Initiate,
                SdoJob::Write { .. },
                SdoResponse::DownloadAck { index: i, sub: s },
            ) if (*i, *s) == (index, sub) => self.finish(Ok(SdoValue::Written)),
            (
                Phase::Initiate,
                SdoJob::WriteSegmented { .. },
                SdoResponse::DownloadAck { index: i, sub: s },
            ) if (*i, *s) == (index, sub) => self.next_download_segment(0, false, now),
            (
                Phase::DownloadSegments { offset, toggle },
                SdoJob::WriteSegmented { data, .. },
                SdoResponse::DownloadSegmentAck { toggle: t },
            ) => {
                if *t != *toggle {
                    return self.protocol_abort(abort::TOGGLE);
                }
                if *offset >= data.len() {
                    self.finish(Ok(SdoValue::Written))
                } else {
                    let (o, nt) = (*offset, !*toggle);
                    self.next_download_segment(o, nt, now)
                }
            }
            (
                Phase::Initiate,
                SdoJob::Read { .. },
                SdoResponse::UploadExpedited {
                    index: i,
                    sub: s,
                    data,
                    len,
                },
            ) if (*i, *s) == (index, sub) => {
                let mut v = HVec::new();
                let _ = v.extend_from_slice(&data[..usize::from(*len).min(4)]);
                self.finish(Ok(SdoValue::Data(v)))
            }
            (
                Phase::Initiate,
                SdoJob::Read { .. },
                SdoResponse::UploadInitiate {
                    index: i,
                    sub: s,
                    size,
                },
            ) if (*i, *s) == (index, sub) => {
                let expected = *size as usize;
                if expected > MAX_DATA {
                    return self.protocol_abort(abort::LENGTH_MISMATCH);
                }
                self.phase = Phase::UploadSegments {
                    toggle: false,
                    expected,
                };
                self.send(SdoRequest::UploadSegment { toggle: false }, now)
            }
            (
                Phase::UploadSegments { toggle, expected },
                SdoJob::Read { .. },
                SdoResponse::UploadSegment {
                    toggle: t,
                    data,
                    len,
                    last,
                },
            ) => {
                if *t != *toggle {
                    return self.protocol_abort(abort::TOGGLE);
                }
                if self
                    .upload
                    .extend_from_slice(&data[..usize::from(*len).min(7)])
                    .is_err()
                {
                    return self.protocol_abort(abort::LENGTH_MISMATCH);
                }
                if *last {
                    if *expected != 0 && self.upload.len() != *expected {
                        return self.protocol_abort(abort::LENGTH_MISMATCH);
                    }
                    let v = self.upload.clone();
                    self.finish(Ok(SdoValue::Data(v)))
                } else {
                    let (nt, e) = (!*toggle, *expected);
                    self.phase = Phase::UploadSegments {
                        toggle: nt,
                        expected: e,
                    };
                    self.send(SdoRequest::UploadSegment { toggle: nt }, now)
                }
            }
            (Phase::Idle, _, _) => SdoStep::Unexpected,
            _ => self.protocol_abort(abort::BAD_COMMAND),
        }
    }

    /// Checks the response timeout: resends the last request (up to the
    /// retry limit), then gives up with an abort frame.
    pub fn poll(&mut self, now: u64) -> SdoStep {
        if !self.busy() || now.saturating_sub(self.sent_at) < self.timeout_ns {
            return SdoStep::Idle;
        }
        // Only the initiate request is idempotent; a lost segment aborts.
        if self.phase == Phase::Initiate
            && self.retries < self.max_retries
            && let Some(f) = self.last_request
        {
            self.retries += 1;
            self.sent_at = now;
            return SdoStep::Send(f);
        }
        let (index, sub) = self.job.as_ref().map_or((0, 0), SdoJob::object);
        self.phase = Phase::Idle;
        self.job = None;
        self.last_request = None;
        SdoStep::AbortAndDone(
            SdoRequest::Abort {
                index,
                sub,
                code: abort::TIMEOUT,
            }
            .to_frame(self.node),
            SdoError::Timeout { index, sub },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn segmented_upload_of_a_name() {
        let mut c = SdoClient::new(1, 1000, 0);
        let f = c
            .start(
                SdoJob::Read {
                    index: 0x1008,
                    sub: 0,
                },
                0,
            )
            .unwrap();
        assert_eq!(f.data(), &[0x40, 0x08, 0x10, 0, 0, 0, 0, 0]);
        let s = c.on_response(
            &SdoResponse::UploadInitiate {
                index: 0x1008,
                sub: 0,
                size: 10,
            },
            1,
        );
        let SdoStep::Send(f) = s else { panic!("{s:?}") };
        assert_eq!(f.bytes[0], 0x60);
        let s = c.on_response(
            &SdoResponse::UploadSegment {
                toggle: false,
                data: *b"sim-dri",
                len: 7,
                last: false,
            },
            2,
        );
        let SdoStep::Send(f) = s else { panic!("{s:?}") };
        assert_eq!(f.bytes[0], 0x70);
        let mut d = [0u8; 7];
        d[..3].copy_from_slice(b"ve1");
        let s = c.on_response(
            &SdoResponse::UploadSegment {
                toggle: true,
                data: d,
                len: 3,
                last: true,
            },
            3,
        );
        let SdoStep::Done(Ok(SdoValue::Data(v))) = s else {
            panic!("{s:?}")
        };
        assert_eq!(&v[..], b"sim-drive1");
        assert!(!c.busy());
    }

    #[test]
    fn segmented_download() {
        let mut c = SdoClient::new(2, 1000, 0);
        let mut data = HVec::new();
        data.extend_from_slice(b"0123456789").unwrap();
        let f = c
            .start(
                SdoJob::WriteSegmented {
                    index: 0x2001,
                    sub: 0,
                    data,
                },
                0,
            )
            .unwrap();
        assert_eq!(f.data(), &[0x21, 0x01, 0x20, 0x00, 10, 0, 0, 0]);
        let SdoStep::Send(f) = c.on_response(
            &SdoResponse::DownloadAck {
                index: 0x2001,
                sub: 0,
            },
            1,
        ) else {
            panic!()
        };
        assert_eq!(f.data(), &[0x00, b'0', b'1', b'2', b'3', b'4', b'5', b'6']);
        let SdoStep::Send(f) = c.on_response(&SdoResponse::DownloadSegmentAck { toggle: false }, 2)
        else {
            panic!()
        };
        // toggle 1, 4 unused bytes, last: 0x10 | 4<<1 | 1 = 0x19
        assert_eq!(f.data(), &[0x19, b'7', b'8', b'9', 0, 0, 0, 0]);
        assert_eq!(
            c.on_response(&SdoResponse::DownloadSegmentAck { toggle: true }, 3),
            SdoStep::Done(Ok(SdoValue::Written))
        );
    }

    #[test]
    fn abort_timeout_retry_and_toggle_errors() {
        let mut c = SdoClient::new(3, 100, 1);
        c.start(SdoJob::write_u32(0x1400, 1, 0x8000_0203), 0)
            .unwrap();
        assert_eq!(
            c.start(
                SdoJob::Read {
                    index: 0x1000,
                    sub: 0
                },
                0
            ),
            Err(SdoError::Busy)
        );
        let s = c.on_response(
            &SdoResponse::Abort {
                index: 0x1400,
                sub: 1,
                code: abort::BAD_VALUE,
            },
            5,
        );
        assert_eq!(
            s,
            SdoStep::Done(Err(SdoError::Abort {
                index: 0x1400,
                sub: 1,
                code: abort::BAD_VALUE
            }))
        );
        // Timeout: one retry, then abort.
        c.start(
            SdoJob::Read {
                index: 0x1000,
                sub: 0,
            },
            0,
        )
        .unwrap();
        assert_eq!(c.poll(50), SdoStep::Idle);
        assert!(matches!(c.poll(100), SdoStep::Send(_)));
        let SdoStep::AbortAndDone(f, e) = c.poll(200) else {
            panic!()
        };
        assert_eq!(f.data()[0], 0x80);
        assert_eq!(
            e,
            SdoError::Timeout {
                index: 0x1000,
                sub: 0
            }
        );
        // Stray response.
        assert_eq!(
            c.on_response(&SdoResponse::DownloadAck { index: 1, sub: 1 }, 0),
            SdoStep::Unexpected
        );
        // Wrong toggle in a segmented upload.
        c.start(
            SdoJob::Read {
                index: 0x1008,
                sub: 0,
            },
            0,
        )
        .unwrap();
        let _ = c.on_response(
            &SdoResponse::UploadInitiate {
                index: 0x1008,
                sub: 0,
                size: 20,
            },
            1,
        );
        let s = c.on_response(
            &SdoResponse::UploadSegment {
                toggle: true,
                data: [0; 7],
                len: 7,
                last: false,
            },
            2,
        );
        assert!(matches!(
            s,
            SdoStep::AbortAndDone(_, SdoError::Protocol { .. })
        ));
        // Oversized upload is refused.
        c.start(
            SdoJob::Read {
                index: 0x1008,
                sub: 0,
            },
            0,
        )
        .unwrap();
        let s = c.on_response(
            &SdoResponse::UploadInitiate {
                index: 0x1008,
                sub: 0,
                size: 1000,
            },
            1,
        );
        assert!(matches!(s, SdoStep::AbortAndDone(..)));
    }
}
