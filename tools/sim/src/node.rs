//! Simulated CANopen nodes: CiA 402 wheel drives with an object dictionary
//! (PDO communication and mapping parameters, 0x1017, 0x6040…), an SDO
//! server (expedited and segmented), NMT, heartbeat, EMCY, SYNC-triggered
//! PDOs, the CiA 402 state machine and motor dynamics with an encoder; and
//! the E-stop input module.
//!
//! ```
//! use mobiscan_sim::node::{DriveParams, SimDrive};
//! use mobiscan_shared::canopen::{nmt, NmtCommand};
//! let mut d = SimDrive::new(1, DriveParams::default());
//! let mut out = Vec::new();
//! d.on_frame(&nmt(NmtCommand::ResetCommunication, 0), 0, &mut out);
//! assert_eq!(out[0].id, 0x701); // boot-up
//! ```

use mobiscan_shared::canopen::{
    CanFrame, CobKind, DriveCommand, DriveState, Emcy, NmtCommand, NmtState, SdoRequest,
    SdoResponse, abort, classify, cob, decode_controlword, od301, od402, parse_nmt,
};

/// Drive model parameters (increments = encoder counts at the motor).
#[derive(Debug, Clone, Copy)]
pub struct DriveParams {
    /// Velocity time constant in operation, s.
    pub tau: f64,
    /// Motor acceleration limit, increments/s².
    pub accel_limit: f64,
    /// Quick-stop deceleration, increments/s².
    pub quick_stop_decel: f64,
    /// RPDO watchdog: no RPDO this long in operation → quick stop, ns.
    pub rpdo_watchdog_ns: u64,
}

impl Default for DriveParams {
    fn default() -> Self {
        Self {
            tau: 0.01,
            accel_limit: 1.0e6,
            quick_stop_decel: 5.0e5,
            rpdo_watchdog_ns: 100_000_000,
        }
    }
}

#[derive(Debug, Clone, Default)]
struct Pdo {
    cob: u32,
    trans: u8,
    map: Vec<u32>,
    count: u8,
}

#[derive(Debug, Clone)]
enum SdoSrv {
    Idle,
    Download {
        index: u16,
        sub: u8,
        size: usize,
        data: Vec<u8>,
        toggle: bool,
    },
    Upload {
        data: Vec<u8>,
        offset: usize,
        toggle: bool,
    },
}

/// What kind of node.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    /// CiA 402 drive.
    Drive,
    /// E-stop input module (CiA 401-like, TPDO1 byte 0 bit 0 = circuit closed).
    EStop,
}

/// Counters for the summary.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct NodeStats {
    /// SDO requests served.
    pub sdo_requests: u64,
    /// SDO aborts sent.
    pub sdo_aborts: u64,
    /// RPDOs accepted.
    pub rpdos: u64,
    /// TPDOs sent.
    pub tpdos: u64,
    /// Heartbeats sent.
    pub heartbeats: u64,
    /// RPDOs with a length not matching the mapping.
    pub rpdo_length_errors: u64,
    /// Watchdog trips.
    pub watchdog_trips: u64,
}

/// A simulated node.
#[derive(Debug, Clone)]
pub struct SimDrive {
    /// Node id.
    pub node: u8,
    /// Kind.
    pub kind: NodeKind,
    params: DriveParams,
    /// NMT state (None before the first boot).
    pub nmt: Option<NmtState>,
    /// Silent (cable cut): sends and accepts nothing.
    pub silent: bool,
    heartbeat_ms: u16,
    last_hb_ns: u64,
    rpdo: Pdo,
    tpdo: [Pdo; 2],
    sync_count: u32,
    pending_rpdo: Option<[u8; 8]>,
    pending_len: u8,
    last_rpdo_ns: Option<u64>,
    sdo: SdoSrv,
    user_tag: Vec<u8>,
    /// CiA 402 state.
    pub state: DriveState,
    controlword: u16,
    /// Modes of operation.
    pub mode: i8,
    target_velocity: i32,
    profile_accel: u32,
    /// Velocity actual, increments/s.
    pub velocity: f64,
    /// Position actual, increments.
    pub position: f64,
    /// Injected fault code (0 = none).
    pub fault_code: u16,
    /// E-stop module: circuit closed.
    pub estop_closed: bool,
    /// States visited, in order (for the bring-up check).
    pub visited: Vec<DriveState>,
    /// NMT states visited.
    pub nmt_visited: Vec<NmtState>,
    /// Counters.
    pub stats: NodeStats,
}

