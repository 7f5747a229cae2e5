//! The crash-tolerant log reader: scans records linearly (never needs the
//! summary or footer), checks every chunk's CRC, and counts and explains
//! the damaged tail of a log cut off by `kill -9` instead of failing.

use super::cdr::{
    CdrError, decode_event, decode_frame_header, decode_lidar, decode_points, decode_pose_stamped,
    decode_robot_state,
};
use super::topics;
use crate::frame::{FrameHeader, LidarScanMsg, MissionEvent, RobotState, ScanPoint};
use crate::pose::Pose3;
use std::collections::{HashMap, VecDeque};
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

/// One scanner frame read back from a log.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedFrame {
    /// The header as published.
    pub header: FrameHeader,
    /// The points (`header.point_count` of them).
    pub points: Vec<ScanPoint>,
}

/// One item of a log, in file order.
#[derive(Debug, Clone, PartialEq)]
pub enum LogItem {
    /// A scanner frame (header and points both present and consistent).
    Frame(RecordedFrame),
    /// A tracker sample: host time ns, `tracker_from_marker`.
    TrackerPose(u64, Pose3),
    /// A LiDAR scan.
    Lidar(Box<LidarScanMsg>),
    /// A mission event.
    Event(MissionEvent),
    /// A robot state.
    RobotState(RobotState),
}

/// What the reader found, including damage.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReadStats {
    /// Chunks read completely with a matching CRC.
    pub chunks_ok: u64,
    /// Chunks skipped because their CRC or content was bad.
    pub chunks_bad: u64,
    /// The file ended inside a record (a crash, `kill -9`, a cut copy).
    pub truncated_tail: bool,
    /// Bytes at the end that could not be used.
    pub bytes_lost: u64,
    /// The footer was present (the writer finished cleanly).
    pub has_footer: bool,
    /// Frames read.
    pub frames: u64,
    /// Frames of which a part (header or points) was missing or inconsistent.
    pub frames_incomplete: u64,
    /// Messages that could not be decoded.
    pub messages_bad: u64,
    /// Messages on unknown channels or topics (skipped).
    pub messages_unknown: u64,
    /// Descriptions of each problem (file and byte offset), at most 32.
    pub problems: Vec<String>,
}

impl ReadStats {
    fn problem(&mut self, s: String) {
        if self.problems.len() < 32 {
            self.problems.push(s);
        }
    }
}

/// Why a log could not be opened at all.
#[derive(Debug, thiserror::Error)]
pub enum ReadLogError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The log.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The file does not start with the MCAP magic.
    #[error("{path}: byte 0: not an MCAP file (bad magic)")]
    NotMcap {
        /// The log.
        path: PathBuf,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Topic {
    Points,
    Header,
    ScannerPose,
    TrackerPose,
    Lidar,
    Events,
    State,
}

pub(super) fn topic_of(name: &str) -> Option<Topic> {
    Some(match name {
        topics::POINTS => Topic::Points,
        topics::FRAME_HEADER => Topic::Header,
        topics::SCANNER_POSE => Topic::ScannerPose,
        topics::TRACKER_POSE => Topic::TrackerPose,
        topics::LIDAR => Topic::Lidar,
        topics::EVENTS => Topic::Events,
        topics::ROBOT_STATE => Topic::State,
        _ => return None,
    })
}

/// Streams a log record by record (bounded memory: one chunk at a time).
#[derive(Debug)]
pub struct LogReader {
    path: PathBuf,
    file: LogInput,
    len: u64,
    offset: u64,
    done: bool,
    channels: HashMap<u16, Topic>,
    pending: Option<FrameHeader>,
    queue: VecDeque<LogItem>,
    body: Vec<u8>,
    stats: ReadStats,
}

pub(super) const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

pub(super) const OP_FOOTER: u8 = 0x02;
pub(super) const OP_SCHEMA: u8 = 0x03;
pub(super) const OP_CHANNEL: u8 = 0x04;
pub(super) const OP_MESSAGE: u8 = 0x05;
pub(super) const OP_CHUNK: u8 = 0x06;

/// Walks the fields of an MCAP record body, checking that every length
/// prefix fits in what is left.
struct Fields<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Fields<'a> {
    fn skip(&mut self, n: usize) -> Result<(), &'static str> {
        let end = self.at.checked_add(n).ok_or("length overflows")?;
        if end > self.b.len() {
            return Err("a length prefix claims more bytes than the record holds");
        }
        self.at = end;
        Ok(())
    }
    fn u32_len(&mut self) -> Result<usize, &'static str> {
        let at = self.at;
        self.skip(4)?;
        let mut l = [0u8; 4];
        l.copy_from_slice(&self.b[at..at + 4]);
        usize::try_from(u32::from_le_bytes(l)).map_err(|_| "length overflows")
    }
    fn u64_len(&mut self) -> Result<usize, &'static str> {
        let at = self.at;
        self.skip(8)?;
        let mut l = [0u8; 8];
        l.copy_from_slice(&self.b[at..at + 8]);
        usize::try_from(u64::from_le_bytes(l)).map_err(|_| "length overflows")
    }
    /// A string or a byte array with a u32 length prefix.
    fn prefixed(&mut self) -> Result<&'a [u8], &'static str> {
        let n = self.u32_len()?;
        let at = self.at;
        self.skip(n)?;
        Ok(&self.b[at..at + n])
    }
    /// A `map<string, string>` (u32 byte length, then the entries).
    fn string_map(&mut self) -> Result<(), &'static str> {
        let entries = self.prefixed()?;
        let mut inner = Fields { b: entries, at: 0 };
        while inner.at < entries.len() {
            inner.prefixed()?;
            inner.prefixed()?;
        }
        Ok(())
    }
}

