//! The simulated arm controller: speaks the framed serial protocol
//! (`docs/arm-protocol.md`) as the device side, with joint tracking
//! dynamics (velocity feed-forward + proportional correction, velocity and
//! acceleration limits), a target watchdog, limits checking and faults.
//!
//! ```
//! use mobiscan_sim::arm::{ArmParams, SimArm};
//! use mobiscan_shared::arm_protocol::{encode_frame, Frame, Message, MAX_WIRE_LEN};
//! let mut arm = SimArm::new(ArmParams::default(), [0.0; 6]);
//! let mut wire = [0u8; MAX_WIRE_LEN];
//! let n = encode_frame(&Frame { seq: 1, ack: 0, msg: Message::Enable }, &mut wire).unwrap();
//! let mut reply = Vec::new();
//! arm.on_bytes(&wire[..n], 0, &mut reply);
//! assert!(!reply.is_empty());
//! ```

use mobiscan_shared::arm_protocol::{
    ArmMode, ArmState, Frame, FrameDecoder, JOINTS, MAX_WIRE_LEN, Message, NakReason, encode_frame,
    rad_to_urad, urad_to_rad,
};

/// Arm model parameters.
#[derive(Debug, Clone, Copy)]
pub struct ArmParams {
    /// Lower joint limits, rad.
    pub min: [f64; JOINTS],
    /// Upper joint limits, rad.
    pub max: [f64; JOINTS],
    /// Velocity limits, rad/s.
    pub vmax: [f64; JOINTS],
    /// Acceleration limits, rad/s².
    pub amax: [f64; JOINTS],
    /// Position gain, 1/s.
    pub kp: f64,
    /// Largest accepted jump between target and measured position, rad.
    pub max_jump: f64,
    /// No target for this long while enabled → controlled stop, ns.
    pub watchdog_ns: u64,
    /// Offset of the arm controller clock, µs.
    pub clock_offset_us: u32,
}

impl Default for ArmParams {
    fn default() -> Self {
        Self {
            min: [-3.0; JOINTS],
            max: [3.0; JOINTS],
            vmax: [2.0; JOINTS],
            amax: [8.0; JOINTS],
            kp: 80.0,
            max_jump: 0.2,
            watchdog_ns: 60_000_000,
            clock_offset_us: 123_456,
        }
    }
}

/// Counters for the summary.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct ArmStats {
    /// Valid frames received.
    pub frames_rx: u64,
    /// Frames dropped for CRC errors.
    pub crc_errors: u64,
    /// Frames dropped for framing errors.
    pub framing_errors: u64,
    /// Targets applied.
    pub targets: u64,
    /// NAKs sent.
    pub naks: u64,
    /// Watchdog trips.
    pub watchdog_trips: u64,
    /// Duplicate (retransmitted) commands seen.
    pub duplicates: u64,
}

/// The simulated arm controller.
#[derive(Debug, Clone)]
pub struct SimArm {
    params: ArmParams,
    decoder: FrameDecoder,
    /// Mode.
    pub mode: ArmMode,
    /// Fault code.
    pub fault_code: u8,
    /// Joint positions, rad.
    pub q: [f64; JOINTS],
    /// Joint velocities, rad/s.
    pub qd: [f64; JOINTS],
    target: [f64; JOINTS],
    target_v: [f64; JOINTS],
    last_target_ns: Option<u64>,
    seq: u8,
    last_cmd_seq: Option<u8>,
    flags: u16,
    now_ns: u64,
    /// Counters.
    pub stats: ArmStats,
}

impl SimArm {
    /// An arm at `q0`, disabled.
    pub fn new(params: ArmParams, q0: [f64; JOINTS]) -> Self {
        Self {
            params,
            decoder: FrameDecoder::new(),
            mode: ArmMode::Disabled,
            fault_code: 0,
            q: q0,
            qd: [0.0; JOINTS],
            target: q0,
            target_v: [0.0; JOINTS],
            last_target_ns: None,
            seq: 0,
            last_cmd_seq: None,
            flags: 0,
            now_ns: 0,
            stats: ArmStats::default(),
        }
    }

    /// Latches an arm fault (e.g. injected).
    pub fn inject_fault(&mut self, code: u8) {
        self.mode = ArmMode::Fault;
        self.fault_code = code;
    }

    fn reply(&mut self, ack: u8, msg: Message, out: &mut Vec<u8>) {
        self.seq = self.seq.wrapping_add(1);
        let mut wire = [0u8; MAX_WIRE_LEN];
        if let Ok(n) = encode_frame(
            &Frame {
                seq: self.seq,
                ack,
                msg,
            },
            &mut wire,
        ) {
            out.extend_from_slice(&wire[..n]);
        }
    }