fn name_of(node: u8, kind: NodeKind) -> Vec<u8> {
    match kind {
        NodeKind::Drive => format!("mobiscan-sim-drive-{node}").into_bytes(),
        NodeKind::EStop => format!("mobiscan-sim-estop-{node}").into_bytes(),
    }
}

impl SimDrive {
    /// A drive on `node`.
    pub fn new(node: u8, params: DriveParams) -> Self {
        Self::with_kind(node, NodeKind::Drive, params)
    }

    /// A node of `kind`.
    pub fn with_kind(node: u8, kind: NodeKind, params: DriveParams) -> Self {
        let mut s = Self {
            node,
            kind,
            params,
            nmt: None,
            silent: false,
            heartbeat_ms: 0,
            last_hb_ns: 0,
            rpdo: Pdo::default(),
            tpdo: [Pdo::default(), Pdo::default()],
            sync_count: 0,
            pending_rpdo: None,
            pending_len: 0,
            last_rpdo_ns: None,
            sdo: SdoSrv::Idle,
            user_tag: Vec::new(),
            state: DriveState::NotReadyToSwitchOn,
            controlword: 0,
            mode: 0,
            target_velocity: 0,
            profile_accel: 100_000,
            velocity: 0.0,
            position: 0.0,
            fault_code: 0,
            estop_closed: true,
            visited: Vec::new(),
            nmt_visited: Vec::new(),
            stats: NodeStats::default(),
        };
        s.reset_comm();
        s
    }

    fn reset_comm(&mut self) {
        let n = u32::from(self.node);
        // CiA 301 default connection set; drives ship with an unmapped RPDO1.
        self.rpdo = Pdo {
            cob: u32::from(cob::RPDO[0]) + n,
            trans: 0xFF,
            map: vec![0; 8],
            count: 0,
        };
        self.tpdo = [
            Pdo {
                cob: u32::from(cob::TPDO[0]) + n,
                trans: if self.kind == NodeKind::EStop {
                    1
                } else {
                    0xFF
                },
                map: vec![0; 8],
                count: 0,
            },
            Pdo {
                cob: od301::PDO_INVALID | (u32::from(cob::TPDO[1]) + n),
                trans: 0xFF,
                map: vec![0; 8],
                count: 0,
            },
        ];
        if self.kind == NodeKind::EStop {
            self.tpdo[0].map[0] = 0x6000_0108;
            self.tpdo[0].count = 1;
        }
        self.heartbeat_ms = 0;
        self.sdo = SdoSrv::Idle;
        self.pending_rpdo = None;
    }

    fn set_nmt(&mut self, s: NmtState) {
        self.nmt = Some(s);
        if self.nmt_visited.last() != Some(&s) {
            self.nmt_visited.push(s);
        }
    }

    fn set_state(&mut self, s: DriveState) {
        self.state = s;
        if self.visited.last() != Some(&s) {
            self.visited.push(s);
        }
    }

    /// Boots (power on / reset): sends the boot-up message.
    pub fn boot(&mut self, out: &mut Vec<CanFrame>) {
        self.reset_comm();
        self.set_nmt(NmtState::BootUp);
        if !self.silent {
            out.push(mobiscan_shared::canopen::heartbeat(
                self.node,
                NmtState::BootUp,
            ));
        }
        self.set_nmt(NmtState::PreOperational);
        if self.state == DriveState::NotReadyToSwitchOn {
            self.set_state(if self.fault_code != 0 {
                DriveState::Fault
            } else {
                DriveState::SwitchOnDisabled
            });
        }
    }

    /// Injects a drive fault: EMCY, fault state, power stage off.
    pub fn inject_fault(&mut self, code: u16, out: &mut Vec<CanFrame>) {
        self.fault_code = code;
        self.set_state(DriveState::Fault);
        if !self.silent {
            out.push(
                Emcy {
                    error_code: code,
                    error_register: 0x03,
                    vendor: [0; 5],
                }
                .to_frame(self.node),
            );
        }
    }

