//! Input traces: every cycle's inputs and a hash of its outputs, recorded
//! without allocation into a buffer reserved at start-up, and replayed into
//! a fresh controller to check that the outputs are bit-identical.
//!
//! File layout (little-endian): `"MSTRACE3"`, `u32` length + robot config
//! YAML, `u32` length + run options, then one record per cycle: `"CYC1"`,
//! cycle `u64`, now `u64`, late `u64`, flags `u8` (bit 0 arm error, bit 1
//! a tracker fix follows the commands: host time `u64`, translation 3 ×
//! `f64`, quaternion x y z w 4 × `f64`), CAN
//! send errors `u32`, `u16` CAN count and items (tag `u8`: 0 frame then a
//! 16-byte can_frame, 1 malformed, 2 receive error), `u16` arm byte count
//! and bytes, `u8` LiDAR count and (`u16` length, bytes) each, `u8` command
//! count and codes, [the tracker fix,] output hash `u64`.
//!
//! ```
//! use mobiscan_rt_control::trace::{TraceWriter, TraceReader};
//! use mobiscan_rt_control::controller::{CycleInput, RunOptions};
//! let mut w = TraceWriter::with_capacity(1 << 16, "cycle: {}", &RunOptions::default());
//! w.record(&CycleInput { cycle: 0, now_ns: 5, ..CycleInput::EMPTY }, 42);
//! let r = TraceReader::parse(w.bytes().to_vec()).unwrap();
//! let cycles: Vec<_> = r.cycles().collect::<Result<_, _>>().unwrap();
//! assert_eq!((cycles[0].now_ns, cycles[0].out_hash), (5, 42));
//! ```

use crate::controller::{Command, CycleInput, LidarBuf, RunOptions, RxCan, Step, TrackerFix};
use mobiscan_shared::canopen::CanFrame;
use mobiscan_shared::mobile::Pose2;

const MAGIC: &[u8; 8] = b"MSTRACE3";
const FLAG_ARM_ERROR: u8 = 1;
const FLAG_TRACKER: u8 = 2;
const FIX_LEN: usize = 8 + 7 * 8;
const CYCLE_MAGIC: &[u8; 4] = b"CYC1";

/// Records cycles into a pre-reserved buffer.
#[derive(Debug)]
pub struct TraceWriter {
    buf: Vec<u8>,
    truncated: bool,
}

