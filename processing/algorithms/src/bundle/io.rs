//! The bundle's files: what tracker software exports, and the solution.
//!
//! - Observations, CSV: `station,target,x_m,y_m,z_m`, each target as the
//!   tracker at that station measured it, in the tracker's frame (m).
//!   Stations are numbered in the order they first appear; the first is
//!   the network's gauge.
//! - Nominals, CSV: `target,x_m,y_m,z_m`, each reference target where the
//!   cell's drawing puts it (world, m).
//!
//! A header line (a first field that is `station` or `target`), blank
//! lines and lines starting with `#` are skipped. Every error names the
//! file and the line.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde_json::{Value, json};

use super::{BundleInput, BundleSolution, Observation, Target};

/// A bundle file that cannot be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadBundleError {
    /// The file could not be read.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A line is malformed.
    #[error("{}:{line}: {message}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line.
        line: usize,
        /// What is wrong.
        message: String,
    },
}

/// The data lines of a CSV file: `(line number, fields)`.
fn rows(path: &Path, header: &str) -> Result<Vec<(usize, Vec<String>)>, ReadBundleError> {
    let text = std::fs::read_to_string(path).map_err(|source| ReadBundleError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
        .map(|(i, l)| {
            (
                i,
                l.split(',')
                    .map(|f| f.trim().to_string())
                    .collect::<Vec<_>>(),
            )
        })
        .filter(|(_, f)| !f[0].eq_ignore_ascii_case(header))
        .collect())
}

fn numbers<const N: usize>(
    path: &Path,
    line: usize,
    fields: &[String],
) -> Result<[f64; N], ReadBundleError> {
    let parse_error = |message: String| ReadBundleError::Parse {
        path: path.to_path_buf(),
        line,
        message,
    };
    let mut out = [0.0; N];
    for (k, v) in out.iter_mut().enumerate() {
        let f = fields
            .get(k)
            .ok_or_else(|| parse_error(format!("expected {N} numbers, found {}", fields.len())))?;
        *v = f
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| parse_error(format!("`{f}` is not a finite number")))?;
    }
    if fields.len() > N {
        return Err(parse_error(format!(
            "expected {N} numbers, found {}",
            fields.len()
        )));
    }
    Ok(out)
}

/// Reads the observations and the nominals.
///
/// # Errors
/// A file that cannot be read, a malformed line, a target named twice in
/// the nominals or an observed target without a nominal (file and line
/// named).
pub fn read_input(observations: &Path, nominals: &Path) -> Result<BundleInput, ReadBundleError> {
    let mut targets = Vec::new();
    let mut target_index = HashMap::new();
    for (line, fields) in rows(nominals, "target")? {
        let name = fields[0].clone();
        let p = numbers::<3>(nominals, line, &fields[1..])?;
        if target_index.insert(name.clone(), targets.len()).is_some() {
            return Err(ReadBundleError::Parse {
                path: nominals.to_path_buf(),
                line,
                message: format!("target `{name}` is listed twice"),
            });
        }
        targets.push(Target {
            name,
            nominal_in_world: p,
        });
    }
    let mut stations: Vec<String> = Vec::new();
    let mut station_index = HashMap::new();
    let mut obs = Vec::new();
    for (line, fields) in rows(observations, "station")? {
        let parse_error = |message: String| ReadBundleError::Parse {
            path: observations.to_path_buf(),
            line,
            message,
        };
        let target_name = fields
            .get(1)
            .ok_or_else(|| parse_error("expected station,target,x_m,y_m,z_m".into()))?;
        let target = *target_index.get(target_name).ok_or_else(|| {
            parse_error(format!(
                "target `{target_name}` has no nominal in {}",
                nominals.display()
            ))
        })?;
        let station = *station_index.entry(fields[0].clone()).or_insert_with(|| {
            stations.push(fields[0].clone());
            stations.len() - 1
        });
        obs.push(Observation {
            station,
            target,
            target_in_tracker: numbers::<3>(observations, line, &fields[2..])?,
        });
    }
    Ok(BundleInput {
        stations,
        targets,
        observations: obs,
    })
}

/// Writes `input` as the two CSV files [`read_input`] reads.
///
/// # Errors
/// A file that cannot be written.
pub fn write_input(
    input: &BundleInput,
    observations: &Path,
    nominals: &Path,
) -> Result<(), ReadBundleError> {
    use std::fmt::Write as _;
    let write = |path: &Path, text: String| {
        std::fs::write(path, text).map_err(|source| ReadBundleError::Io {
            path: path.to_path_buf(),
            source,
        })
    };
    let mut text = String::from("target,x_m,y_m,z_m\n");
    for t in &input.targets {
        let [x, y, z] = t.nominal_in_world;
        let _ = writeln!(text, "{},{x},{y},{z}", t.name);
    }
    write(nominals, text)?;
    let mut text = String::from("station,target,x_m,y_m,z_m\n");
    for o in &input.observations {
        let [x, y, z] = o.target_in_tracker;
        let _ = writeln!(
            text,
            "{},{},{x},{y},{z}",
            input.stations[o.station], input.targets[o.target].name
        );
    }
    write(observations, text)
}