    fn statusword(&self) -> u16 {
        let mut sw = self.state.statusword_bits() | 0x0200; // remote
        if self.state == DriveState::OperationEnabled
            && (f64::from(self.target_velocity) - self.velocity).abs() < 100.0
        {
            sw |= 0x0400; // target reached
        }
        sw
    }

    fn read_object(&self, index: u16, sub: u8) -> Result<Vec<u8>, u32> {
        let drive = self.kind == NodeKind::Drive;
        let pdo_comm = |p: &Pdo| match sub {
            0 => Ok(vec![2]),
            1 => Ok(p.cob.to_le_bytes().to_vec()),
            2 => Ok(vec![p.trans]),
            _ => Err(abort::NO_SUBINDEX),
        };
        let pdo_map = |p: &Pdo| match sub {
            0 => Ok(vec![p.count]),
            1..=8 => Ok(p.map[usize::from(sub) - 1].to_le_bytes().to_vec()),
            _ => Err(abort::NO_SUBINDEX),
        };
        if sub != 0 && !(0x1400..0x1C00).contains(&index) && index != 0x6000 {
            return Err(abort::NO_SUBINDEX);
        }
        match index {
            od301::DEVICE_TYPE => Ok((if drive { 0x0002_0192u32 } else { 0x0000_0191 })
                .to_le_bytes()
                .to_vec()),
            od301::ERROR_REGISTER => Ok(vec![if self.fault_code != 0 { 0x03 } else { 0 }]),
            od301::DEVICE_NAME => Ok(name_of(self.node, self.kind)),
            od301::HEARTBEAT_TIME => Ok(self.heartbeat_ms.to_le_bytes().to_vec()),
            0x1400 if drive => pdo_comm(&self.rpdo),
            0x1600 if drive => pdo_map(&self.rpdo),
            0x1800 => pdo_comm(&self.tpdo[0]),
            0x1801 if drive => pdo_comm(&self.tpdo[1]),
            0x1A00 => pdo_map(&self.tpdo[0]),
            0x1A01 if drive => pdo_map(&self.tpdo[1]),
            0x2001 if drive => Ok(self.user_tag.clone()),
            0x6000 if !drive && sub == 1 => Ok(vec![u8::from(self.estop_closed)]),
            0x6000 if !drive && sub == 0 => Ok(vec![1]),
            od402::ERROR_CODE if drive => Ok(self.fault_code.to_le_bytes().to_vec()),
            od402::CONTROLWORD if drive => Ok(self.controlword.to_le_bytes().to_vec()),
            od402::STATUSWORD if drive => Ok(self.statusword().to_le_bytes().to_vec()),
            od402::MODES_OF_OPERATION | od402::MODES_DISPLAY if drive => Ok(vec![self.mode as u8]),
            od402::POSITION_ACTUAL if drive => {
                Ok((self.position as i64 as i32).to_le_bytes().to_vec())
            }
            od402::VELOCITY_ACTUAL if drive => {
                Ok((self.velocity.round() as i32).to_le_bytes().to_vec())
            }
            od402::TARGET_VELOCITY if drive => Ok(self.target_velocity.to_le_bytes().to_vec()),
            od402::PROFILE_ACCELERATION if drive => Ok(self.profile_accel.to_le_bytes().to_vec()),
            _ => Err(abort::NO_OBJECT),
        }
    }

    fn mappable(entry: u32, drive: bool) -> bool {
        let index = (entry >> 16) as u16;
        let bits = entry & 0xFF;
        match index {
            od402::CONTROLWORD | od402::STATUSWORD | od402::ERROR_CODE => drive && bits == 16,
            od402::POSITION_ACTUAL | od402::VELOCITY_ACTUAL | od402::TARGET_VELOCITY => {
                drive && bits == 32
            }
            od402::MODES_DISPLAY => drive && bits == 8,
            0x6000 => !drive && bits == 8,
            _ => false,
        }
    }

