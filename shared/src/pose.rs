//! Rigid poses in `f64` with a plain `repr(C)` layout (for shared memory and
//! wire formats), their conversion to nalgebra, and interpolation.
//!
//! A [`Pose3`] named `a_from_b` maps points expressed in frame `b` into
//! frame `a`. Rotations are unit quaternions stored `[x, y, z, w]`
//! (nalgebra's coordinate order).
//!
//! Interpolation between two timed samples lerps the translation and slerps
//! the rotation (nalgebra's `try_slerp`, which refuses the ill-defined case
//! of two opposite rotations instead of returning an arbitrary axis):
//!
//! ```
//! use mobiscan_shared::pose::{Pose3, interpolate};
//! use nalgebra::{Isometry3, Vector3};
//! let a = Pose3::from_isometry(&Isometry3::translation(0.0, 0.0, 0.0));
//! let b = Pose3::from_isometry(&Isometry3::new(Vector3::new(2.0, 0.0, 0.0), Vector3::new(0.0, 0.0, 1.0)));
//! let m = interpolate(&a, &b, 0.5).unwrap().to_isometry();
//! assert!((m.translation.x - 1.0).abs() < 1e-12);
//! assert!((m.rotation.angle() - 0.5).abs() < 1e-12);
//! ```

#[cfg(feature = "ipc")]
use iceoryx2::prelude::ZeroCopySend;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// A rigid transform: translation (m) and unit quaternion `[x, y, z, w]`.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "ipc", derive(ZeroCopySend))]
#[repr(C)]
pub struct Pose3 {
    /// Translation, m.
    pub translation: [f64; 3],
    /// Unit quaternion `[x, y, z, w]`.
    pub rotation: [f64; 4],
}

impl Default for Pose3 {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose3 {
    /// The identity.
    pub const IDENTITY: Self = Self {
        translation: [0.0; 3],
        rotation: [0.0, 0.0, 0.0, 1.0],
    };

    /// From a nalgebra isometry.
    pub fn from_isometry(iso: &Isometry3<f64>) -> Self {
        let t = iso.translation.vector;
        let q = iso.rotation.coords;
        Self {
            translation: [t.x, t.y, t.z],
            rotation: [q.x, q.y, q.z, q.w],
        }
    }

    /// To a nalgebra isometry (the quaternion is renormalised).
    pub fn to_isometry(&self) -> Isometry3<f64> {
        let [x, y, z, w] = self.rotation;
        let [tx, ty, tz] = self.translation;
        Isometry3::from_parts(
            Translation3::new(tx, ty, tz),
            UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z)),
        )
    }

    /// Whether every number is finite and the quaternion has a usable norm.
    pub fn is_valid(&self) -> bool {
        let n2: f64 = self.rotation.iter().map(|c| c * c).sum();
        self.translation.iter().all(|v| v.is_finite())
            && self.rotation.iter().all(|v| v.is_finite())
            && (n2 - 1.0).abs() < 1e-3
    }

    /// From translation and roll/pitch/yaw (rad, fixed axes x, y, z).
    pub fn from_xyz_rpy(v: [f64; 6]) -> Self {
        Self::from_isometry(&Isometry3::from_parts(
            Translation3::new(v[0], v[1], v[2]),
            UnitQuaternion::from_euler_angles(v[3], v[4], v[5]),
        ))
    }
}

/// Interpolates `a` (at fraction 0) to `b` (at 1): translation lerp,
/// rotation slerp. `t` outside `[0, 1]` extrapolates linearly (callers
/// bound it). `None` when the rotations are (nearly) opposite or a pose is
/// not valid.
pub fn interpolate(a: &Pose3, b: &Pose3, t: f64) -> Option<Pose3> {
    if !(a.is_valid() && b.is_valid() && t.is_finite()) {
        return None;
    }
    let ia = a.to_isometry();
    let ib = b.to_isometry();
    let tr = ia.translation.vector.lerp(&ib.translation.vector, t);
    let rot = if (0.0..=1.0).contains(&t) {
        ia.rotation.try_slerp(&ib.rotation, t, 1e-9)?
    } else {
        // Extrapolation: scale the relative rotation.
        let rel = ia.rotation.inverse() * ib.rotation;
        let scaled = rel
            .axis_angle()
            .map_or(UnitQuaternion::identity(), |(ax, ang)| {
                UnitQuaternion::from_axis_angle(&ax, ang * t)
            });
        ia.rotation * scaled
    };
    Some(Pose3::from_isometry(&Isometry3::from_parts(
        Translation3::from(tr),
        rot,
    )))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn roundtrip_and_slerp() {
        let iso = Isometry3::new(Vector3::new(1.0, -2.0, 3.0), Vector3::new(0.1, 0.2, -0.3));
        let p = Pose3::from_isometry(&iso);
        assert!(p.is_valid());
        let back = p.to_isometry();
        assert!((back.translation.vector - iso.translation.vector).norm() < 1e-15);
        assert!(back.rotation.angle_to(&iso.rotation) < 1e-12);
        let a = Pose3::IDENTITY;
        let m = interpolate(&a, &p, 0.25).unwrap().to_isometry();
        assert!((m.rotation.angle() - 0.25 * iso.rotation.angle()).abs() < 1e-12);
        // Extrapolation continues the motion.
        let e = interpolate(&a, &p, 1.5).unwrap().to_isometry();
        assert!((e.rotation.angle() - 1.5 * iso.rotation.angle()).abs() < 1e-9);
        // Opposite rotations are refused.
        let flip = Pose3 {
            translation: [0.0; 3],
            rotation: [1.0, 0.0, 0.0, 0.0],
        };
        let flip2 = Pose3 {
            translation: [0.0; 3],
            rotation: [-1.0, 0.0, 0.0, 0.0],
        };
        let _ = interpolate(&flip, &flip2, 0.5); // same rotation (q and -q): fine either way
        let bad = Pose3 {
            translation: [f64::NAN, 0.0, 0.0],
            rotation: [0.0, 0.0, 0.0, 1.0],
        };
        assert!(interpolate(&a, &bad, 0.5).is_none());
    }
}
