//! Hand-eye calibration data: the text format `calibrate-hand-eye` reads,
//! and a seeded simulator that writes it.
//!
//! One record a line, poses as `tx ty tz qx qy qz qw` (m, unit quaternion):
//!
//! ```text
//! # comment
//! pair <base_from_flange: 7 numbers> <tracker_from_marker: 7 numbers>
//! flange_from_scanner <7>          (optional: to report marker_from_scanner)
//! truth_flange_from_marker <7>     (optional: simulated truth, for the error)
//! truth_base_from_tracker <7>      (optional)
//! ```
//!
//! ```
//! use mobiscan_algorithms::calib::{CalibData, SimOptions, simulate};
//! let data = simulate(&SimOptions { stations: 4, ..SimOptions::default() }).unwrap();
//! let text = data.to_text();
//! let back = CalibData::parse(&text, "sim.txt").unwrap();
//! assert_eq!(back.pairs.len(), 4);
//! let err = CalibData::parse("pair 1 2 3\n", "bad.txt").unwrap_err();
//! assert_eq!(err.to_string(), "bad.txt:1: `pair` needs 14 numbers, got 3");
//! ```

use std::fmt::Write as _;

use mobiscan_shared::config::RobotConfig;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::Pair;

/// Calibration stations and, for simulated data, the truth.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CalibData {
    /// Stations.
    pub pairs: Vec<Pair>,
    /// The scanner mount on the flange (to report `marker_from_scanner`).
    pub flange_from_scanner: Option<Isometry3<f64>>,
    /// Simulated truth of `flange_from_marker`.
    pub truth_flange_from_marker: Option<Isometry3<f64>>,
    /// Simulated truth of `base_from_tracker`.
    pub truth_base_from_tracker: Option<Isometry3<f64>>,
}

/// A data file that does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseCalibError {
    /// Wrong number of values.
    #[error("{file}:{line}: `{key}` needs {expected} numbers, got {got}")]
    Count {
        /// File.
        file: String,
        /// 1-based line.
        line: usize,
        /// Record keyword.
        key: String,
        /// Numbers expected.
        expected: usize,
        /// Numbers found.
        got: usize,
    },
    /// A value is not a finite number.
    #[error("{file}:{line}: value {index} (`{text}`) is not a finite number")]
    Number {
        /// File.
        file: String,
        /// 1-based line.
        line: usize,
        /// 1-based value index.
        index: usize,
        /// The text.
        text: String,
    },
    /// A quaternion that is not (close to) unit length.
    #[error("{file}:{line}: quaternion norm {norm:.6} is not 1")]
    Quaternion {
        /// File.
        file: String,
        /// 1-based line.
        line: usize,
        /// Its norm.
        norm: f64,
    },
    /// An unknown record keyword.
    #[error("{file}:{line}: unknown record `{key}`")]
    Unknown {
        /// File.
        file: String,
        /// 1-based line.
        line: usize,
        /// The keyword.
        key: String,
    },
}

fn iso_from(v: &[f64], file: &str, line: usize) -> Result<Isometry3<f64>, ParseCalibError> {
    let q = Quaternion::new(v[6], v[3], v[4], v[5]);
    let norm = q.norm();
    if (norm - 1.0).abs() > 1e-6 {
        return Err(ParseCalibError::Quaternion {
            file: file.into(),
            line,
            norm,
        });
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_quaternion(q),
    ))
}

fn write_iso(out: &mut String, iso: &Isometry3<f64>) {
    let t = iso.translation.vector;
    let q = iso.rotation.coords;
    // 17 significant digits: the text round-trips the f64 exactly.
    for v in [t.x, t.y, t.z, q.x, q.y, q.z, q.w] {
        let _ = write!(out, " {v:.17e}");
    }
}

impl CalibData {
    /// Parses the text format; `file` names it in errors.
    ///
    /// # Errors
    /// [`ParseCalibError`] naming the file and line.
    pub fn parse(text: &str, file: &str) -> Result<Self, ParseCalibError> {
        let mut data = Self::default();
        for (i, raw) in text.lines().enumerate() {
            let line = i + 1;
            let body = raw.split('#').next().unwrap_or("").trim();
            let mut words = body.split_whitespace();
            let Some(key) = words.next() else { continue };
            let expected = match key {
                "pair" => 14,
                "flange_from_scanner" | "truth_flange_from_marker" | "truth_base_from_tracker" => 7,
                _ => {
                    return Err(ParseCalibError::Unknown {
                        file: file.into(),
                        line,
                        key: key.chars().take(40).collect(),
                    });
                }
            };
            let mut values = Vec::with_capacity(expected);
            for (index, w) in words.enumerate() {
                match w.parse::<f64>() {
                    Ok(v) if v.is_finite() => values.push(v),
                    _ => {
                        return Err(ParseCalibError::Number {
                            file: file.into(),
                            line,
                            index: index + 1,
                            text: w.chars().take(40).collect(),
                        });
                    }
                }
            }
            if values.len() != expected {
                return Err(ParseCalibError::Count {
                    file: file.into(),
                    line,
                    key: key.into(),
                    expected,
                    got: values.len(),
                });
            }
            match key {
                "pair" => data.pairs.push(Pair {
                    base_from_flange: iso_from(&values[..7], file, line)?,
                    tracker_from_marker: iso_from(&values[7..], file, line)?,
                }),
                "flange_from_scanner" => {
                    data.flange_from_scanner = Some(iso_from(&values, file, line)?);
                }
                "truth_flange_from_marker" => {
                    data.truth_flange_from_marker = Some(iso_from(&values, file, line)?);
                }
                _ => data.truth_base_from_tracker = Some(iso_from(&values, file, line)?),
            }
        }
        Ok(data)
    }