    fn write_object(&mut self, index: u16, sub: u8, data: &[u8]) -> Result<(), u32> {
        let drive = self.kind == NodeKind::Drive;
        let u = |n: usize| -> Result<u32, u32> {
            if data.len() != n {
                return Err(abort::LENGTH_MISMATCH);
            }
            let mut b = [0u8; 4];
            b[..n].copy_from_slice(data);
            Ok(u32::from_le_bytes(b))
        };
        let operational = self.nmt == Some(NmtState::Operational);
        match index {
            od301::HEARTBEAT_TIME if sub == 0 => {
                self.heartbeat_ms = u(2)? as u16;
                Ok(())
            }
            0x1400 | 0x1800 | 0x1801 | 0x1600 | 0x1A00 | 0x1A01 => {
                if !drive && index != 0x1800 && index != 0x1A00 {
                    return Err(abort::NO_OBJECT);
                }
                let p = match index {
                    0x1400 | 0x1600 => &mut self.rpdo,
                    0x1800 | 0x1A00 => &mut self.tpdo[0],
                    _ => &mut self.tpdo[1],
                };
                let is_comm = matches!(index, 0x1400 | 0x1800 | 0x1801);
                if is_comm {
                    match sub {
                        1 => {
                            p.cob = u(4)?;
                            Ok(())
                        }
                        2 => {
                            p.trans = u(1)? as u8;
                            Ok(())
                        }
                        0 => Err(abort::READ_ONLY),
                        _ => Err(abort::NO_SUBINDEX),
                    }
                } else {
                    // Mapping may change only while the PDO is invalid (CiA 301 §7.5.2.36).
                    if p.cob & od301::PDO_INVALID == 0 || operational {
                        return Err(abort::DEVICE_STATE);
                    }
                    match sub {
                        0 => {
                            let n = u(1)? as u8;
                            if n > 8 {
                                return Err(abort::BAD_VALUE);
                            }
                            let bits: u32 = p.map[..usize::from(n)].iter().map(|e| e & 0xFF).sum();
                            if bits > 64
                                || p.map[..usize::from(n)]
                                    .iter()
                                    .any(|e| !Self::mappable(*e, drive))
                            {
                                return Err(abort::NOT_MAPPABLE);
                            }
                            p.count = n;
                            Ok(())
                        }
                        1..=8 => {
                            if p.count != 0 {
                                return Err(abort::DEVICE_STATE);
                            }
                            let e = u(4)?;
                            if !Self::mappable(e, drive) {
                                return Err(abort::NOT_MAPPABLE);
                            }
                            p.map[usize::from(sub) - 1] = e;
                            Ok(())
                        }
                        _ => Err(abort::NO_SUBINDEX),
                    }
                }
            }
            0x2001 if drive && sub == 0 => {
                self.user_tag = data.to_vec();
                Ok(())
            }
            od402::CONTROLWORD if drive && sub == 0 => {
                self.controlword = u(2)? as u16;
                Ok(())
            }
            od402::MODES_OF_OPERATION if drive && sub == 0 => {
                let m = u(1)? as u8 as i8;
                if m != od402::MODE_CSV && m != od402::MODE_PROFILE_VELOCITY {
                    return Err(abort::BAD_VALUE);
                }
                self.mode = m;
                Ok(())
            }
            od402::TARGET_VELOCITY if drive && sub == 0 => {
                self.target_velocity = u(4)? as i32;
                Ok(())
            }
            od402::PROFILE_ACCELERATION if drive && sub == 0 => {
                self.profile_accel = u(4)?;
                Ok(())
            }
            od301::DEVICE_TYPE
            | od301::ERROR_REGISTER
            | od301::DEVICE_NAME
            | od402::STATUSWORD
            | od402::POSITION_ACTUAL
            | od402::VELOCITY_ACTUAL
            | od402::MODES_DISPLAY
            | od402::ERROR_CODE => Err(abort::READ_ONLY),
            _ => {
                if self.read_object(index, sub).is_ok() {
                    Err(abort::READ_ONLY)
                } else {
                    Err(abort::NO_OBJECT)
                }
            }
        }
    }

