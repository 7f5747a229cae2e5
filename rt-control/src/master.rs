//! CANopen master: NMT (reset communication, start), heartbeat consumer
//! with timeout, EMCY reception, and the SDO configuration script that maps
//! the PDOs and sets the CiA 402 mode on every drive at bring-up.
//!
//! The master is driven from the control cycle: [`Master::on_frame`] for
//! every received frame, [`Master::poll`] once per cycle to advance
//! bring-up, retry SDOs and check heartbeats. Frames to send go into a
//! caller-provided fixed-capacity queue.
//!
//! ```
//! use mobiscan_rt_control::master::{Master, MasterConfig, NodeRole};
//! use mobiscan_rt_control::report::Report;
//! let cfg = MasterConfig::for_test(&[(1, NodeRole::Drive), (16, NodeRole::EStop)]);
//! let mut m = Master::new(cfg);
//! let mut out = heapless::Vec::<_, 48>::new();
//! let mut report = Report::new();
//! m.poll(0, 0, &mut out, &mut report);
//! assert_eq!(out[0].data(), &[0x82, 0x00]); // NMT reset communication, all nodes
//! ```

use crate::report::{BadInput, Event, Fault, Report};
use crate::sdo::{SdoClient, SdoError, SdoJob, SdoStep, SdoValue};
use heapless::Vec as HVec;
use mobiscan_shared::canopen::{
    CanFrame, CobKind, Emcy, NmtCommand, NmtState, SdoResponse, classify, cob, nmt, od301, od402,
    pdo_map_entry,
};

/// Maximum nodes on the bus.
pub const MAX_NODES: usize = 9;
/// Output queue type.
pub type TxQueue = HVec<CanFrame, 48>;

/// What a node is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeRole {
    /// A CiA 402 wheel drive.
    Drive,
    /// The E-stop input module.
    EStop,
}

/// Master settings (from the robot config).
#[derive(Debug, Clone)]
pub struct MasterConfig {
    /// Nodes and roles.
    pub nodes: HVec<(u8, NodeRole), MAX_NODES>,
    /// Heartbeat producer time written to the nodes, ms.
    pub heartbeat_producer_ms: u16,
    /// Consumer timeout, ns.
    pub heartbeat_timeout_ns: u64,
    /// SDO timeout, ns.
    pub sdo_timeout_ns: u64,
    /// SDO retries.
    pub sdo_retries: u8,
    /// Bring-up timeout, ns.
    pub bringup_timeout_ns: u64,
    /// CiA 402 mode of operation to set.
    pub mode: i8,
    /// Profile acceleration for profile-velocity mode (increments/s²).
    pub profile_accel: u32,
}

impl MasterConfig {
    /// Defaults for tests and examples.
    pub fn for_test(nodes: &[(u8, NodeRole)]) -> Self {
        let mut v = HVec::new();
        for n in nodes {
            let _ = v.push(*n);
        }
        Self {
            nodes: v,
            heartbeat_producer_ms: 50,
            heartbeat_timeout_ns: 200_000_000,
            sdo_timeout_ns: 50_000_000,
            sdo_retries: 2,
            bringup_timeout_ns: 5_000_000_000,
            mode: od402::MODE_CSV,
            profile_accel: 100_000,
        }
    }
}

/// Bring-up phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BusPhase {
    /// Reset communication sent; waiting for every boot-up message.
    WaitBoot,
    /// Running the SDO configuration scripts.
    Configure,
    /// NMT start sent; waiting for every node to report Operational.
    WaitOperational,
    /// All nodes operational; PDO traffic is live.
    Operational,
    /// Bring-up failed (fault latched).
    Failed,
}

#[derive(Debug, Clone)]
struct NodeCtx {
    node: u8,
    role: NodeRole,
    booted: bool,
    nmt: Option<NmtState>,
    last_hb_ns: Option<u64>,
    hb_lost: bool,
    sdo: SdoClient,
    script: HVec<SdoJob, 40>,
    step: usize,
    configured: bool,
}

/// The CANopen master.
#[derive(Debug, Clone)]
pub struct Master {
    cfg: MasterConfig,
    nodes: HVec<NodeCtx, MAX_NODES>,
    phase: BusPhase,
    started: bool,
    phase_ns: u64,
    monitor_from_ns: u64,
}

