//! Lockstep protocol between rt-control and the simulator: the controller's
//! clock only advances when the simulator has advanced its world — drives,
//! arm, LiDAR *and* the tracker and scanner streams — to the same time, so
//! a simulated mission gives the same result on any machine, however
//! loaded (faster than real time where the CPU allows, slower where not).
//!
//! Each message is one 48-byte Unix datagram: `kind u8`, 7 zero bytes, then
//! five little-endian `u64` fields (unused ones zero).
//!
//! 1. At start-up the controller sends [`LockstepMsg::Hello`]; the
//!    simulator answers [`LockstepMsg::Now`] with its current time, which
//!    the controller's clock starts from. (One simulator serves several
//!    controller runs in a row, e.g. the demo's survey and its mission, and
//!    its world never runs backwards.)
//! 2. After its write phase the controller sends [`LockstepMsg::Tick`]
//!    (`cycle`, the time to advance to, the total bytes it has written to
//!    the arm link so far); the simulator first reads that many arm bytes
//!    (ptys deliver asynchronously), processes every CAN frame and arm
//!    frame received, advances its physics and sensors to `now_ns`, sends
//!    every datagram due by then and answers [`LockstepMsg::TickDone`] with
//!    its running totals: arm bytes, LiDAR, tracker and scanner datagrams.
//!    The controller waits until it has taken in that much of each stream
//!    before its next read phase, and its receivers stamp everything that
//!    arrived in the tick with the tick's time.
//!
//! ```
//! use mobiscan_shared::lockstep::{LockstepMsg, LEN};
//! let m = LockstepMsg::Tick { cycle: 3, now_ns: 6_000_000, host_arm_tx: 190 };
//! assert_eq!(LockstepMsg::decode(&m.encode()), Some(m));
//! let d = LockstepMsg::TickDone { cycle: 3, sim_arm_tx: 12, lidar_sent: 1, tracker_sent: 7, scanner_sent: 2 };
//! let b = d.encode();
//! assert_eq!(b.len(), LEN);
//! assert_eq!(LockstepMsg::decode(&b), Some(d));
//! assert_eq!(LockstepMsg::decode(&b[..32]), None);
//! ```

/// Datagram size.
pub const LEN: usize = 48;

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
    /// Sim → controller: the world is at the tick's time; running totals of
    /// what it has sent.
    TickDone {
        /// Echo of the tick's cycle.
        cycle: u64,
        /// Total bytes the simulator has written to the arm link.
        sim_arm_tx: u64,
        /// Total LiDAR datagrams sent.
        lidar_sent: u64,
        /// Total tracker datagrams sent (duplicates and truncated ones too).
        tracker_sent: u64,
        /// Total scanner profile datagrams sent (duplicates and truncated ones too).
        scanner_sent: u64,
    },
    /// Controller → sim: the run is over.
    Quit,
    /// Controller → sim: a controller starts; what time is it?
    Hello,
    /// Sim → controller: the simulator's time, and its running totals of
    /// sensor datagrams sent (the controller counts from these).
    Now {
        /// Simulated time, ns.
        now_ns: u64,
        /// Total LiDAR datagrams sent.
        lidar_sent: u64,
        /// Total tracker datagrams sent.
        tracker_sent: u64,
        /// Total scanner datagrams sent.
        scanner_sent: u64,
    },
}

impl LockstepMsg {
    /// Encodes the datagram.
    pub fn encode(&self) -> [u8; LEN] {
        let (kind, fields) = match *self {
            Self::Tick {
                cycle,
                now_ns,
                host_arm_tx,
            } => (1u8, [cycle, now_ns, host_arm_tx, 0, 0]),
            Self::TickDone {
                cycle,
                sim_arm_tx,
                lidar_sent,
                tracker_sent,
                scanner_sent,
            } => (
                2,
                [cycle, sim_arm_tx, lidar_sent, tracker_sent, scanner_sent],
            ),
            Self::Quit => (3, [0; 5]),
            Self::Hello => (4, [0; 5]),
            Self::Now {
                now_ns,
                lidar_sent,
                tracker_sent,
                scanner_sent,
            } => (5, [now_ns, lidar_sent, tracker_sent, scanner_sent, 0]),
        };
        let mut b = [0u8; LEN];
        b[0] = kind;
        for (k, v) in fields.iter().enumerate() {
            b[8 + 8 * k..16 + 8 * k].copy_from_slice(&v.to_le_bytes());
        }
        b
    }

    /// Decodes a datagram; `None` when malformed.
    pub fn decode(b: &[u8]) -> Option<Self> {
        if b.len() != LEN || b[1..8].iter().any(|&v| v != 0) {
            return None;
        }
        let u = |k: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[8 + 8 * k..16 + 8 * k]);
            u64::from_le_bytes(a)
        };
        match b[0] {
            1 => Some(Self::Tick {
                cycle: u(0),
                now_ns: u(1),
                host_arm_tx: u(2),
            }),
            2 => Some(Self::TickDone {
                cycle: u(0),
                sim_arm_tx: u(1),
                lidar_sent: u(2),
                tracker_sent: u(3),
                scanner_sent: u(4),
            }),
            3 => Some(Self::Quit),
            4 => Some(Self::Hello),
            5 => Some(Self::Now {
                now_ns: u(0),
                lidar_sent: u(1),
                tracker_sent: u(2),
                scanner_sent: u(3),
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Byte positions as documented: kind, 7 zeros, little-endian fields.
    #[test]
    fn layout_and_rejects() {
        let b = LockstepMsg::TickDone {
            cycle: 1,
            sim_arm_tx: 2,
            lidar_sent: 3,
            tracker_sent: 0x0102,
            scanner_sent: 5,
        }
        .encode();
        assert_eq!(b[0], 2);
        assert_eq!(b[8], 1);
        assert_eq!(b[16], 2);
        assert_eq!(b[24], 3);
        assert_eq!(&b[32..34], &[0x02, 0x01]);
        assert_eq!(b[40], 5);
        assert_eq!(LockstepMsg::decode(&b[..47]), None);
        let mut bad = b;
        bad[3] = 1;
        assert_eq!(LockstepMsg::decode(&bad), None);
        let mut bad = b;
        bad[0] = 9;
        assert_eq!(LockstepMsg::decode(&bad), None);
        for m in [
            LockstepMsg::Quit,
            LockstepMsg::Hello,
            LockstepMsg::Now {
                now_ns: 9,
                lidar_sent: 8,
                tracker_sent: 7,
                scanner_sent: 6,
            },
        ] {
            assert_eq!(LockstepMsg::decode(&m.encode()), Some(m));
        }
    }
}