    fn sdo(&mut self, req: SdoRequest, out: &mut Vec<CanFrame>) {
        self.stats.sdo_requests += 1;
        let response = match req {
            SdoRequest::DownloadExpedited {
                index,
                sub,
                data,
                len,
            } => {
                self.sdo = SdoSrv::Idle;
                match self.write_object(index, sub, &data[..usize::from(len)]) {
                    Ok(()) => SdoResponse::DownloadAck { index, sub },
                    Err(code) => SdoResponse::Abort { index, sub, code },
                }
            }
            SdoRequest::DownloadInitiate { index, sub, size } => {
                if size > 64 {
                    SdoResponse::Abort {
                        index,
                        sub,
                        code: abort::LENGTH_MISMATCH,
                    }
                } else {
                    self.sdo = SdoSrv::Download {
                        index,
                        sub,
                        size: size as usize,
                        data: Vec::new(),
                        toggle: false,
                    };
                    SdoResponse::DownloadAck { index, sub }
                }
            }
            SdoRequest::DownloadSegment {
                toggle,
                data,
                len,
                last,
            } => self.sdo_download_segment(toggle, &data[..usize::from(len)], last),
            SdoRequest::UploadInitiate { index, sub } => self.sdo_upload_initiate(index, sub),
            SdoRequest::UploadSegment { toggle } => self.sdo_upload_segment(toggle),
            SdoRequest::Abort { .. } => {
                self.sdo = SdoSrv::Idle;
                return;
            }
        };
        if matches!(response, SdoResponse::Abort { .. }) {
            self.stats.sdo_aborts += 1;
        }
        out.push(response.to_frame(self.node));
    }

    /// One segment of a segmented download; the object is written when the
    /// last one has come and the length matches.
    fn sdo_download_segment(&mut self, toggle: bool, data: &[u8], last: bool) -> SdoResponse {
        let SdoSrv::Download {
            index,
            sub,
            size,
            data: buf,
            toggle: t,
        } = &mut self.sdo
        else {
            return SdoResponse::Abort {
                index: 0,
                sub: 0,
                code: abort::BAD_COMMAND,
            };
        };
        let (index, sub, size) = (*index, *sub, *size);
        if toggle != *t {
            self.sdo = SdoSrv::Idle;
            return SdoResponse::Abort {
                index,
                sub,
                code: abort::TOGGLE,
            };
        }
        buf.extend_from_slice(data);
        *t = !*t;
        if last {
            let full = std::mem::take(buf);
            self.sdo = SdoSrv::Idle;
            if full.len() != size {
                return SdoResponse::Abort {
                    index,
                    sub,
                    code: abort::LENGTH_MISMATCH,
                };
            }
            if let Err(code) = self.write_object(index, sub, &full) {
                return SdoResponse::Abort { index, sub, code };
            }
        }
        SdoResponse::DownloadSegmentAck { toggle }
    }

    /// An upload: expedited when the object fits in 4 bytes, else the start
    /// of a segmented one.
    fn sdo_upload_initiate(&mut self, index: u16, sub: u8) -> SdoResponse {
        match self.read_object(index, sub) {
            Ok(v) if v.len() <= 4 => {
                let mut d = [0u8; 4];
                d[..v.len()].copy_from_slice(&v);
                self.sdo = SdoSrv::Idle;
                SdoResponse::UploadExpedited {
                    index,
                    sub,
                    data: d,
                    len: v.len().max(1) as u8,
                }
            }
            Ok(v) => {
                let size = v.len() as u32;
                self.sdo = SdoSrv::Upload {
                    data: v,
                    offset: 0,
                    toggle: false,
                };
                SdoResponse::UploadInitiate { index, sub, size }
            }
            Err(code) => SdoResponse::Abort { index, sub, code },
        }
    }

    /// The next (up to 7-byte) segment of the upload in progress.
    fn sdo_upload_segment(&mut self, toggle: bool) -> SdoResponse {
        let SdoSrv::Upload {
            data,
            offset,
            toggle: t,
        } = &mut self.sdo
        else {
            return SdoResponse::Abort {
                index: 0,
                sub: 0,
                code: abort::BAD_COMMAND,
            };
        };
        if toggle != *t {
            self.sdo = SdoSrv::Idle;
            return SdoResponse::Abort {
                index: 0,
                sub: 0,
                code: abort::TOGGLE,
            };
        }
        let n = (data.len() - *offset).min(7);
        let mut seg = [0u8; 7];
        seg[..n].copy_from_slice(&data[*offset..*offset + n]);
        *offset += n;
        *t = !*t;
        let last = *offset >= data.len();
        if last {
            self.sdo = SdoSrv::Idle;
        }
        SdoResponse::UploadSegment {
            toggle,
            data: seg,
            len: n as u8,
            last,
        }
    }