fn script_for(node: u8, role: NodeRole, cfg: &MasterConfig) -> HVec<SdoJob, 40> {
    let mut s: HVec<SdoJob, 40> = HVec::new();
    let mut add = |j: SdoJob| {
        let _ = s.push(j);
    };
    let n = u32::from(node);
    if role == NodeRole::Drive {
        add(SdoJob::Read {
            index: od301::DEVICE_TYPE,
            sub: 0,
        });
        add(SdoJob::Read {
            index: od301::DEVICE_NAME,
            sub: 0,
        });
    }
    add(SdoJob::write_u16(
        od301::HEARTBEAT_TIME,
        0,
        cfg.heartbeat_producer_ms,
    ));
    if role == NodeRole::Drive {
        add(SdoJob::write_u8(
            od402::MODES_OF_OPERATION,
            0,
            cfg.mode as u8,
        ));
        // RPDO1: controlword + target velocity, applied at SYNC.
        let rpdo = u32::from(cob::RPDO[0]) + n;
        add(SdoJob::write_u32(
            od301::RPDO_COMM,
            1,
            od301::PDO_INVALID | rpdo,
        ));
        add(SdoJob::write_u8(od301::RPDO_MAP, 0, 0));
        add(SdoJob::write_u32(
            od301::RPDO_MAP,
            1,
            pdo_map_entry(od402::CONTROLWORD, 0, 16),
        ));
        add(SdoJob::write_u32(
            od301::RPDO_MAP,
            2,
            pdo_map_entry(od402::TARGET_VELOCITY, 0, 32),
        ));
        add(SdoJob::write_u8(od301::RPDO_MAP, 0, 2));
        add(SdoJob::write_u8(od301::RPDO_COMM, 2, 1));
        add(SdoJob::write_u32(od301::RPDO_COMM, 1, rpdo));
        // TPDO1: statusword + position actual, on every SYNC.
        let tpdo1 = u32::from(cob::TPDO[0]) + n;
        add(SdoJob::write_u32(
            od301::TPDO_COMM,
            1,
            od301::PDO_INVALID | tpdo1,
        ));
        add(SdoJob::write_u8(od301::TPDO_MAP, 0, 0));
        add(SdoJob::write_u32(
            od301::TPDO_MAP,
            1,
            pdo_map_entry(od402::STATUSWORD, 0, 16),
        ));
        add(SdoJob::write_u32(
            od301::TPDO_MAP,
            2,
            pdo_map_entry(od402::POSITION_ACTUAL, 0, 32),
        ));
        add(SdoJob::write_u8(od301::TPDO_MAP, 0, 2));
        add(SdoJob::write_u8(od301::TPDO_COMM, 2, 1));
        add(SdoJob::write_u32(od301::TPDO_COMM, 1, tpdo1));
        // TPDO2: velocity actual, on every SYNC.
        let tpdo2 = u32::from(cob::TPDO[1]) + n;
        add(SdoJob::write_u32(
            od301::TPDO_COMM + 1,
            1,
            od301::PDO_INVALID | tpdo2,
        ));
        add(SdoJob::write_u8(od301::TPDO_MAP + 1, 0, 0));
        add(SdoJob::write_u32(
            od301::TPDO_MAP + 1,
            1,
            pdo_map_entry(od402::VELOCITY_ACTUAL, 0, 32),
        ));
        add(SdoJob::write_u8(od301::TPDO_MAP + 1, 0, 1));
        add(SdoJob::write_u8(od301::TPDO_COMM + 1, 2, 1));
        add(SdoJob::write_u32(od301::TPDO_COMM + 1, 1, tpdo2));
        if cfg.mode == od402::MODE_PROFILE_VELOCITY {
            add(SdoJob::write_u32(
                od402::PROFILE_ACCELERATION,
                0,
                cfg.profile_accel,
            ));
        }
    }
    s
}

/// What a received frame was, for the caller.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Routed {
    /// Consumed by the master.
    Handled,
    /// A TPDO (`n` 0-based) from a configured node, for the caller.
    Tpdo {
        /// PDO number (0-based).
        pdo: u8,
        /// Node.
        node: u8,
    },
    /// Not for us (counted).
    Ignored,
}

