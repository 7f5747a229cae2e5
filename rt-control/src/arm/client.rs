//! Host side of the arm protocol: sequence numbers, acknowledgement of
//! reliable commands with timeout and retry, streamed joint targets, state
//! decoding with resynchronisation after garbage, and the serial timeout.
//!
//! Exactly one frame is sent per cycle (a pending reliable command, a joint
//! target, or a `Hello` keep-alive); the arm answers every valid frame with
//! its state.
//!
//! When the arm measured its joints: each state carries the controller's
//! own clock (`time_us`, wrapping µs), mapped to the host clock the way the
//! tracker's and the scanner's are ([`ClockMap`], with the configured fixed
//! latency between the measurement and rt-control reading it), so the
//! stamp does not move with the cycle's wake-up jitter.
//!
//! ```
//! use mobiscan_rt_control::arm::client::{ArmClient, ArmClientConfig};
//! use mobiscan_rt_control::report::Report;
//! use mobiscan_shared::arm_protocol::Message;
//! let mut c = ArmClient::new(ArmClientConfig { timeout_ns: 40_000_000, ack_timeout_ns: 10_000_000, max_retries: 3, state_latency_ns: 2_000_000 });
//! c.request(Message::Enable);
//! let mut out = heapless::Vec::<u8, 128>::new();
//! let mut report = Report::new();
//! c.emit(0, None, &mut out, &mut report, 0);
//! assert_eq!(*out.last().unwrap(), 0); // one COBS frame, zero-terminated
//! ```

use crate::report::{BadInput, Fault, Report};
use heapless::Vec as HVec;
use mobiscan_shared::arm_protocol::{
    ArmMode, ArmState, DecodeError, Frame, FrameDecoder, JointTarget, MAX_WIRE_LEN, Message,
    encode_frame,
};
use mobiscan_shared::timesync::{ClockMap, ClockMapConfig};

/// Output buffer type for one cycle.
pub type ArmTx = HVec<u8, 128>;

/// Timing settings.
#[derive(Debug, Clone, Copy)]
pub struct ArmClientConfig {
    /// No valid state for this long → serial timeout, ns.
    pub timeout_ns: u64,
    /// Unacknowledged command resent after this, ns.
    pub ack_timeout_ns: u64,
    /// Resends before the command fails.
    pub max_retries: u8,
    /// Fixed part of the time from the arm measuring its joints to
    /// rt-control reading the state, ns (`arm.state_latency_ms`).
    pub state_latency_ns: u64,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    msg: Message,
    seq: u8,
    sent_at: Option<u64>,
    retries: u8,
}

/// The arm protocol client.
#[derive(Debug, Clone)]
pub struct ArmClient {
    cfg: ArmClientConfig,
    decoder: FrameDecoder,
    seq: u8,
    last_peer_seq: u8,
    pending: Option<Pending>,
    state: Option<ArmState>,
    state_ns: Option<u64>,
    /// The arm's clock, unwrapped: last `time_us` and the running ns.
    arm_clock: Option<(u32, u64)>,
    clock: ClockMap,
    measured_ns: Option<u64>,
    started_ns: Option<u64>,
    timed_out: bool,
    acked: u32,
    retries_total: u32,
}

impl ArmClient {
    /// A client with no link history.
    pub fn new(cfg: ArmClientConfig) -> Self {
        Self {
            cfg,
            decoder: FrameDecoder::new(),
            seq: 0,
            last_peer_seq: 0,
            pending: None,
            state: None,
            state_ns: None,
            arm_clock: None,
            clock: ClockMap::new(ClockMapConfig::default()),
            measured_ns: None,
            started_ns: None,
            timed_out: false,
            acked: 0,
            retries_total: 0,
        }
    }

    /// The last valid state.
    pub fn state(&self) -> Option<&ArmState> {
        self.state.as_ref()
    }

    /// Time of the last valid state.
    pub fn state_time(&self) -> Option<u64> {
        self.state_ns
    }

    /// When the last valid state was measured, on the host clock: `None`
    /// until the arm's clock map has settled (about a second of states).
    pub fn state_measured_ns(&self) -> Option<u64> {
        self.measured_ns
    }

    /// Arm clock jumps seen (the map restarted).
    pub fn clock_jumps(&self) -> u64 {
        self.clock.jumps()
    }

    /// Whether a reliable command is in flight.
    pub fn command_pending(&self) -> bool {
        self.pending.is_some()
    }

    /// Reliable commands acknowledged so far.
    pub fn acked(&self) -> u32 {
        self.acked
    }

    /// Resends so far.
    pub fn retries(&self) -> u32 {
        self.retries_total
    }

    /// Whether the link is timed out now.
    pub fn timed_out(&self) -> bool {
        self.timed_out
    }

    /// Decoder counters.
    pub fn decoder_stats(&self) -> mobiscan_shared::arm_protocol::DecoderStats {
        self.decoder.stats()
    }

