//! mobiscan's tools: benchmarks, data generators and the end-to-end demo;
//! [`launch`] starts the simulator (the `mobiscan-sim` crate's `sim`
//! binary) and rt-control as processes for the benchmarks.

pub mod parts {
    //! Loading a part by name: `blade` (built in) or an STL path.

    use anyhow::{Context, Result};
    use mobiscan_algorithms::mesh::TriangleMesh;
    use mobiscan_algorithms::mesh::shapes::{BladeSpec, turbine_blade};

    /// `blade` gives the built-in turbine blade section; anything else is
    /// read as an STL, optionally scaled so its bounding diagonal is
    /// `diagonal` metres.
    ///
    /// # Errors
    /// An unreadable STL.
    pub fn load_part(name: &str, diagonal: Option<f64>) -> Result<TriangleMesh> {
        let mut mesh = if name == "blade" {
            turbine_blade(&BladeSpec::default())
        } else {
            TriangleMesh::read(name).with_context(|| format!("cannot load part {name}"))?
        };
        if let Some(target) = diagonal {
            let (lo, hi) = mesh.bounds();
            let diag =
                ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2))
                    .sqrt();
            if diag > 0.0 {
                let s = target / diag;
                mesh.map_vertices(|v| v.map(|c| c * s));
            }
        }
        Ok(mesh)
    }
}
pub mod launch;