    fn pack(&self, p: &Pdo) -> Option<CanFrame> {
        let mut b = [0u8; 8];
        let mut len = 0usize;
        for e in &p.map[..usize::from(p.count)] {
            let index = (e >> 16) as u16;
            let sub = ((e >> 8) & 0xFF) as u8;
            let bytes = (e & 0xFF) as usize / 8;
            let v = self.read_object(index, sub).ok()?;
            if len + bytes > 8 || v.len() < bytes {
                return None;
            }
            b[len..len + bytes].copy_from_slice(&v[..bytes]);
            len += bytes;
        }
        CanFrame::try_new(p.cob & 0x7FF, &b[..len]).ok()
    }

    fn apply_rpdo(&mut self, data: &[u8], out: &mut Vec<CanFrame>) {
        let expected: usize = self.rpdo.map[..usize::from(self.rpdo.count)]
            .iter()
            .map(|e| (e & 0xFF) as usize / 8)
            .sum();
        if data.len() != expected || expected == 0 {
            self.stats.rpdo_length_errors += 1;
            if self.stats.rpdo_length_errors == 1 {
                out.push(
                    Emcy {
                        error_code: 0x8210,
                        error_register: 0x11,
                        vendor: [0; 5],
                    }
                    .to_frame(self.node),
                );
            }
            return;
        }
        let mut off = 0;
        let map: Vec<u32> = self.rpdo.map[..usize::from(self.rpdo.count)].to_vec();
        for e in map {
            let index = (e >> 16) as u16;
            let n = (e & 0xFF) as usize / 8;
            let _ = self.write_object(index, 0, &data[off..off + n]);
            off += n;
        }
        self.stats.rpdos += 1;
        self.step_state_machine();
    }

    fn step_state_machine(&mut self) {
        use DriveState::*;
        let cmd = decode_controlword(self.controlword);
        let next = match (self.state, cmd) {
            (Fault, DriveCommand::FaultReset) => {
                self.fault_code = 0;
                SwitchOnDisabled
            }
            (Fault | FaultReactionActive, _) => self.state,
            (_, DriveCommand::FaultReset) => self.state,
            (NotReadyToSwitchOn, _) => SwitchOnDisabled,
            (SwitchOnDisabled, DriveCommand::Shutdown) => ReadyToSwitchOn,
            (SwitchOnDisabled, _) => SwitchOnDisabled,
            (ReadyToSwitchOn, DriveCommand::SwitchOn | DriveCommand::EnableOperation) => SwitchedOn,
            (ReadyToSwitchOn, DriveCommand::DisableVoltage | DriveCommand::QuickStop) => {
                SwitchOnDisabled
            }
            (ReadyToSwitchOn, _) => ReadyToSwitchOn,
            (SwitchedOn, DriveCommand::EnableOperation)
                if self.mode == od402::MODE_CSV || self.mode == od402::MODE_PROFILE_VELOCITY =>
            {
                OperationEnabled
            }
            (SwitchedOn, DriveCommand::Shutdown) => ReadyToSwitchOn,
            (SwitchedOn, DriveCommand::DisableVoltage | DriveCommand::QuickStop) => {
                SwitchOnDisabled
            }
            (SwitchedOn, _) => SwitchedOn,
            (OperationEnabled, DriveCommand::SwitchOn) => SwitchedOn,
            (OperationEnabled, DriveCommand::Shutdown) => ReadyToSwitchOn,
            (OperationEnabled, DriveCommand::DisableVoltage) => SwitchOnDisabled,
            (OperationEnabled, DriveCommand::QuickStop) => QuickStopActive,
            (OperationEnabled, _) => OperationEnabled,
            (QuickStopActive, DriveCommand::DisableVoltage) => SwitchOnDisabled,
            (QuickStopActive, _) => QuickStopActive,
        };
        self.set_state(next);
    }