    /// The text format.
    pub fn to_text(&self) -> String {
        let mut out = String::from(
            "# mobiscan hand-eye data: poses as tx ty tz qx qy qz qw (m, unit quaternion)\n",
        );
        for (key, iso) in [
            ("flange_from_scanner", &self.flange_from_scanner),
            ("truth_flange_from_marker", &self.truth_flange_from_marker),
            ("truth_base_from_tracker", &self.truth_base_from_tracker),
        ] {
            if let Some(iso) = iso {
                out.push_str(key);
                write_iso(&mut out, iso);
                out.push('\n');
            }
        }
        for p in &self.pairs {
            out.push_str("pair");
            write_iso(&mut out, &p.base_from_flange);
            write_iso(&mut out, &p.tracker_from_marker);
            out.push('\n');
        }
        out
    }
}

/// Simulation settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimOptions {
    /// Seed.
    pub seed: u64,
    /// Stations (random arm poses).
    pub stations: usize,
    /// Tracker translation noise (1σ per axis), m.
    pub tracker_noise_m: f64,
    /// Tracker rotation noise (1σ per axis), rad.
    pub tracker_noise_rad: f64,
    /// Fraction of each joint's range the random poses span.
    pub joint_span: f64,
}

impl Default for SimOptions {
    fn default() -> Self {
        Self {
            seed: 1,
            stations: 30,
            tracker_noise_m: 5e-5,
            tracker_noise_rad: 1e-4,
            joint_span: 0.5,
        }
    }
}

/// Simulates a calibration run with the example robot's arm: random joint
/// poses through FK, the true hand-eye from the example configuration
/// (`flange_from_marker = flange_from_scanner · marker_from_scanner⁻¹`), a
/// fixed tracker, and Gaussian tracker noise.
///
/// # Errors
/// The built-in arm model is invalid (a bug in the example configuration).
pub fn simulate(options: &SimOptions) -> Result<CalibData, String> {
    let cfg = RobotConfig::from_yaml_str(RobotConfig::EXAMPLE_YAML, "example robot.yaml")
        .map_err(|e| e.to_string())?;
    let arm = cfg.arm_model().map_err(|e| e.to_string())?;
    let flange_from_scanner =
        mobiscan_shared::pose::Pose3::from_xyz_rpy(cfg.sensors.flange_from_scanner).to_isometry();
    let marker_from_scanner = cfg.marker_from_scanner().to_isometry();
    let flange_from_marker = flange_from_scanner * marker_from_scanner.inverse();
    let base_from_tracker =
        Isometry3::new(Vector3::new(2.5, -1.5, 1.8), Vector3::new(0.2, -0.1, 2.4));
    let tracker_from_base = base_from_tracker.inverse();
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let nt = Normal::new(0.0, options.tracker_noise_m.max(0.0)).map_err(|e| e.to_string())?;
    let nr = Normal::new(0.0, options.tracker_noise_rad.max(0.0)).map_err(|e| e.to_string())?;
    let limits = arm.limits();
    let mut pairs = Vec::with_capacity(options.stations);
    for _ in 0..options.stations {
        let mut q = [0.0; 6];
        for (j, qj) in q.iter_mut().enumerate() {
            let mid = 0.5 * (limits.min[j] + limits.max[j]);
            let half = 0.5 * (limits.max[j] - limits.min[j]) * options.joint_span;
            *qj = mid + rng.random_range(-1.0..=1.0) * half;
        }
        let base_from_flange = arm.base_from_flange(&q);
        let exact = tracker_from_base * base_from_flange * flange_from_marker;
        let noise = Isometry3::new(
            Vector3::new(
                nt.sample(&mut rng),
                nt.sample(&mut rng),
                nt.sample(&mut rng),
            ),
            Vector3::new(
                nr.sample(&mut rng),
                nr.sample(&mut rng),
                nr.sample(&mut rng),
            ),
        );
        pairs.push(Pair {
            base_from_flange,
            tracker_from_marker: exact * noise,
        });
    }
    Ok(CalibData {
        pairs,
        flange_from_scanner: Some(flange_from_scanner),
        truth_flange_from_marker: Some(flange_from_marker),
        truth_base_from_tracker: Some(base_from_tracker),
    })
}