/// Checks the length prefixes of a record the reader hands to the mcap
/// crate (see [`LogReader::read_record`]); for a chunk, also those of every
/// record inside it.
pub(super) fn check_record(op: u8, body: &[u8]) -> Result<(), &'static str> {
    let mut f = Fields { b: body, at: 0 };
    match op {
        OP_SCHEMA => {
            f.skip(2)?;
            f.prefixed()?;
            f.prefixed()?;
            f.prefixed()?;
        }
        OP_CHANNEL => {
            f.skip(4)?;
            f.prefixed()?;
            f.prefixed()?;
            f.string_map()?;
        }
        OP_MESSAGE => f.skip(22)?,
        OP_FOOTER => f.skip(20)?,
        OP_CHUNK => {
            f.skip(28)?;
            let compression = f.prefixed()?;
            let n = f.u64_len()?;
            let at = f.at;
            f.skip(n)?;
            if !compression.is_empty() {
                // Not visible before decompression; the writer never
                // compresses, and this build of mcap cannot decompress.
                return Ok(());
            }
            let records = &body[at..at + n];
            let mut r = Fields { b: records, at: 0 };
            while r.at < records.len() {
                let op_at = r.at;
                r.skip(1)?;
                let len = r.u64_len()?;
                let start = r.at;
                r.skip(len)?;
                match records[op_at] {
                    inner @ (OP_SCHEMA | OP_CHANNEL | OP_MESSAGE) => {
                        check_record(inner, &records[start..start + len])?;
                    }
                    _ => return Err("a chunk may hold only schemas, channels and messages"),
                }
            }
        }
        _ => {}
    }
    Ok(())
}

/// Where a [`LogReader`] reads from: a file, or bytes already in memory.
#[derive(Debug)]
enum LogInput {
    File(BufReader<File>),
    Bytes(std::io::Cursor<Vec<u8>>),
}

impl Read for LogInput {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        match self {
            Self::File(f) => f.read(buf),
            Self::Bytes(b) => b.read(buf),
        }
    }
}

impl LogReader {
    /// Opens a log and checks its magic.
    ///
    /// # Errors
    /// [`ReadLogError`] when the file cannot be read or is not MCAP;
    /// damage after the magic is reported by [`LogReader::stats`].
    pub fn open(path: &Path) -> Result<Self, ReadLogError> {
        let io = |source| ReadLogError::Io {
            path: path.to_path_buf(),
            source,
        };
        let f = File::open(path).map_err(io)?;
        let len = f.metadata().map_err(io)?.len();
        Self::start(
            path.to_path_buf(),
            LogInput::File(BufReader::with_capacity(1 << 20, f)),
            len,
        )
    }