    /// Queues a reliable command (replacing one not yet acknowledged).
    pub fn request(&mut self, msg: Message) {
        if self.pending.is_some_and(|p| p.msg == msg) {
            return;
        }
        self.seq = self.seq.wrapping_add(1);
        self.pending = Some(Pending {
            msg,
            seq: self.seq,
            sent_at: None,
            retries: 0,
        });
    }

    /// Feeds received bytes.
    pub fn on_bytes(&mut self, bytes: &[u8], now: u64, cycle: u64, report: &mut Report) {
        let mut frames: HVec<Result<Frame, DecodeError>, 16> = HVec::new();
        self.decoder.push_bytes(bytes, |r| {
            let _ = frames.push(r);
        });
        for r in frames {
            match r {
                Ok(f) => self.on_frame(&f, now, cycle, report),
                Err(DecodeError::Crc) => report.bad_input(BadInput::SerialCrc, 0),
                Err(_) => report.bad_input(BadInput::SerialFraming, 0),
            }
        }
    }

    fn on_frame(&mut self, f: &Frame, now: u64, cycle: u64, report: &mut Report) {
        self.last_peer_seq = f.seq;
        match f.msg {
            Message::State(s) => {
                self.state = Some(s);
                self.state_ns = Some(now);
                let device_ns = match self.arm_clock {
                    Some((last_us, ns)) => ns + u64::from(s.time_us.wrapping_sub(last_us)) * 1000,
                    None => u64::from(s.time_us) * 1000,
                };
                self.arm_clock = Some((s.time_us, device_ns));
                self.clock.observe(device_ns, now);
                self.measured_ns = if self.clock.settled() {
                    self.clock.to_host(device_ns, self.cfg.state_latency_ns)
                } else {
                    None
                };
                self.timed_out = false;
                if let Some(p) = self.pending
                    && p.sent_at.is_some()
                    && f.ack == p.seq
                {
                    self.pending = None;
                    self.acked += 1;
                }
                if s.mode == ArmMode::Fault {
                    report.latch(Fault::ArmFault, cycle, u32::from(s.fault_code));
                }
            }
            Message::Nak(reason) => {
                if self.pending.is_some_and(|p| p.seq == f.ack) {
                    self.pending = None;
                }
                report.latch(Fault::ArmRejected, cycle, reason as u32);
            }
            _ => report.bad_input(BadInput::SerialUnexpected, u32::from(f.msg.code())),
        }
    }

    /// Checks the serial timeout (call once per cycle).
    pub fn check_timeout(&mut self, now: u64, cycle: u64, report: &mut Report) {
        let start = *self.started_ns.get_or_insert(now);
        let last = self.state_ns.unwrap_or(start);
        if now.saturating_sub(last) >= self.cfg.timeout_ns {
            if !self.timed_out {
                report.latch(Fault::SerialTimeout, cycle, 0);
            }
            self.timed_out = true;
        }
    }