impl Master {
    /// A master for the configured nodes.
    pub fn new(cfg: MasterConfig) -> Self {
        let mut nodes = HVec::new();
        for &(node, role) in &cfg.nodes {
            let _ = nodes.push(NodeCtx {
                node,
                role,
                booted: false,
                nmt: None,
                last_hb_ns: None,
                hb_lost: false,
                sdo: SdoClient::new(node, cfg.sdo_timeout_ns, cfg.sdo_retries),
                script: script_for(node, role, &cfg),
                step: 0,
                configured: false,
            });
        }
        Self {
            cfg,
            nodes,
            phase: BusPhase::WaitBoot,
            started: false,
            phase_ns: 0,
            monitor_from_ns: 0,
        }
    }

    /// Bring-up phase.
    pub fn phase(&self) -> BusPhase {
        self.phase
    }

    /// Whether PDO traffic is live.
    pub fn operational(&self) -> bool {
        self.phase == BusPhase::Operational
    }

    /// Whether `node` has a heartbeat problem now.
    pub fn node_lost(&self, node: u8) -> bool {
        self.nodes.iter().any(|n| n.node == node && n.hb_lost)
    }

    /// Whether every node sent a heartbeat within the timeout and is Operational.
    pub fn all_healthy(&self, now: u64) -> bool {
        self.nodes.iter().all(|n| {
            n.nmt == Some(NmtState::Operational)
                && n.last_hb_ns
                    .is_some_and(|t| now.saturating_sub(t) < self.cfg.heartbeat_timeout_ns)
        })
    }

    /// Starts bring-up again from NMT reset communication (after a reset
    /// with a node that rebooted or left Operational: its PDO mapping and
    /// mode must be written again).
    pub fn restart(&mut self) {
        for n in &mut self.nodes {
            n.booted = false;
            n.configured = false;
            n.step = 0;
            n.hb_lost = false;
            n.nmt = None;
            n.sdo = SdoClient::new(n.node, self.cfg.sdo_timeout_ns, self.cfg.sdo_retries);
        }
        self.phase = BusPhase::WaitBoot;
        self.started = false;
    }

    /// Clears heartbeat-lost flags of nodes that are back (after a reset).
    pub fn rearm(&mut self, now: u64) {
        for n in &mut self.nodes {
            if n.last_hb_ns
                .is_some_and(|t| now.saturating_sub(t) < self.cfg.heartbeat_timeout_ns)
            {
                n.hb_lost = false;
            }
        }
    }

    fn find(&mut self, node: u8) -> Option<&mut NodeCtx> {
        self.nodes.iter_mut().find(|n| n.node == node)
    }