    /// Reads a log held in memory; `name` names it in messages. The same
    /// reader as [`LogReader::open`] (used by fuzzing and tests).
    ///
    /// # Errors
    /// [`ReadLogError::NotMcap`] when the bytes do not start with the magic.
    pub fn from_bytes(name: &str, bytes: Vec<u8>) -> Result<Self, ReadLogError> {
        let len = bytes.len() as u64;
        Self::start(
            PathBuf::from(name),
            LogInput::Bytes(std::io::Cursor::new(bytes)),
            len,
        )
    }

    fn start(path: PathBuf, mut file: LogInput, len: u64) -> Result<Self, ReadLogError> {
        let mut m = [0u8; 8];
        if len < 8 || file.read_exact(&mut m).is_err() || &m != MAGIC {
            return Err(ReadLogError::NotMcap { path });
        }
        Ok(Self {
            path,
            file,
            len,
            offset: 8,
            done: false,
            channels: HashMap::new(),
            pending: None,
            queue: VecDeque::new(),
            body: Vec::new(),
            stats: ReadStats::default(),
        })
    }

    /// What was read and what was damaged so far (complete after
    /// [`LogReader::next_item`] returned `None`).
    pub fn stats(&self) -> &ReadStats {
        &self.stats
    }

    /// The next item, `None` at the end of the usable data.
    pub fn next_item(&mut self) -> Option<LogItem> {
        loop {
            if let Some(item) = self.queue.pop_front() {
                return Some(item);
            }
            if self.done {
                if self.pending.take().is_some() {
                    self.stats.frames_incomplete += 1;
                }
                return None;
            }
            self.read_record();
        }
    }

    fn truncated(&mut self, what: &str) {
        self.stats.truncated_tail = true;
        self.stats.bytes_lost = self.len.saturating_sub(self.offset);
        let msg = format!(
            "{}: byte {}: {what}; the last {} bytes are lost",
            self.path.display(),
            self.offset,
            self.stats.bytes_lost
        );
        self.stats.problem(msg);
        self.done = true;
    }

    // Reads one top-level record and queues what it yields.
    fn read_record(&mut self) {
        let remaining = self.len.saturating_sub(self.offset);
        if remaining == 0 {
            self.truncated("file ends without a footer");
            return;
        }
        let mut head = [0u8; 9];
        if remaining < 9 || self.file.read_exact(&mut head).is_err() {
            self.truncated("record header cut off");
            return;
        }
        let op = head[0];
        let mut l = [0u8; 8];
        l.copy_from_slice(&head[1..]);
        let body_len = u64::from_le_bytes(l);
        if body_len > remaining - 9 {
            self.truncated(&format!(
                "record (opcode 0x{op:02x}) of {body_len} bytes cut off"
            ));
            return;
        }
        let Ok(n) = usize::try_from(body_len) else {
            self.truncated("record too large");
            return;
        };
        let mut body = std::mem::take(&mut self.body);
        body.resize(n, 0);
        if let Err(e) = self.file.read_exact(&mut body) {
            self.truncated(&format!("read failed: {e}"));
            self.body = body;
            return;
        }
        let at = self.offset;
        self.offset += 9 + body_len;
        // Only the records the reader uses are parsed, and only once their
        // length prefixes are known to fit: the mcap crate reserves what a
        // string or byte-array prefix claims before reading it, so a 1 KiB
        // record could otherwise ask for gigabytes (found by fuzzing).
        if !matches!(op, OP_FOOTER | OP_CHANNEL | OP_MESSAGE | OP_CHUNK) {
            self.body = body;
            return;
        }
        if let Err(e) = check_record(op, &body) {
            self.stats.messages_bad += 1;
            let msg = format!(
                "{}: byte {at}: bad record (opcode 0x{op:02x}): {e}",
                self.path.display()
            );
            self.stats.problem(msg);
            if op == OP_CHUNK {
                self.stats.chunks_bad += 1;
                if self.pending.take().is_some() {
                    self.stats.frames_incomplete += 1;
                }
            }
            self.body = body;
            return;
        }
        match mcap::read::parse_record(op, &body) {
            Ok(mcap::records::Record::Footer(_)) => {
                self.stats.has_footer = true;
                self.done = true;
            }
            Ok(mcap::records::Record::Chunk { header, data }) => self.read_chunk(at, header, &data),
            Ok(rec) => {
                if let Err(e) = self.take_record(rec) {
                    self.stats.messages_bad += 1;
                    let msg = format!("{}: byte {at}: {e}", self.path.display());
                    self.stats.problem(msg);
                }
            }
            Err(e) => {
                self.stats.messages_bad += 1;
                let msg = format!(
                    "{}: byte {at}: bad record (opcode 0x{op:02x}): {e}",
                    self.path.display()
                );
                self.stats.problem(msg);
            }
        }
        self.body = body;
    }