fn encode_options(o: &RunOptions, out: &mut Vec<u8>) {
    out.push(u8::from(o.exit_when_done));
    for v in [o.initial_pose.x, o.initial_pose.y, o.initial_pose.theta] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.push(o.scripted.len() as u8);
    for (t, c) in &o.scripted {
        out.extend_from_slice(&t.to_le_bytes());
        out.push(c.code());
    }
    out.extend_from_slice(&(o.steps.len() as u32).to_le_bytes());
    for s in &o.steps {
        let (tag, vals): (u8, [f64; 6]) = match *s {
            Step::Base(p) => (0, [p.x, p.y, p.theta, 0.0, 0.0, 0.0]),
            Step::ArmJoints(q) => (1, q),
            Step::ArmLine(p) => (2, [p[0], p[1], p[2], 0.0, 0.0, 0.0]),
            Step::Wait(t) => (3, [t, 0.0, 0.0, 0.0, 0.0, 0.0]),
        };
        out.push(tag);
        for v in vals {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
}

impl TraceWriter {
    /// Reserves `capacity` bytes and writes the header.
    pub fn with_capacity(capacity: usize, config_yaml: &str, opts: &RunOptions) -> Self {
        let mut buf = Vec::with_capacity(capacity.max(4096));
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&(config_yaml.len() as u32).to_le_bytes());
        buf.extend_from_slice(config_yaml.as_bytes());
        let mut o = Vec::new();
        encode_options(opts, &mut o);
        buf.extend_from_slice(&(o.len() as u32).to_le_bytes());
        buf.extend_from_slice(&o);
        Self {
            buf,
            truncated: false,
        }
    }

    /// Whether records were dropped because the buffer was full.
    pub fn truncated(&self) -> bool {
        self.truncated
    }

    /// The trace so far.
    pub fn bytes(&self) -> &[u8] {
        &self.buf
    }

    /// Appends one cycle (never reallocates: drops it and marks the trace
    /// truncated when it does not fit).
    pub fn record(&mut self, inp: &CycleInput<'_>, out_hash: u64) {
        if self.truncated {
            return;
        }
        let need = 4
            + 24
            + 1
            + 4
            + 2
            + inp.can.len() * 17
            + 2
            + inp.arm.len()
            + 1
            + inp.lidar.iter().map(|d| 2 + d.len()).sum::<usize>()
            + 1
            + inp.commands.len()
            + inp.tracker.map_or(0, |_| FIX_LEN)
            + 8;
        if self.buf.capacity() - self.buf.len() < need {
            self.truncated = true;
            return;
        }
        let b = &mut self.buf;
        b.extend_from_slice(CYCLE_MAGIC);
        b.extend_from_slice(&inp.cycle.to_le_bytes());
        b.extend_from_slice(&inp.now_ns.to_le_bytes());
        b.extend_from_slice(&inp.late_ns.to_le_bytes());
        b.push(
            (u8::from(inp.arm_error) * FLAG_ARM_ERROR)
                | (u8::from(inp.tracker.is_some()) * FLAG_TRACKER),
        );
        b.extend_from_slice(&inp.can_send_errors.to_le_bytes());
        b.extend_from_slice(&(inp.can.len() as u16).to_le_bytes());
        for rx in inp.can {
            match rx {
                RxCan::Frame(f) => {
                    b.push(0);
                    b.extend_from_slice(&f.to_linux_bytes());
                }
                RxCan::Malformed => b.push(1),
                RxCan::RecvError => b.push(2),
                RxCan::ErrorFrame(class) => {
                    b.push(3);
                    b.extend_from_slice(&class.to_le_bytes());
                }
            }
        }
        b.extend_from_slice(&(inp.arm.len() as u16).to_le_bytes());
        b.extend_from_slice(inp.arm);
        b.push(inp.lidar.len() as u8);
        for d in inp.lidar {
            b.extend_from_slice(&(d.len() as u16).to_le_bytes());
            b.extend_from_slice(d);
        }
        b.push(inp.commands.len() as u8);
        for c in inp.commands {
            b.push(c.code());
        }
        if let Some(f) = &inp.tracker {
            b.extend_from_slice(&f.host_ns.to_le_bytes());
            let p = &f.world_from_scanner;
            for v in p.translation.iter().chain(&p.rotation) {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b.extend_from_slice(&out_hash.to_le_bytes());
    }
}

/// A trace that does not parse.
#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    /// Bad magic or header.
    #[error("not a mobiscan trace (bad header)")]
    BadHeader,
    /// A record cut short or malformed at this byte offset.
    #[error("trace record malformed at byte {0}")]
    BadRecord(usize),
}

/// One recorded cycle.
#[derive(Debug, Clone)]
pub struct RecordedCycle {
    /// Cycle index.
    pub cycle: u64,
    /// Time, ns.
    pub now_ns: u64,
    /// Lateness, ns.
    pub late_ns: u64,
    /// Arm error flag.
    pub arm_error: bool,
    /// CAN send errors of the previous cycle.
    pub can_send_errors: u32,
    /// CAN receptions.
    pub can: Vec<RxCan>,
    /// Arm bytes.
    pub arm: Vec<u8>,
    /// LiDAR datagrams.
    pub lidar: Vec<LidarBuf>,
    /// Commands.
    pub commands: Vec<Command>,
    /// The tracker fix.
    pub tracker: Option<TrackerFix>,
    /// Hash of the recorded outputs.
    pub out_hash: u64,
}

impl RecordedCycle {
    /// The cycle input view.
    pub fn input(&self) -> CycleInput<'_> {
        CycleInput {
            cycle: self.cycle,
            now_ns: self.now_ns,
            late_ns: self.late_ns,
            can: &self.can,
            arm: &self.arm,
            arm_error: self.arm_error,
            can_send_errors: self.can_send_errors,
            lidar: &self.lidar,
            commands: &self.commands,
            tracker: self.tracker,
        }
    }
}

/// A parsed trace.
#[derive(Debug)]
pub struct TraceReader {
    data: Vec<u8>,
    body: usize,
    config_yaml: String,
    options: RunOptions,
}

struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        let s = self.b.get(self.pos..self.pos.checked_add(n)?)?;
        self.pos += n;
        Some(s)
    }
    fn u8(&mut self) -> Option<u8> {
        self.take(1).map(|s| s[0])
    }
    fn u16(&mut self) -> Option<u16> {
        self.take(2).map(|s| u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn u64(&mut self) -> Option<u64> {
        let s = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(s);
        Some(u64::from_le_bytes(a))
    }
    fn f64(&mut self) -> Option<f64> {
        self.u64().map(f64::from_bits)
    }
}

impl TraceReader {
    /// Parses the header.
    ///
    /// # Errors
    /// [`TraceError::BadHeader`].
    pub fn parse(data: Vec<u8>) -> Result<Self, TraceError> {
        let mut c = Cursor { b: &data, pos: 0 };
        if c.take(8) != Some(&MAGIC[..]) {
            return Err(TraceError::BadHeader);
        }
        let n = c.u32().ok_or(TraceError::BadHeader)? as usize;
        let yaml = c.take(n).ok_or(TraceError::BadHeader)?;
        let config_yaml = String::from_utf8(yaml.to_vec()).map_err(|_| TraceError::BadHeader)?;
        let on = c.u32().ok_or(TraceError::BadHeader)? as usize;
        let ob = c.take(on).ok_or(TraceError::BadHeader)?;
        let options = Self::parse_options(ob).ok_or(TraceError::BadHeader)?;
        let body = c.pos;
        Ok(Self {
            data,
            body,
            config_yaml,
            options,
        })
    }

    fn parse_options(b: &[u8]) -> Option<RunOptions> {
        let mut c = Cursor { b, pos: 0 };
        let mut o = RunOptions {
            exit_when_done: c.u8()? != 0,
            ..RunOptions::default()
        };
        o.initial_pose = Pose2 {
            x: c.f64()?,
            y: c.f64()?,
            theta: c.f64()?,
        };
        let ns = c.u8()?;
        for _ in 0..ns {
            let t = c.u64()?;
            o.scripted.push((t, Command::from_code(c.u8()?))).ok()?;
        }
        let n = c.u32()? as usize;
        // A step is a tag and six f64: a count the bytes left cannot hold
        // is refused before anything is reserved for it.
        if n > crate::controller::MAX_STEPS || n.checked_mul(1 + 6 * 8)? > c.b.len() - c.pos {
            return None;
        }
        o.steps.reserve_exact(n);
        for _ in 0..n {
            let tag = c.u8()?;
            let mut v = [0.0; 6];
            for x in &mut v {
                *x = c.f64()?;
            }
            let s = match tag {
                0 => Step::Base(Pose2 {
                    x: v[0],
                    y: v[1],
                    theta: v[2],
                }),
                1 => Step::ArmJoints(v),
                2 => Step::ArmLine([v[0], v[1], v[2]]),
                3 => Step::Wait(v[0]),
                _ => return None,
            };
            o.steps.push(s);
        }
        Some(o)
    }

    /// The robot configuration the run used.
    pub fn config_yaml(&self) -> &str {
        &self.config_yaml
    }

    /// The run options the run used.
    pub fn options(&self) -> &RunOptions {
        &self.options
    }

    /// Iterates over the recorded cycles.
    pub fn cycles(&self) -> impl Iterator<Item = Result<RecordedCycle, TraceError>> + '_ {
        let mut c = Cursor {
            b: &self.data,
            pos: self.body,
        };
        let mut failed = false;
        core::iter::from_fn(move || {
            if failed || c.pos >= c.b.len() {
                return None;
            }
            let start = c.pos;
            let r = Self::record(&mut c);
            if r.is_none() {
                failed = true;
            }
            Some(r.ok_or(TraceError::BadRecord(start)))
        })
    }

    fn record(c: &mut Cursor<'_>) -> Option<RecordedCycle> {
        if c.take(4)? != CYCLE_MAGIC {
            return None;
        }
        let cycle = c.u64()?;
        let now_ns = c.u64()?;
        let late_ns = c.u64()?;
        let flags = c.u8()?;
        let arm_error = flags & FLAG_ARM_ERROR != 0;
        let can_send_errors = c.u32()?;
        let n = c.u16()?;
        let mut can = Vec::with_capacity(usize::from(n));
        for _ in 0..n {
            can.push(match c.u8()? {
                0 => RxCan::Frame(CanFrame::from_linux_bytes(c.take(16)?).ok()?),
                1 => RxCan::Malformed,
                2 => RxCan::RecvError,
                3 => RxCan::ErrorFrame(c.u32()?),
                _ => return None,
            });
        }
        let an = c.u16()?;
        let arm = c.take(usize::from(an))?.to_vec();
        let ln = c.u8()?;
        let mut lidar = Vec::new();
        for _ in 0..ln {
            let len = c.u16()?;
            let mut d = LidarBuf::new();
            d.extend_from_slice(c.take(usize::from(len))?).ok()?;
            lidar.push(d);
        }
        let cn = c.u8()?;
        let mut commands = Vec::new();
        for _ in 0..cn {
            commands.push(Command::from_code(c.u8()?));
        }
        let tracker = if flags & FLAG_TRACKER != 0 {
            let host_ns = c.u64()?;
            let mut v = [0.0f64; 7];
            for x in &mut v {
                *x = f64::from_le_bytes(c.take(8)?.try_into().ok()?);
            }
            Some(TrackerFix {
                host_ns,
                world_from_scanner: mobiscan_shared::pose::Pose3 {
                    translation: [v[0], v[1], v[2]],
                    rotation: [v[3], v[4], v[5], v[6]],
                },
            })
        } else {
            None
        };
        let out_hash = c.u64()?;
        Some(RecordedCycle {
            cycle,
            now_ns,
            late_ns,
            arm_error,
            can_send_errors,
            can,
            arm,
            lidar,
            commands,
            tracker,
            out_hash,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_truncation() {
        let mut opts = RunOptions::default();
        opts.steps.push(Step::ArmLine([0.1, 0.2, 0.3]));
        opts.scripted.push((5, Command::Reset)).unwrap();
        opts.steps.push(Step::Base(Pose2 {
            x: 1.0,
            y: 2.0,
            theta: 0.5,
        }));
        let mut w = TraceWriter::with_capacity(8192, "yaml", &opts);
        let can = [
            RxCan::Frame(CanFrame::new(0x181, [1, 2, 3, 4, 5, 6, 0, 0], 6)),
            RxCan::Malformed,
            RxCan::ErrorFrame(0x40),
        ];
        let mut l = LidarBuf::new();
        l.extend_from_slice(&[9, 9, 9]).unwrap();
        let lidar = [l];
        let inp = CycleInput {
            cycle: 7,
            now_ns: 14,
            late_ns: 1,
            can: &can,
            arm: &[1, 0, 2],
            arm_error: true,
            can_send_errors: 3,
            lidar: &lidar,
            commands: &[Command::Reset],
            tracker: Some(TrackerFix {
                host_ns: 11,
                world_from_scanner: mobiscan_shared::pose::Pose3::from_xyz_rpy([
                    1.0, 2.0, 3.0, 0.1, 0.2, 0.3,
                ]),
            }),
        };
        w.record(&inp, 99);
        let r = TraceReader::parse(w.bytes().to_vec()).unwrap();
        assert_eq!(r.config_yaml(), "yaml");
        assert_eq!(r.options().steps, opts.steps);
        assert_eq!(r.options().scripted, opts.scripted);
        let c: Vec<_> = r.cycles().collect::<Result<_, _>>().unwrap();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].can, can.to_vec());
        assert_eq!(c[0].arm, vec![1, 0, 2]);
        assert!(c[0].arm_error && c[0].can_send_errors == 3);
        assert_eq!(c[0].commands, vec![Command::Reset]);
        assert_eq!(c[0].tracker, inp.tracker);
        // A cut-off trace reports the bad record instead of panicking.
        let cut = w.bytes()[..w.bytes().len() - 3].to_vec();
        let r = TraceReader::parse(cut).unwrap();
        assert!(r.cycles().next().unwrap().is_err());
        assert!(TraceReader::parse(b"nonsense".to_vec()).is_err());
        // A full buffer truncates instead of reallocating.
        let mut small = TraceWriter::with_capacity(0, "", &RunOptions::default());
        let cap = small.bytes().len();
        for _ in 0..1000 {
            small.record(&inp, 0);
        }
        assert!(small.truncated());
        assert!(small.bytes().len() <= 4096.max(cap));
    }
}