/// The solution as JSON: per station its pose (`[x, y, z]` m and a
/// quaternion `[x, y, z, w]`) and 1 σ relative to station 0, per target its
/// adjusted position and distance to its nominal, the left-out targets,
/// every residual, σ₀, the redundancy and the datum's fit.
pub fn write_solution_json(input: &BundleInput, solution: &BundleSolution) -> Value {
    let stations: Vec<Value> = input
        .stations
        .iter()
        .enumerate()
        .map(|(s, name)| {
            let pose = &solution.world_from_tracker[s];
            let (sigma_m, sigma_rad) = solution.station_sigmas(s);
            let q = pose.rotation.coords;
            json!({
                "name": name,
                "world_from_tracker": {
                    "translation_m": [pose.translation.x, pose.translation.y, pose.translation.z],
                    "rotation_xyzw": [q.x, q.y, q.z, q.w],
                },
                "sigma_m": sigma_m,
                "sigma_rad": sigma_rad,
            })
        })
        .collect();
    let targets: Vec<Value> = input
        .targets
        .iter()
        .enumerate()
        .map(|(t, target)| {
            let adjusted = solution.target_in_world[t];
            let off = adjusted.map(|p| {
                let n = target.nominal_in_world;
                ((p[0] - n[0]).powi(2) + (p[1] - n[1]).powi(2) + (p[2] - n[2]).powi(2)).sqrt()
            });
            json!({
                "name": target.name,
                "in_world_m": adjusted,
                "from_nominal_m": off,
                "left_out": solution.rejected_targets.contains(&t),
            })
        })
        .collect();
    let residuals: Vec<Value> = solution
        .residuals
        .iter()
        .map(|r| {
            json!({
                "station": input.stations[r.station],
                "target": input.targets[r.target].name,
                "residual_m": r.residual_m,
                "sigmas": r.normalized,
                "used": r.used,
            })
        })
        .collect();
    json!({
        "stations": stations,
        "targets": targets,
        "left_out": solution.rejected_targets.iter().map(|&t| input.targets[t].name.clone()).collect::<Vec<_>>(),
        "residuals": residuals,
        "sigma0": solution.sigma0,
        "redundancy": solution.redundancy,
        "datum_rms_m": solution.datum_rms_m,
        "iterations": solution.iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn errors_name_the_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let nominals = dir.path().join("nominals.csv");
        let obs = dir.path().join("obs.csv");
        std::fs::write(&nominals, "target,x_m,y_m,z_m\nA,0,0,0\nB,1,0,0\n").unwrap();
        std::fs::write(
            &obs,
            "station,target,x_m,y_m,z_m\nS1,A,0,0,1\n# note\nS1,C,0,0,1\n",
        )
        .unwrap();
        let e = read_input(&obs, &nominals).unwrap_err().to_string();
        assert!(
            e.contains("obs.csv:4:") && e.contains("`C` has no nominal"),
            "{e}"
        );
        std::fs::write(&obs, "S1,A,0,zero,1\n").unwrap();
        let e = read_input(&obs, &nominals).unwrap_err().to_string();
        assert!(e.contains("obs.csv:1:") && e.contains("`zero`"), "{e}");
        std::fs::write(&nominals, "A,0,0,0\nA,1,0,0\n").unwrap();
        let e = read_input(&obs, &nominals).unwrap_err().to_string();
        assert!(e.contains("nominals.csv:2:") && e.contains("twice"), "{e}");
        std::fs::write(&nominals, "A,0,0,0\nB,1,0,0\n").unwrap();
        std::fs::write(&obs, "S1,A,0,0,1\nS2,B,1,2,3\nS1,B,1,2,3\n").unwrap();
        let input = read_input(&obs, &nominals).unwrap();
        // Written and read back, the same.
        write_input(&input, &obs, &nominals).unwrap();
        assert_eq!(read_input(&obs, &nominals).unwrap(), input);
        assert_eq!(input.stations, ["S1", "S2"]);
        assert_eq!(input.observations[2].station, 0);
        assert_eq!(input.observations[1].target_in_tracker, [1.0, 2.0, 3.0]);
    }
}