    fn read_chunk(&mut self, at: u64, header: mcap::records::ChunkHeader, data: &[u8]) {
        // Decode the whole chunk first: a chunk whose CRC fails is skipped
        // entirely rather than partly used.
        let records: Result<Vec<_>, _> = match mcap::read::ChunkReader::new(header, data) {
            Ok(r) => r.collect(),
            Err(e) => Err(e),
        };
        match records {
            Ok(records) => {
                self.stats.chunks_ok += 1;
                for rec in records {
                    if let Err(e) = self.take_record(rec) {
                        self.stats.messages_bad += 1;
                        let msg = format!("{}: chunk at byte {at}: {e}", self.path.display());
                        self.stats.problem(msg);
                    }
                }
            }
            Err(e) => {
                self.stats.chunks_bad += 1;
                let msg = format!("{}: chunk at byte {at}: skipped: {e}", self.path.display());
                self.stats.problem(msg);
                // A frame split across a lost chunk must not be completed
                // with parts from elsewhere.
                if self.pending.take().is_some() {
                    self.stats.frames_incomplete += 1;
                }
            }
        }
    }

    fn take_record(&mut self, rec: mcap::records::Record<'_>) -> Result<(), CdrError> {
        use mcap::records::Record;
        match rec {
            Record::Channel(c) => {
                if let Some(t) = topic_of(&c.topic) {
                    self.channels.insert(c.id, t);
                }
                Ok(())
            }
            Record::Message { header, data } => self.take_message(header, &data),
            _ => Ok(()),
        }
    }

    fn take_message(
        &mut self,
        header: mcap::records::MessageHeader,
        data: &[u8],
    ) -> Result<(), CdrError> {
        let Some(&topic) = self.channels.get(&header.channel_id) else {
            self.stats.messages_unknown += 1;
            return Ok(());
        };
        match topic {
            Topic::Header => {
                let h = decode_frame_header(data)?;
                if self.pending.replace(h).is_some() {
                    self.stats.frames_incomplete += 1;
                }
            }
            Topic::Points => {
                let mut points = Vec::new();
                decode_points(data, &mut points)?;
                match self.pending.take() {
                    Some(h)
                        if h.frame_id as u32 == header.sequence
                            && h.point_count as usize == points.len() =>
                    {
                        self.stats.frames += 1;
                        self.queue
                            .push_back(LogItem::Frame(RecordedFrame { header: h, points }));
                    }
                    _ => {
                        self.stats.frames_incomplete += 1;
                        return Err(CdrError::Content(
                            "points without a matching frame header (frame skipped)",
                        ));
                    }
                }
            }
            // The frame's pose is also in its header; the PoseStamped is for viewers.
            Topic::ScannerPose => {
                decode_pose_stamped(data)?;
            }
            Topic::TrackerPose => {
                let (t, p) = decode_pose_stamped(data)?;
                self.queue.push_back(LogItem::TrackerPose(t, p));
            }
            Topic::Lidar => {
                let m = decode_lidar(data)?;
                self.queue.push_back(LogItem::Lidar(Box::new(m)));
            }
            Topic::Events => {
                let e = decode_event(data)?;
                self.queue.push_back(LogItem::Event(e));
            }
            Topic::State => {
                let s = decode_robot_state(data)?;
                self.queue.push_back(LogItem::RobotState(s));
            }
        }
        Ok(())
    }
}

/// Reads a whole log into memory: its items in file order and the stats.
///
/// # Errors
/// [`ReadLogError`] (see [`LogReader::open`]).
pub fn read_log(path: &Path) -> Result<(Vec<LogItem>, ReadStats), ReadLogError> {
    let mut r = LogReader::open(path)?;
    let mut items = Vec::new();
    while let Some(i) = r.next_item() {
        items.push(i);
    }
    Ok((items, r.stats.clone()))
}