    /// Handles one frame from the bus.
    pub fn on_frame(&mut self, f: &CanFrame, now: u64, out: &mut Vec<CanFrame>) {
        if self.silent || f.extended || f.rtr {
            return;
        }
        match classify(f.id) {
            CobKind::Nmt => {
                let Some((cmd, target)) = parse_nmt(f) else {
                    return;
                };
                if target != 0 && target != self.node {
                    return;
                }
                match cmd {
                    NmtCommand::Start => self.set_nmt(NmtState::Operational),
                    NmtCommand::Stop => self.set_nmt(NmtState::Stopped),
                    NmtCommand::EnterPreOperational => self.set_nmt(NmtState::PreOperational),
                    NmtCommand::ResetNode | NmtCommand::ResetCommunication => {
                        self.boot(out);
                        self.last_hb_ns = now;
                    }
                }
            }
            CobKind::Sync => self.on_sync(now, out),
            CobKind::SdoRx(n) if n == self.node => {
                if self.nmt == Some(NmtState::Stopped) {
                    return;
                }
                if let Some(req) = SdoRequest::parse(f) {
                    self.sdo(req, out);
                } else {
                    out.push(
                        SdoResponse::Abort {
                            index: 0,
                            sub: 0,
                            code: abort::BAD_COMMAND,
                        }
                        .to_frame(self.node),
                    );
                }
            }
            _ if self.kind == NodeKind::Drive
                && f.id == (self.rpdo.cob & 0x7FF)
                && self.rpdo.cob & od301::PDO_INVALID == 0 =>
            {
                if self.nmt != Some(NmtState::Operational) {
                    return;
                }
                self.last_rpdo_ns = Some(now);
                if self.rpdo.trans <= 240 {
                    self.pending_rpdo = Some(f.bytes);
                    self.pending_len = f.len;
                } else {
                    let d = f.bytes;
                    self.apply_rpdo(&d[..usize::from(f.len)], out);
                }
            }
            _ => {}
        }
    }

    fn on_sync(&mut self, _now: u64, out: &mut Vec<CanFrame>) {
        if self.nmt != Some(NmtState::Operational) || self.silent {
            return;
        }
        if let Some(d) = self.pending_rpdo.take() {
            let len = usize::from(self.pending_len);
            self.apply_rpdo(&d[..len], out);
        }
        self.sync_count = self.sync_count.wrapping_add(1);
        for i in 0..2 {
            let p = self.tpdo[i].clone();
            if p.cob & od301::PDO_INVALID != 0 || p.count == 0 || p.trans == 0 || p.trans > 240 {
                continue;
            }
            if self.sync_count.is_multiple_of(u32::from(p.trans))
                && let Some(f) = self.pack(&p)
            {
                out.push(f);
                self.stats.tpdos += 1;
            }
        }
    }

    /// Heartbeat production.
    pub fn heartbeat_due(&mut self, now: u64, out: &mut Vec<CanFrame>) {
        if self.silent || self.heartbeat_ms == 0 {
            return;
        }
        let Some(state) = self.nmt else { return };
        let period = u64::from(self.heartbeat_ms) * 1_000_000;
        if now.saturating_sub(self.last_hb_ns) >= period {
            self.last_hb_ns = now;
            out.push(mobiscan_shared::canopen::heartbeat(self.node, state));
            self.stats.heartbeats += 1;
        }
    }