    /// Handles one received frame.
    pub fn on_frame(
        &mut self,
        f: &CanFrame,
        now: u64,
        cycle: u64,
        tx: &mut TxQueue,
        report: &mut Report,
    ) -> Routed {
        if f.extended || f.rtr {
            report.bad_input(BadInput::IgnoredCan, f.id);
            return Routed::Ignored;
        }
        let kind = classify(f.id);
        let node_id = match kind {
            CobKind::Emcy(n) | CobKind::Tpdo(_, n) | CobKind::SdoTx(n) | CobKind::Heartbeat(n) => n,
            CobKind::Nmt
            | CobKind::Sync
            | CobKind::Rpdo(..)
            | CobKind::SdoRx(_)
            | CobKind::Other => {
                // Another master's traffic or something we do not use.
                report.bad_input(BadInput::IgnoredCan, f.id);
                return Routed::Ignored;
            }
        };
        let phase = self.phase;
        let operational_phase = matches!(phase, BusPhase::WaitOperational | BusPhase::Operational);
        let Some(n) = self.find(node_id) else {
            report.bad_input(BadInput::UnexpectedNode, f.id);
            return Routed::Ignored;
        };
        match kind {
            CobKind::Heartbeat(_) => {
                let state = if f.len == 1 {
                    NmtState::from_u8(f.bytes[0])
                } else {
                    None
                };
                let Some(state) = state else {
                    report.bad_input(BadInput::BadCanPayload, f.id);
                    return Routed::Ignored;
                };
                if state == NmtState::BootUp {
                    if n.booted && operational_phase {
                        report.latch(Fault::NodeRebooted, cycle, u32::from(node_id));
                    }
                    n.booted = true;
                    n.nmt = Some(NmtState::PreOperational);
                } else {
                    n.nmt = Some(state);
                }
                n.last_hb_ns = Some(now);
                if phase == BusPhase::Operational
                    && state != NmtState::Operational
                    && state != NmtState::BootUp
                {
                    report.latch(Fault::NodeNotOperational, cycle, u32::from(node_id));
                }
                Routed::Handled
            }
            CobKind::Emcy(_) => {
                let Some(e) = Emcy::parse(f) else {
                    report.bad_input(BadInput::BadCanPayload, f.id);
                    return Routed::Ignored;
                };
                report.event(Event::Emcy {
                    node: node_id,
                    code: e.error_code,
                });
                if e.error_code != 0 && n.role == NodeRole::Drive {
                    report.latch(
                        Fault::DriveFault,
                        cycle,
                        (u32::from(node_id) << 16) | u32::from(e.error_code),
                    );
                }
                Routed::Handled
            }
            CobKind::SdoTx(_) => {
                let Some(resp) = SdoResponse::parse(f) else {
                    report.bad_input(BadInput::BadCanPayload, f.id);
                    return Routed::Ignored;
                };
                if let SdoResponse::Abort { code, .. } = resp {
                    report.bad_input(BadInput::SdoAbort, code);
                }
                let step = n.sdo.on_response(&resp, now);
                self.handle_sdo_step(node_id, step, cycle, tx, report);
                Routed::Handled
            }
            CobKind::Tpdo(pdo, _) => {
                if !operational_phase {
                    report.bad_input(BadInput::IgnoredCan, f.id);
                    return Routed::Ignored;
                }
                Routed::Tpdo { pdo, node: node_id }
            }
            _ => Routed::Ignored,
        }
    }

    fn handle_sdo_step(
        &mut self,
        node: u8,
        step: SdoStep,
        cycle: u64,
        tx: &mut TxQueue,
        report: &mut Report,
    ) {
        match step {
            SdoStep::Send(f) => {
                if tx.push(f).is_err() {
                    report.bad_input(BadInput::CanSendError, f.id);
                }
            }
            SdoStep::AbortAndDone(f, e) => {
                let _ = tx.push(f);
                self.sdo_done(node, Err(e), cycle, report);
            }
            SdoStep::Done(r) => self.sdo_done(node, r, cycle, report),
            SdoStep::Unexpected => report.bad_input(BadInput::StraySdo, u32::from(node)),
            SdoStep::Idle => {}
        }
    }

    fn sdo_done(
        &mut self,
        node: u8,
        r: Result<SdoValue, SdoError>,
        cycle: u64,
        report: &mut Report,
    ) {
        let Some(n) = self.find(node) else { return };
        let Some(job) = n.script.get(n.step).cloned() else {
            return;
        };
        match r {
            Ok(v) => {
                if let SdoJob::Read { index, .. } = job {
                    if index == od301::DEVICE_TYPE {
                        // CiA 402 profile number in the low 16 bits.
                        if v.as_u32().map(|t| t & 0xFFFF) != Some(402) {
                            report.latch(Fault::BadDevice, cycle, u32::from(node));
                            self.phase = BusPhase::Failed;
                            return;
                        }
                    } else if index == od301::DEVICE_NAME
                        && let SdoValue::Data(d) = &v
                    {
                        let mut name = [0u8; 32];
                        let len = d.len().min(32);
                        name[..len].copy_from_slice(&d[..len]);
                        report.event(Event::DeviceName {
                            node,
                            name,
                            len: len as u8,
                        });
                    }
                }
                n.step += 1;
                if n.step >= n.script.len() {
                    n.configured = true;
                }
            }
            Err(e) => {
                let (index, sub) = job.object();
                let _ = e;
                report.latch(
                    Fault::SdoFailure,
                    cycle,
                    (u32::from(node) << 24) | (u32::from(index) << 8) | u32::from(sub),
                );
                self.phase = BusPhase::Failed;
            }
        }
    }

