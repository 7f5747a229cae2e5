//! The controller in-process against a small scripted CANopen/arm/LiDAR
//! peer: no allocation in any phase of the cycle (counting allocator),
//! bit-identical outputs across runs (determinism), and late cycles and
//! missing feedback handled by bounded extrapolation then a controlled stop.

#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_rt_control::alloc_count::{CountingAlloc, CycleScope, cycle_allocations};
use mobiscan_rt_control::controller::{
    Controller, CycleInput, CycleOutput, LidarBuf, Phase, RunOptions, RxCan, Step,
};
use mobiscan_rt_control::report::Fault;
use mobiscan_shared::arm_protocol::{
    ArmMode, ArmState, Frame, FrameDecoder, MAX_WIRE_LEN, Message, encode_frame,
};
use mobiscan_shared::canopen::{
    CanFrame, CobKind, DriveCommand, DriveState, NmtCommand, NmtState, SdoRequest, SdoResponse,
    classify, decode_controlword, heartbeat, parse_nmt,
};
use mobiscan_shared::config::RobotConfig;
use mobiscan_shared::lidar::{LidarScan, MAX_BEAMS};
use mobiscan_shared::mobile::Pose2;

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// A scripted peer: two drives (1, 2) and the E-stop module (16), an arm
/// that answers every frame, and an empty LiDAR scene.
struct Peer {
    operational: bool,
    state: [DriveState; 2],
    vel: [i32; 2],
    pos: [i32; 2],
    decoder: FrameDecoder,
    arm_mode: ArmMode,
    arm_q: [i32; 6],
    seq: u8,
    drop_tpdo_node1: bool,
}

impl Peer {
    fn new() -> Self {
        Self {
            operational: false,
            state: [DriveState::SwitchOnDisabled; 2],
            vel: [0; 2],
            pos: [0; 2],
            decoder: FrameDecoder::new(),
            arm_mode: ArmMode::Disabled,
            arm_q: [0, -300_000, 500_000, 0, 600_000, 0],
            seq: 0,
            drop_tpdo_node1: false,
        }
    }

    fn can(&mut self, out: &[CanFrame], rx: &mut Vec<RxCan>) {
        for f in out {
            match classify(f.id) {
                CobKind::Nmt => match parse_nmt(f) {
                    Some((NmtCommand::ResetCommunication, _)) => {
                        for n in [1, 2, 16] {
                            rx.push(RxCan::Frame(heartbeat(n, NmtState::BootUp)));
                        }
                    }
                    Some((NmtCommand::Start, _)) => {
                        self.operational = true;
                        for n in [1, 2, 16] {
                            rx.push(RxCan::Frame(heartbeat(n, NmtState::Operational)));
                        }
                    }
                    _ => {}
                },
                CobKind::SdoRx(n) => {
                    let resp = match SdoRequest::parse(f).unwrap() {
                        SdoRequest::DownloadExpedited { index, sub, .. } => {
                            SdoResponse::DownloadAck { index, sub }
                        }
                        SdoRequest::UploadInitiate { index, sub } if index == 0x1000 => {
                            SdoResponse::UploadExpedited {
                                index,
                                sub,
                                data: 0x0002_0192u32.to_le_bytes(),
                                len: 4,
                            }
                        }
                        SdoRequest::UploadInitiate { index, sub } => SdoResponse::UploadExpedited {
                            index,
                            sub,
                            data: *b"emu1",
                            len: 4,
                        },
                        other => panic!("unexpected SDO {other:?}"),
                    };
                    rx.push(RxCan::Frame(resp.to_frame(n)));
                }
                CobKind::Rpdo(0, n) if self.operational => {
                    let i = usize::from(n - 1);
                    let cw = u16::from_le_bytes([f.bytes[0], f.bytes[1]]);
                    let target =
                        i32::from_le_bytes([f.bytes[2], f.bytes[3], f.bytes[4], f.bytes[5]]);
                    use DriveState::*;
                    self.state[i] = match (self.state[i], decode_controlword(cw)) {
                        (SwitchOnDisabled, DriveCommand::Shutdown) => ReadyToSwitchOn,
                        (ReadyToSwitchOn, DriveCommand::SwitchOn) => SwitchedOn,
                        (SwitchedOn, DriveCommand::EnableOperation) => OperationEnabled,
                        (OperationEnabled, DriveCommand::QuickStop) => SwitchOnDisabled,
                        (_, DriveCommand::DisableVoltage) => SwitchOnDisabled,
                        (OperationEnabled | SwitchedOn, DriveCommand::Shutdown) => ReadyToSwitchOn,
                        (s, _) => s,
                    };
                    self.vel[i] = if self.state[i] == OperationEnabled {
                        target
                    } else {
                        0
                    };
                }
                CobKind::Sync if self.operational => {
                    for i in 0..2 {
                        self.pos[i] = self.pos[i].wrapping_add(self.vel[i] / 500);
                        if i == 0 && self.drop_tpdo_node1 {
                            continue;
                        }
                        let sw = self.state[i].statusword_bits();
                        let mut b = [0u8; 8];
                        b[..2].copy_from_slice(&sw.to_le_bytes());
                        b[2..6].copy_from_slice(&self.pos[i].to_le_bytes());
                        rx.push(RxCan::Frame(CanFrame::new(0x181 + i as u16, b, 6)));
                        let mut v = [0u8; 8];
                        v[..4].copy_from_slice(&self.vel[i].to_le_bytes());
                        rx.push(RxCan::Frame(CanFrame::new(0x281 + i as u16, v, 4)));
                    }
                    rx.push(RxCan::Frame(CanFrame::new(
                        0x190,
                        [1, 0, 0, 0, 0, 0, 0, 0],
                        1,
                    )));
                    for n in [1u8, 2, 16] {
                        if !(n == 1 && self.drop_tpdo_node1) {
                            rx.push(RxCan::Frame(heartbeat(n, NmtState::Operational)));
                        }
                    }
                }
                _ => {}
            }
        }
    }