    /// Advances the motor by `dt` seconds at time `now`.
    pub fn physics(&mut self, now: u64, dt: f64) {
        if self.kind != NodeKind::Drive {
            return;
        }
        if self.state == DriveState::OperationEnabled
            && self
                .last_rpdo_ns
                .is_some_and(|t| now.saturating_sub(t) > self.params.rpdo_watchdog_ns)
        {
            self.stats.watchdog_trips += 1;
            self.set_state(DriveState::QuickStopActive);
        }
        let v = self.velocity;
        let nv = match self.state {
            DriveState::OperationEnabled => {
                let target = f64::from(self.target_velocity);
                let (tau, amax) = if self.mode == od402::MODE_PROFILE_VELOCITY {
                    (0.0, f64::from(self.profile_accel).max(1.0))
                } else {
                    (self.params.tau, self.params.accel_limit)
                };
                let desired = if tau > 0.0 {
                    v + (target - v) * (dt / tau).min(1.0)
                } else {
                    target
                };
                v + (desired - v).clamp(-amax * dt, amax * dt)
            }
            DriveState::QuickStopActive => {
                let d = self.params.quick_stop_decel * dt;
                let nv = if v.abs() <= d {
                    0.0
                } else {
                    v - d * v.signum()
                };
                if nv == 0.0 {
                    self.set_state(DriveState::SwitchOnDisabled);
                }
                nv
            }
            // Power stage off: the holding brake stops the wheel quickly.
            _ => {
                let d = self.params.quick_stop_decel * 2.0 * dt;
                if v.abs() <= d {
                    0.0
                } else {
                    v - d * v.signum()
                }
            }
        };
        self.position += 0.5 * (v + nv) * dt;
        if self.position.abs() > 2.0e9 {
            self.position -= 4_294_967_296.0 * self.position.signum();
        }
        self.velocity = nv;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sdo(d: &mut SdoTestNode, req: SdoRequest) -> SdoResponse {
        let mut out = Vec::new();
        d.0.on_frame(&req.to_frame(d.0.node), 0, &mut out);
        SdoResponse::parse(out.last().unwrap()).unwrap()
    }

    struct SdoTestNode(SimDrive);

    #[test]
    fn object_dictionary_rules() {
        let mut d = SdoTestNode(SimDrive::new(3, DriveParams::default()));
        d.0.boot(&mut Vec::new());
        // Mapping while the PDO is valid is refused.
        let r = sdo(
            &mut d,
            SdoRequest::DownloadExpedited {
                index: 0x1600,
                sub: 1,
                data: 0x6040_0010u32.to_le_bytes(),
                len: 4,
            },
        );
        assert!(matches!(
            r,
            SdoResponse::Abort {
                code: abort::DEVICE_STATE,
                ..
            }
        ));
        // Unknown object, read-only object, bad mode.
        assert!(matches!(
            sdo(
                &mut d,
                SdoRequest::UploadInitiate {
                    index: 0x2345,
                    sub: 0
                }
            ),
            SdoResponse::Abort {
                code: abort::NO_OBJECT,
                ..
            }
        ));
        assert!(matches!(
            sdo(
                &mut d,
                SdoRequest::DownloadExpedited {
                    index: 0x6041,
                    sub: 0,
                    data: [0; 4],
                    len: 2
                }
            ),
            SdoResponse::Abort {
                code: abort::READ_ONLY,
                ..
            }
        ));
        assert!(matches!(
            sdo(
                &mut d,
                SdoRequest::DownloadExpedited {
                    index: 0x6060,
                    sub: 0,
                    data: [1, 0, 0, 0],
                    len: 1
                }
            ),
            SdoResponse::Abort {
                code: abort::BAD_VALUE,
                ..
            }
        ));
        // Device name is long: segmented.
        assert!(matches!(
            sdo(
                &mut d,
                SdoRequest::UploadInitiate {
                    index: 0x1008,
                    sub: 0
                }
            ),
            SdoResponse::UploadInitiate { size: 20, .. }
        ));
        let r = sdo(&mut d, SdoRequest::UploadSegment { toggle: false });
        assert!(matches!(
            r,
            SdoResponse::UploadSegment {
                len: 7,
                last: false,
                ..
            }
        ));
        // Segmented download of the user tag.
        assert!(matches!(
            sdo(
                &mut d,
                SdoRequest::DownloadInitiate {
                    index: 0x2001,
                    sub: 0,
                    size: 3
                }
            ),
            SdoResponse::DownloadAck { .. }
        ));
        let r = sdo(
            &mut d,
            SdoRequest::DownloadSegment {
                toggle: false,
                data: [1, 2, 3, 0, 0, 0, 0],
                len: 3,
                last: true,
            },
        );
        assert_eq!(r, SdoResponse::DownloadSegmentAck { toggle: false });
        assert_eq!(d.0.user_tag, vec![1, 2, 3]);
    }
}