    fn state(&self) -> ArmState {
        let mut p = [0i32; JOINTS];
        let mut v = [0i32; JOINTS];
        for i in 0..JOINTS {
            p[i] = rad_to_urad(self.q[i]).unwrap_or(0);
            v[i] = rad_to_urad(self.qd[i]).unwrap_or(0);
        }
        ArmState {
            mode: self.mode,
            fault_code: self.fault_code,
            flags: self.flags,
            time_us: ((self.now_ns / 1000) as u32).wrapping_add(self.params.clock_offset_us),
            position_urad: p,
            velocity_urad_s: v,
        }
    }

    /// Feeds bytes from the host; replies are appended to `out`.
    pub fn on_bytes(&mut self, bytes: &[u8], now: u64, out: &mut Vec<u8>) {
        self.now_ns = now;
        let mut frames = Vec::new();
        self.decoder.push_bytes(bytes, |r| frames.push(r));
        let s = self.decoder.stats();
        self.stats.crc_errors = s.crc_errors;
        self.stats.framing_errors = s.framing_errors;
        for r in frames {
            let Ok(f) = r else { continue };
            self.stats.frames_rx += 1;
            let reliable = matches!(f.msg, Message::Enable | Message::Stop | Message::ResetFault);
            if reliable && self.last_cmd_seq == Some(f.seq) {
                self.stats.duplicates += 1;
                let st = self.state();
                self.reply(f.seq, Message::State(st), out);
                continue;
            }
            let nak = match f.msg {
                Message::Hello => None,
                Message::Enable => {
                    self.last_cmd_seq = Some(f.seq);
                    match self.mode {
                        ArmMode::Fault => Some(NakReason::TargetRejected),
                        _ => {
                            self.mode = ArmMode::Enabled;
                            self.target = self.q;
                            self.target_v = [0.0; JOINTS];
                            self.last_target_ns = Some(now);
                            self.flags &= !1;
                            None
                        }
                    }
                }
                Message::Stop => {
                    self.last_cmd_seq = Some(f.seq);
                    if self.mode == ArmMode::Enabled {
                        self.mode = ArmMode::Stopping;
                    }
                    None
                }
                Message::ResetFault => {
                    self.last_cmd_seq = Some(f.seq);
                    if self.mode == ArmMode::Fault {
                        self.mode = ArmMode::Disabled;
                        self.fault_code = 0;
                    }
                    None
                }
                Message::JointTarget(t) => {
                    if self.mode != ArmMode::Enabled {
                        Some(NakReason::NotEnabled)
                    } else {
                        let mut q = [0.0; JOINTS];
                        let mut v = [0.0; JOINTS];
                        let mut ok = true;
                        for i in 0..JOINTS {
                            q[i] = urad_to_rad(t.position_urad[i]);
                            v[i] = urad_to_rad(t.velocity_urad_s[i]);
                            if q[i] < self.params.min[i]
                                || q[i] > self.params.max[i]
                                || (q[i] - self.q[i]).abs() > self.params.max_jump
                            {
                                ok = false;
                            }
                        }
                        if ok {
                            self.target = q;
                            self.target_v = v;
                            self.last_target_ns = Some(now);
                            self.stats.targets += 1;
                            None
                        } else {
                            self.mode = ArmMode::Fault;
                            self.fault_code = 2;
                            Some(NakReason::TargetRejected)
                        }
                    }
                }
                Message::State(_) | Message::Nak(_) => Some(NakReason::UnknownType),
            };
            match nak {
                Some(reason) => {
                    self.stats.naks += 1;
                    self.reply(f.seq, Message::Nak(reason), out);
                }
                None => {
                    let st = self.state();
                    self.reply(f.seq, Message::State(st), out);
                }
            }
        }
    }

    /// Advances the joints by `dt` at time `now`.
    pub fn physics(&mut self, now: u64, dt: f64) {
        self.now_ns = now;
        if self.mode == ArmMode::Enabled
            && self
                .last_target_ns
                .is_some_and(|t| now.saturating_sub(t) > self.params.watchdog_ns)
        {
            self.mode = ArmMode::Stopping;
            self.flags |= 1;
            self.stats.watchdog_trips += 1;
        }
        let p = self.params;
        let mut all_still = true;
        for i in 0..JOINTS {
            let desired = match self.mode {
                ArmMode::Enabled => {
                    // Extrapolate the target over the step with its velocity.
                    self.target[i] += self.target_v[i] * dt;
                    self.target_v[i] + p.kp * (self.target[i] - self.q[i])
                }
                _ => 0.0,
            };
            let desired = desired.clamp(-p.vmax[i] * 1.2, p.vmax[i] * 1.2);
            let a = p.amax[i] * 1.5 * dt;
            let nv = self.qd[i] + (desired - self.qd[i]).clamp(-a, a);
            self.q[i] += 0.5 * (self.qd[i] + nv) * dt;
            self.qd[i] = nv;
            if nv.abs() > 1e-9 {
                all_still = false;
            }
        }
        if self.mode == ArmMode::Stopping && all_still {
            self.mode = ArmMode::Disabled;
        }
        if matches!(self.mode, ArmMode::Disabled | ArmMode::Fault) && all_still {
            self.qd = [0.0; JOINTS];
        }
    }
}