    /// Writes this cycle's frame: a pending command (when due), else the
    /// target, else a keep-alive.
    pub fn emit(
        &mut self,
        now: u64,
        target: Option<&JointTarget>,
        out: &mut ArmTx,
        report: &mut Report,
        cycle: u64,
    ) {
        let frame = if let Some(mut p) = self.pending {
            let due = match p.sent_at {
                None => true,
                Some(t) => now.saturating_sub(t) >= self.cfg.ack_timeout_ns,
            };
            if !due {
                return;
            }
            if p.sent_at.is_some() {
                if p.retries >= self.cfg.max_retries {
                    self.pending = None;
                    report.latch(Fault::ArmCommandFailed, cycle, u32::from(p.msg.code()));
                    return;
                }
                p.retries += 1;
                self.retries_total += 1;
            }
            p.sent_at = Some(now);
            self.pending = Some(p);
            Frame {
                seq: p.seq,
                ack: self.last_peer_seq,
                msg: p.msg,
            }
        } else {
            self.seq = self.seq.wrapping_add(1);
            let msg = match target {
                Some(t) => Message::JointTarget(*t),
                None => Message::Hello,
            };
            Frame {
                seq: self.seq,
                ack: self.last_peer_seq,
                msg,
            }
        };
        let mut wire = [0u8; MAX_WIRE_LEN];
        if let Ok(n) = encode_frame(&frame, &mut wire)
            && out.extend_from_slice(&wire[..n]).is_err()
        {
            report.bad_input(BadInput::InputOverflow, 0);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::arm_protocol::FrameDecoder;

    fn cfg() -> ArmClientConfig {
        ArmClientConfig {
            timeout_ns: 40,
            ack_timeout_ns: 10,
            max_retries: 2,
            state_latency_ns: 0,
        }
    }

    fn decode(bytes: &[u8]) -> Vec<Frame> {
        let mut d = FrameDecoder::new();
        let mut v = Vec::new();
        d.push_bytes(bytes, |r| v.push(r.unwrap()));
        v
    }

    fn state_frame(ack: u8, mode: ArmMode) -> Vec<u8> {
        let f = Frame {
            seq: 1,
            ack,
            msg: Message::State(ArmState {
                mode,
                fault_code: 0,
                flags: 0,
                time_us: 0,
                position_urad: [0; 6],
                velocity_urad_s: [0; 6],
            }),
        };
        let mut w = [0u8; MAX_WIRE_LEN];
        let n = encode_frame(&f, &mut w).unwrap();
        w[..n].to_vec()
    }

    /// States measured every 2 ms on the arm's own clock (5 s ahead of the
    /// host, wrapping its 32-bit µs counter on the way), read 0.6-2.6 ms
    /// later: once the map has settled, each state is stamped with its
    /// measurement time to within the read jitter's floor, not with when
    /// the cycle happened to read it.
    #[test]
    fn states_are_stamped_on_the_arms_clock_not_when_read() {
        let mut c = ArmClient::new(ArmClientConfig {
            state_latency_ns: 600_000,
            ..cfg()
        });
        let mut r = Report::new();
        let arm_ahead_us = u64::from(u32::MAX) - 1_000_000 - 5_000_000;
        let mut stamped = 0;
        for k in 0..2000u64 {
            let measured = 5_000_000_000 + k * 2_000_000;
            let f = Frame {
                seq: 1,
                ack: 0,
                msg: Message::State(ArmState {
                    mode: ArmMode::Enabled,
                    fault_code: 0,
                    flags: 0,
                    time_us: ((measured / 1000 + arm_ahead_us) % (1 << 32)) as u32,
                    position_urad: [0; 6],
                    velocity_urad_s: [0; 6],
                }),
            };
            let mut w = [0u8; MAX_WIRE_LEN];
            let n = encode_frame(&f, &mut w).unwrap();
            // Read 0.6 ms after the measurement, plus up to 2 ms of jitter.
            let read = measured + 600_000 + (k * 7919 % 2000) * 1000;
            c.on_bytes(&w[..n], read, k, &mut r);
            if let Some(at) = c.state_measured_ns() {
                assert!(at.abs_diff(measured) < 50_000, "{k}: {at} vs {measured}");
                stamped += 1;
            }
        }
        // The counter wrapped (at about 1 s) without a clock jump.
        assert_eq!(c.clock_jumps(), 0);
        assert!(stamped > 1400, "{stamped}");
    }

    #[test]
    fn command_is_retried_until_acked() {
        let mut c = ArmClient::new(cfg());
        let mut r = Report::new();
        c.request(Message::Enable);
        let mut out = ArmTx::new();
        c.emit(0, None, &mut out, &mut r, 0);
        let f = decode(&out);
        assert_eq!(f[0].msg, Message::Enable);
        let seq = f[0].seq;
        out.clear();
        c.emit(5, None, &mut out, &mut r, 1);
        assert!(out.is_empty(), "not due yet");
        c.emit(10, None, &mut out, &mut r, 2);
        let f2 = decode(&out);
        assert_eq!(
            (f2[0].msg, f2[0].seq),
            (Message::Enable, seq),
            "same seq on retry"
        );
        // Garbage first, then the ack.
        let mut bytes = vec![0x13, 0x37, 0x00];
        bytes.extend(state_frame(seq, ArmMode::Enabled));
        c.on_bytes(&bytes, 12, 3, &mut r);
        assert!(!c.command_pending());
        assert_eq!(c.acked(), 1);
        assert_eq!(c.retries(), 1);
        assert_eq!(r.counters.get(BadInput::SerialFraming), 1);
    }

    #[test]
    fn unacked_command_fails_and_silence_times_out() {
        let mut c = ArmClient::new(cfg());
        let mut r = Report::new();
        c.request(Message::Stop);
        let mut out = ArmTx::new();
        for t in [0u64, 10, 20, 30] {
            c.emit(t, None, &mut out, &mut r, t);
            c.check_timeout(t, t, &mut r);
        }
        assert!(r.is_latched(Fault::ArmCommandFailed));
        c.check_timeout(40, 40, &mut r);
        assert!(r.is_latched(Fault::SerialTimeout));
        assert!(c.timed_out());
    }

    #[test]
    fn streaming_targets_and_keepalive() {
        let mut c = ArmClient::new(cfg());
        let mut r = Report::new();
        let mut out = ArmTx::new();
        c.emit(0, None, &mut out, &mut r, 0);
        let t = JointTarget {
            position_urad: [1; 6],
            velocity_urad_s: [0; 6],
        };
        c.emit(1, Some(&t), &mut out, &mut r, 1);
        let f = decode(&out);
        assert_eq!(f[0].msg, Message::Hello);
        assert_eq!(f[1].msg, Message::JointTarget(t));
        assert_eq!(f[1].seq, f[0].seq.wrapping_add(1));
        // A host message echoed back is unexpected, counted, harmless.
        c.on_bytes(&out, 2, 2, &mut r);
        assert_eq!(r.counters.get(BadInput::SerialUnexpected), 2);
        assert!(!r.any_fault());
    }
}