    fn arm(&mut self, bytes: &[u8], reply: &mut Vec<u8>) {
        let mut frames = Vec::new();
        self.decoder.push_bytes(bytes, |r| frames.push(r.unwrap()));
        for f in frames {
            match f.msg {
                Message::Enable => self.arm_mode = ArmMode::Enabled,
                Message::Stop => self.arm_mode = ArmMode::Disabled,
                Message::JointTarget(t) => self.arm_q = t.position_urad,
                _ => {}
            }
            self.seq = self.seq.wrapping_add(1);
            let st = ArmState {
                mode: self.arm_mode,
                fault_code: 0,
                flags: 0,
                time_us: 0,
                position_urad: self.arm_q,
                velocity_urad_s: [0; 6],
            };
            let mut w = [0u8; MAX_WIRE_LEN];
            let n = encode_frame(
                &Frame {
                    seq: self.seq,
                    ack: f.seq,
                    msg: Message::State(st),
                },
                &mut w,
            )
            .unwrap();
            reply.extend_from_slice(&w[..n]);
        }
    }
}

fn empty_scan() -> LidarBuf {
    let mut s = LidarScan::empty();
    s.count = MAX_BEAMS as u16;
    s.angle_increment = std::f32::consts::TAU / MAX_BEAMS as f32;
    s.angle_min = -std::f32::consts::PI;
    for r in s.ranges_mm.iter_mut() {
        *r = 8000;
    }
    let mut buf = [0u8; mobiscan_shared::lidar::MAX_DATAGRAM];
    let n = s.encode(&mut buf).unwrap();
    let mut d = LidarBuf::new();
    d.extend_from_slice(&buf[..n]).unwrap();
    d
}

struct Outcome {
    hashes: Vec<u64>,
    allocations: u64,
    controller: Controller,
}