    /// Advances bring-up, SDO timeouts and the heartbeat consumer.
    pub fn poll(&mut self, now: u64, cycle: u64, tx: &mut TxQueue, report: &mut Report) {
        if !self.started {
            self.started = true;
            self.phase_ns = now;
            let _ = tx.push(nmt(NmtCommand::ResetCommunication, 0));
            report.event(Event::Milestone("NMT reset communication sent", 0));
            return;
        }
        let in_time = now.saturating_sub(self.phase_ns) < self.cfg.bringup_timeout_ns;
        match self.phase {
            BusPhase::WaitBoot => {
                if self.nodes.iter().all(|n| n.booted) {
                    self.phase = BusPhase::Configure;
                    report.event(Event::Milestone(
                        "all nodes booted; configuring over SDO",
                        self.nodes.len() as u32,
                    ));
                } else if !in_time {
                    let missing = self.nodes.iter().find(|n| !n.booted).map_or(0, |n| n.node);
                    report.latch(Fault::BringupTimeout, cycle, u32::from(missing));
                    self.phase = BusPhase::Failed;
                }
            }
            BusPhase::Configure => {
                for i in 0..self.nodes.len() {
                    let node = self.nodes[i].node;
                    let step = self.nodes[i].sdo.poll(now);
                    self.handle_sdo_step(node, step, cycle, tx, report);
                    if self.phase == BusPhase::Failed {
                        return;
                    }
                    let n = &mut self.nodes[i];
                    if !n.configured
                        && !n.sdo.busy()
                        && let Some(job) = n.script.get(n.step).cloned()
                        && let Ok(f) = n.sdo.start(job, now)
                    {
                        let _ = tx.push(f);
                    }
                }
                if self.nodes.iter().all(|n| n.configured) {
                    let _ = tx.push(nmt(NmtCommand::Start, 0));
                    self.phase = BusPhase::WaitOperational;
                    self.monitor_from_ns = now;
                    report.event(Event::Milestone("configuration done; NMT start sent", 0));
                } else if !in_time {
                    let missing = self
                        .nodes
                        .iter()
                        .find(|n| !n.configured)
                        .map_or(0, |n| n.node);
                    report.latch(Fault::BringupTimeout, cycle, u32::from(missing));
                    self.phase = BusPhase::Failed;
                }
            }
            BusPhase::WaitOperational => {
                if self
                    .nodes
                    .iter()
                    .all(|n| n.nmt == Some(NmtState::Operational))
                {
                    self.phase = BusPhase::Operational;
                    report.event(Event::Milestone("all nodes operational", 0));
                } else if !in_time {
                    let missing = self
                        .nodes
                        .iter()
                        .find(|n| n.nmt != Some(NmtState::Operational))
                        .map_or(0, |n| n.node);
                    report.latch(Fault::BringupTimeout, cycle, u32::from(missing));
                    self.phase = BusPhase::Failed;
                }
            }
            BusPhase::Operational | BusPhase::Failed => {}
        }
        if matches!(
            self.phase,
            BusPhase::WaitOperational | BusPhase::Operational
        ) {
            let timeout = self.cfg.heartbeat_timeout_ns;
            let from = self.monitor_from_ns;
            for n in &mut self.nodes {
                let last = n.last_hb_ns.unwrap_or(0).max(from);
                if now.saturating_sub(last) >= timeout && !n.hb_lost {
                    n.hb_lost = true;
                    report.latch(Fault::HeartbeatLost, cycle, u32::from(n.node));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mobiscan_shared::canopen::{SdoRequest, heartbeat};

    /// A tiny scripted server that acks every write and answers reads.
    fn answer(req: &CanFrame) -> Option<CanFrame> {
        let node = (req.id - 0x600) as u8;
        match SdoRequest::parse(req)? {
            SdoRequest::DownloadExpedited { index, sub, .. } => {
                Some(SdoResponse::DownloadAck { index, sub }.to_frame(node))
            }
            SdoRequest::UploadInitiate { index, sub } if index == 0x1000 => Some(
                SdoResponse::UploadExpedited {
                    index,
                    sub,
                    data: 0x0002_0192u32.to_le_bytes(),
                    len: 4,
                }
                .to_frame(node),
            ),
            SdoRequest::UploadInitiate { index, sub } => Some(
                SdoResponse::UploadExpedited {
                    index,
                    sub,
                    data: *b"drv1",
                    len: 4,
                }
                .to_frame(node),
            ),
            _ => None,
        }
    }

    fn run(m: &mut Master, abort_on: Option<u16>) -> (Report, u64) {
        let mut report = Report::new();
        let mut pending: Vec<CanFrame> = Vec::new();
        let mut t = 0u64;
        for cycle in 0..2000u64 {
            let mut tx = TxQueue::new();
            for f in std::mem::take(&mut pending) {
                m.on_frame(&f, t, cycle, &mut tx, &mut report);
            }
            m.poll(t, cycle, &mut tx, &mut report);
            for f in &tx {
                if f.id == 0 && f.bytes[0] == 0x82 {
                    pending.push(heartbeat(1, NmtState::BootUp));
                    pending.push(heartbeat(16, NmtState::BootUp));
                } else if f.id == 0 && f.bytes[0] == 0x01 {
                    pending.push(heartbeat(1, NmtState::Operational));
                    pending.push(heartbeat(16, NmtState::Operational));
                } else if (0x601..0x680).contains(&f.id) {
                    let sdo = SdoRequest::parse(f);
                    if let (Some(code), Some(SdoRequest::DownloadExpedited { index, sub, .. })) =
                        (abort_on, sdo)
                        && index == code
                    {
                        pending.push(
                            SdoResponse::Abort {
                                index,
                                sub,
                                code: 0x0609_0030,
                            }
                            .to_frame((f.id - 0x600) as u8),
                        );
                        continue;
                    }
                    if let Some(r) = answer(f) {
                        pending.push(r);
                    }
                }
            }
            if m.phase() == BusPhase::Operational || m.phase() == BusPhase::Failed {
                return (report, cycle);
            }
            t += 2_000_000;
        }
        (report, 2000)
    }

    #[test]
    fn bring_up_reaches_operational() {
        let mut m = Master::new(MasterConfig::for_test(&[
            (1, NodeRole::Drive),
            (16, NodeRole::EStop),
        ]));
        let (report, cycles) = run(&mut m, None);
        assert_eq!(m.phase(), BusPhase::Operational);
        assert!(!report.any_fault());
        assert!(cycles < 40, "{cycles}");
    }

    #[test]
    fn sdo_abort_fails_bring_up_with_a_named_fault() {
        let mut m = Master::new(MasterConfig::for_test(&[
            (1, NodeRole::Drive),
            (16, NodeRole::EStop),
        ]));
        let (report, _) = run(&mut m, Some(0x6060));
        assert_eq!(m.phase(), BusPhase::Failed);
        let f: Vec<_> = report.latched().collect();
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].fault, Fault::SdoFailure);
        assert_eq!(f[0].detail >> 24, 1);
        assert_eq!((f[0].detail >> 8) & 0xFFFF, 0x6060);
        assert_eq!(report.counters.get(BadInput::SdoAbort), 1);
    }

    #[test]
    fn heartbeat_timeout_and_unknown_nodes() {
        let mut m = Master::new(MasterConfig::for_test(&[
            (1, NodeRole::Drive),
            (16, NodeRole::EStop),
        ]));
        let (mut report, _) = run(&mut m, None);
        let mut tx = TxQueue::new();
        // Unknown node, malformed heartbeat, RTR frame: counted, no fault.
        m.on_frame(
            &heartbeat(9, NmtState::Operational),
            0,
            0,
            &mut tx,
            &mut report,
        );
        m.on_frame(
            &CanFrame::new(0x701, [5, 5, 0, 0, 0, 0, 0, 0], 2),
            0,
            0,
            &mut tx,
            &mut report,
        );
        assert_eq!(report.counters.get(BadInput::UnexpectedNode), 1);
        assert_eq!(report.counters.get(BadInput::BadCanPayload), 1);
        assert!(!report.any_fault());
        // 300 ms of silence.
        m.poll(10_000_000_000, 1, &mut tx, &mut report);
        assert!(report.is_latched(Fault::HeartbeatLost));
        assert!(m.node_lost(1) && m.node_lost(16));
    }
}
