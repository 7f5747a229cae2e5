//! CiA 402 drive handling on the master side: decodes the mapped TPDOs
//! (statusword + position actual, velocity actual), walks the state machine
//! (fault reset → shutdown → switch on → enable operation) towards the
//! requested state, and builds the RPDO (controlword + target velocity).
//!
//! ```
//! use mobiscan_rt_control::drive::{Drive402, DriveRequest};
//! use mobiscan_shared::canopen::controlword;
//! let mut d = Drive402::new(1, false);
//! d.on_tpdo1(&[0x40, 0x02, 0, 0, 0, 0], 0).unwrap(); // switch on disabled
//! assert_eq!(d.controlword(DriveRequest::Enable), controlword::SHUTDOWN);
//! d.on_tpdo1(&[0x31, 0x02, 0, 0, 0, 0], 1).unwrap(); // ready to switch on
//! assert_eq!(d.controlword(DriveRequest::Enable), controlword::SWITCH_ON);
//! ```

use mobiscan_shared::canopen::{CanFrame, DriveState, cob, controlword};

/// The state the master wants a drive in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveRequest {
    /// Power stage off (Ready to switch on); a fault stays as it is.
    Off,
    /// Operation enabled (resetting a fault first).
    Enable,
    /// Quick stop (the drive's own stop ramp).
    QuickStop,
}

/// A TPDO payload with the wrong length.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("TPDO payload of {0} bytes does not match the mapping")]
pub struct PdoLengthError(pub usize);

/// One CiA 402 drive as seen by the master.
#[derive(Debug, Clone, Copy)]
pub struct Drive402 {
    node: u8,
    invert: bool,
    statusword: Option<u16>,
    position: i32,
    velocity: i32,
    pos_fresh: bool,
    last_tpdo_ns: Option<u64>,
    last_cw: u16,
}

impl Drive402 {
    /// A drive on `node`; `invert` flips the velocity sign (mirrored mount).
    pub fn new(node: u8, invert: bool) -> Self {
        Self {
            node,
            invert,
            statusword: None,
            position: 0,
            velocity: 0,
            pos_fresh: false,
            last_tpdo_ns: None,
            last_cw: 0,
        }
    }

    /// Node id.
    pub fn node(&self) -> u8 {
        self.node
    }

    /// Decoded state (None before the first TPDO).
    pub fn state(&self) -> Option<DriveState> {
        self.statusword.map(DriveState::from_statusword)
    }

    /// Raw statusword.
    pub fn statusword(&self) -> Option<u16> {
        self.statusword
    }

    /// TPDO1: statusword (u16) + position actual (i32).
    ///
    /// # Errors
    /// [`PdoLengthError`]; nothing is updated.
    pub fn on_tpdo1(&mut self, data: &[u8], now: u64) -> Result<(), PdoLengthError> {
        if data.len() != 6 {
            return Err(PdoLengthError(data.len()));
        }
        self.statusword = Some(u16::from_le_bytes([data[0], data[1]]));
        self.position = i32::from_le_bytes([data[2], data[3], data[4], data[5]]);
        self.pos_fresh = true;
        self.last_tpdo_ns = Some(now);
        Ok(())
    }

    /// TPDO2: velocity actual (i32).
    ///
    /// # Errors
    /// [`PdoLengthError`].
    pub fn on_tpdo2(&mut self, data: &[u8]) -> Result<(), PdoLengthError> {
        if data.len() != 4 {
            return Err(PdoLengthError(data.len()));
        }
        self.velocity = i32::from_le_bytes([data[0], data[1], data[2], data[3]]);
        Ok(())
    }

    /// Position actual, in the wheel's forward sense (increments).
    pub fn position(&self) -> i32 {
        if self.invert {
            self.position.wrapping_neg()
        } else {
            self.position
        }
    }

    /// Velocity actual, wheel-forward sense (increments/s).
    pub fn velocity(&self) -> i32 {
        if self.invert {
            self.velocity.saturating_neg()
        } else {
            self.velocity
        }
    }

    /// Whether a new position arrived since the last [`Drive402::take_fresh`].
    pub fn take_fresh(&mut self) -> bool {
        core::mem::take(&mut self.pos_fresh)
    }

    /// Time of the last TPDO1.
    pub fn last_tpdo_ns(&self) -> Option<u64> {
        self.last_tpdo_ns
    }

    /// Whether the drive reports a fault.
    pub fn faulted(&self) -> bool {
        matches!(
            self.state(),
            Some(DriveState::Fault | DriveState::FaultReactionActive)
        )
    }