/// Runs `cycles` cycles; `late_at` adds a 300 ms gap before that cycle;
/// `drop_from` stops node 1's feedback from that cycle on.
fn run(cycles: u64, late: Option<(u64, u64)>, drop_from: Option<u64>) -> Outcome {
    let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example").unwrap();
    let mut opts = RunOptions {
        initial_pose: Pose2::default(),
        ..RunOptions::default()
    };
    opts.steps.push(Step::Base(Pose2 {
        x: 0.6,
        y: 0.2,
        theta: 0.3,
    }));
    opts.steps.push(Step::ArmLine([0.5, 0.1, 0.6]));
    let mut c = Controller::new(&cfg, opts).unwrap();
    let mut peer = Peer::new();
    let scan = [empty_scan()];
    let mut out = CycleOutput::default();
    let mut can_rx: Vec<RxCan> = Vec::with_capacity(256);
    let mut arm_rx: Vec<u8> = Vec::with_capacity(4096);
    let mut hashes = Vec::with_capacity(cycles as usize);
    let mut allocations = 0;
    let mut now = 0u64;
    for cycle in 0..cycles {
        let mut late_ns = 0;
        if let Some((at, by)) = late
            && at == cycle
        {
            now += by;
            late_ns = by;
        }
        if drop_from == Some(cycle) {
            peer.drop_tpdo_node1 = true;
        }
        let lidar: &[LidarBuf] = if cycle % 50 == 0 { &scan } else { &[] };
        let inp = CycleInput {
            cycle,
            now_ns: now,
            late_ns,
            can: &can_rx,
            arm: &arm_rx,
            arm_error: false,
            can_send_errors: 0,
            lidar,
            commands: &[],
            tracker: None,
        };
        let before = cycle_allocations();
        {
            let _scope = CycleScope::enter();
            c.step(&inp, &mut out);
        }
        allocations += cycle_allocations() - before;
        let _ = c.take_events();
        hashes.push(out.hash());
        can_rx.clear();
        arm_rx.clear();
        peer.can(&out.can, &mut can_rx);
        peer.arm(&out.arm, &mut arm_rx);
        now += 2_000_000;
    }
    Outcome {
        hashes,
        allocations,
        controller: c,
    }
}

#[test]
fn counting_allocator_sees_allocations_in_scope() {
    let before = cycle_allocations();
    {
        let _scope = CycleScope::enter();
        let v: Vec<u8> = Vec::with_capacity(10);
        drop(v);
    }
    assert_eq!(cycle_allocations() - before, 1, "the counter works");
}

#[test]
fn full_mission_allocates_nothing_and_is_deterministic() {
    let a = run(4000, None, None);
    assert_eq!(a.allocations, 0, "allocations inside the cycle");
    let m = a.controller.metrics();
    assert_eq!(
        m.base_goals_done,
        1,
        "phase {:?}, faults {:?}",
        a.controller.phase(),
        a.controller.report().history()
    );
    assert_eq!(m.arm_lines_done, 1);
    assert_eq!(a.controller.phase(), Phase::Done);
    let b = run(4000, None, None);
    assert_eq!(a.hashes, b.hashes, "two runs give bit-identical outputs");
}

#[test]
fn late_cycle_triggers_a_controlled_stop_without_allocating() {
    let r = run(1500, Some((800, 300_000_000)), None);
    assert_eq!(r.allocations, 0);
    let f: Vec<_> = r
        .controller
        .report()
        .history()
        .iter()
        .map(|f| f.fault)
        .collect();
    assert!(f.contains(&Fault::LateCycle), "{f:?}");
    assert_eq!(r.controller.phase(), Phase::Stopped);
    assert!(r.controller.metrics().late_cycles >= 1);
}

#[test]
fn a_tolerable_late_cycle_slows_the_path_instead_of_jumping() {
    // 40 ms late while the arm line runs (the line starts after the base
    // goal): below the late-cycle stop limit, so the mission must finish
    // without an IK jump or tracking fault.
    let base = run(4000, None, None);
    let probe = run(2600, None, None);
    assert_eq!(
        probe.controller.steps_done(),
        1,
        "the line is running at cycle 2600"
    );
    assert_eq!(probe.controller.metrics().arm_lines_done, 0);
    let r = run(4000, Some((2600, 40_000_000)), None);
    assert_eq!(r.allocations, 0);
    assert!(
        r.controller.report().history().is_empty(),
        "{:?}",
        r.controller.report().history()
    );
    assert_eq!(r.controller.metrics().arm_lines_done, 1);
    assert!(r.controller.metrics().late_cycles >= 1);
    assert_ne!(base.hashes, r.hashes);
}

#[test]
fn missing_feedback_is_extrapolated_then_stops() {
    let r = run(1500, None, Some(700));
    assert_eq!(r.allocations, 0);
    let h = r.controller.report().history();
    let stale = h
        .iter()
        .find(|f| f.fault == Fault::StaleFeedback)
        .expect("stale feedback fault");
    // Bridged for max_extrapolation_cycles (25) before the stop.
    assert!(stale.cycle >= 700 + 25 && stale.cycle <= 700 + 27, "{h:?}");
    assert_eq!(r.controller.phase(), Phase::Stopped);
}
