//! Lockstep protocol between rt-control and the simulator, for
//! deterministic tests: the controller's clock only advances when the
//! simulator has advanced its world to the same time.
//!
//! Each message is one 32-byte Unix datagram: `kind u8`, 7 zero bytes, then
//! three little-endian `u64` fields. After its write phase the controller
//! sends [`LockstepMsg::Tick`] (`cycle`, the time to advance to, the total
//! bytes it has written to the arm link so far); the simulator first reads
//! that many arm bytes (ptys deliver asynchronously), processes every CAN
//! frame and arm frame received, advances its physics to `now_ns`, sends its
//! outputs and answers [`LockstepMsg::TickDone`] with the total arm bytes it
//! has written, which the controller waits for before its next read phase.
//!
//! ```
//! use mobiscan_shared::lockstep::LockstepMsg;
//! let m = LockstepMsg::Tick { cycle: 3, now_ns: 6_000_000, host_arm_tx: 190 };
//! assert_eq!(LockstepMsg::decode(&m.encode()), Some(m));
//! ```

/// Datagram size.
pub const LEN: usize = 32;

/// A lockstep message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LockstepMsg {
    /// Controller → sim: advance to `now_ns`.
    Tick {
        /// Controller cycle index.
        cycle: u64,
        /// Time to advance to, ns.
        now_ns: u64,
        /// Total bytes the controller has written to the arm link.
        host_arm_tx: u64,
    },
    /// Sim → controller: the world is at the tick's time.
    TickDone {
        /// Echo of the tick's cycle.
        cycle: u64,
        /// Total bytes the simulator has written to the arm link.
        sim_arm_tx: u64,
        /// Total LiDAR datagrams sent.
        lidar_sent: u64,
    },
    /// Controller → sim: the run is over.
    Quit,
}

impl LockstepMsg {
    /// Encodes the datagram.
    pub fn encode(&self) -> [u8; LEN] {
        let mut b = [0u8; LEN];
        let (kind, x, y, z) = match *self {
            Self::Tick {
                cycle,
                now_ns,
                host_arm_tx,
            } => (1u8, cycle, now_ns, host_arm_tx),
            Self::TickDone {
                cycle,
                sim_arm_tx,
                lidar_sent,
            } => (2, cycle, sim_arm_tx, lidar_sent),
            Self::Quit => (3, 0, 0, 0),
        };
        b[0] = kind;
        b[8..16].copy_from_slice(&x.to_le_bytes());
        b[16..24].copy_from_slice(&y.to_le_bytes());
        b[24..32].copy_from_slice(&z.to_le_bytes());
        b
    }

    /// Decodes a datagram; `None` when malformed.
    pub fn decode(b: &[u8]) -> Option<Self> {
        if b.len() != LEN || b[1..8].iter().any(|&v| v != 0) {
            return None;
        }
        let u = |o: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[o..o + 8]);
            u64::from_le_bytes(a)
        };
        match b[0] {
            1 => Some(Self::Tick {
                cycle: u(8),
                now_ns: u(16),
                host_arm_tx: u(24),
            }),
            2 => Some(Self::TickDone {
                cycle: u(8),
                sim_arm_tx: u(16),
                lidar_sent: u(24),
            }),
            3 => Some(Self::Quit),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_and_rejects() {
        let b = LockstepMsg::TickDone {
            cycle: 1,
            sim_arm_tx: 2,
            lidar_sent: 3,
        }
        .encode();
        assert_eq!(b[0], 2);
        assert_eq!(b[8], 1);
        assert_eq!(b[16], 2);
        assert_eq!(b[24], 3);
        assert_eq!(LockstepMsg::decode(&b[..31]), None);
        let mut bad = b;
        bad[3] = 1;
        assert_eq!(LockstepMsg::decode(&bad), None);
        let mut bad = b;
        bad[0] = 9;
        assert_eq!(LockstepMsg::decode(&bad), None);
        assert_eq!(
            LockstepMsg::decode(&LockstepMsg::Quit.encode()),
            Some(LockstepMsg::Quit)
        );
    }
}