    /// Whether the drive is in Operation enabled.
    pub fn enabled(&self) -> bool {
        self.state() == Some(DriveState::OperationEnabled)
    }

    /// The controlword that moves the drive one step towards `req`.
    pub fn controlword(&mut self, req: DriveRequest) -> u16 {
        use DriveState::*;
        let cw = match (req, self.state()) {
            (_, None) => controlword::DISABLE_VOLTAGE,
            (DriveRequest::QuickStop, Some(OperationEnabled | QuickStopActive)) => {
                controlword::QUICK_STOP
            }
            (DriveRequest::QuickStop, Some(_)) => controlword::DISABLE_VOLTAGE,
            (DriveRequest::Off, Some(Fault | FaultReactionActive)) => controlword::DISABLE_VOLTAGE,
            (DriveRequest::Off, Some(_)) => controlword::SHUTDOWN,
            (DriveRequest::Enable, Some(Fault)) => {
                // Fault reset acts on the rising edge of bit 7.
                if self.last_cw & controlword::FAULT_RESET != 0 {
                    controlword::DISABLE_VOLTAGE
                } else {
                    controlword::FAULT_RESET
                }
            }
            (DriveRequest::Enable, Some(FaultReactionActive | NotReadyToSwitchOn)) => {
                controlword::DISABLE_VOLTAGE
            }
            (DriveRequest::Enable, Some(SwitchOnDisabled)) => controlword::SHUTDOWN,
            (DriveRequest::Enable, Some(ReadyToSwitchOn)) => controlword::SWITCH_ON,
            (DriveRequest::Enable, Some(SwitchedOn | OperationEnabled)) => {
                controlword::ENABLE_OPERATION
            }
            (DriveRequest::Enable, Some(QuickStopActive)) => controlword::DISABLE_VOLTAGE,
        };
        self.last_cw = cw;
        cw
    }

    /// RPDO1: controlword + target velocity (wheel-forward increments/s;
    /// inverted here for mirrored mounts).
    pub fn rpdo1(&self, cw: u16, target_velocity: i32) -> CanFrame {
        let v = if self.invert {
            target_velocity.saturating_neg()
        } else {
            target_velocity
        };
        let mut b = [0u8; 8];
        b[..2].copy_from_slice(&cw.to_le_bytes());
        b[2..6].copy_from_slice(&v.to_le_bytes());
        CanFrame::new(cob::RPDO[0] + u16::from(self.node), b, 6)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sw(d: &mut Drive402, s: u16) {
        d.on_tpdo1(&[s as u8, (s >> 8) as u8, 0, 0, 0, 0], 0)
            .unwrap();
    }

    #[test]
    fn enable_sequence_from_fault() {
        let mut d = Drive402::new(3, false);
        assert_eq!(d.controlword(DriveRequest::Enable), 0x0000);
        sw(&mut d, 0x0218);
        assert!(d.faulted());
        assert_eq!(d.controlword(DriveRequest::Enable), 0x0080);
        assert_eq!(d.controlword(DriveRequest::Enable), 0x0000); // edge
        assert_eq!(d.controlword(DriveRequest::Enable), 0x0080);
        sw(&mut d, 0x0250);
        assert_eq!(d.controlword(DriveRequest::Enable), 0x0006);
        sw(&mut d, 0x0231);
        assert_eq!(d.controlword(DriveRequest::Enable), 0x0007);
        sw(&mut d, 0x0233);
        assert_eq!(d.controlword(DriveRequest::Enable), 0x000F);
        sw(&mut d, 0x0237);
        assert!(d.enabled());
        assert_eq!(d.controlword(DriveRequest::QuickStop), 0x0002);
        assert_eq!(d.controlword(DriveRequest::Off), 0x0006);
    }

    #[test]
    fn pdo_lengths_are_checked_and_inversion_applies() {
        let mut d = Drive402::new(2, true);
        assert_eq!(d.on_tpdo1(&[0; 5], 0), Err(PdoLengthError(5)));
        assert_eq!(d.state(), None);
        d.on_tpdo1(&[0x37, 0x02, 10, 0, 0, 0], 0).unwrap();
        assert_eq!(d.position(), -10);
        d.on_tpdo2(&100i32.to_le_bytes()).unwrap();
        assert_eq!(d.velocity(), -100);
        let f = d.rpdo1(0x000F, 500);
        assert_eq!(f.id, 0x202);
        assert_eq!(f.data(), &[0x0F, 0x00, 0x0C, 0xFE, 0xFF, 0xFF]);
    }
}
