//! The point cloud type: packed `f32` coordinates relative to an `f64` origin.
//!
//! A cloud of tens of millions of points is stored as one contiguous
//! `Vec<[f32; 3]>` (12 bytes a point) plus optional normals and intensities,
//! each its own contiguous array so that a pass over coordinates never drags
//! attributes through the cache. Coordinates are relative to
//! [`PointCloud::origin`], kept in `f64`: an `f32` at 10 m resolves only about
//! 1 µm, so large parts keep their precision by storing offsets from a nearby
//! origin, and transforms are applied in `f64`.
//!
//! ```
//! use mobiscan_algorithms::cloud::PointCloud;
//! let mut cloud = PointCloud::with_origin([1000.0, 0.0, 0.0]);
//! cloud.push_local([0.25, 0.5, 0.75]);
//! assert_eq!(cloud.len(), 1);
//! assert_eq!(cloud.point_in_frame(0), [1000.25, 0.5, 0.75]);
//! ```

/// A point cloud in one frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    origin: [f64; 3],
    positions: Vec<[f32; 3]>,
    normals: Option<Vec<[f32; 3]>>,
    intensities: Option<Vec<f32>>,
}

impl PointCloud {
    /// An empty cloud whose local coordinates are relative to the frame's origin.
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty cloud whose local coordinates are relative to `origin`.
    pub fn with_origin(origin: [f64; 3]) -> Self {
        Self {
            origin,
            ..Self::default()
        }
    }

    /// A cloud from local positions relative to the frame's origin.
    pub fn from_positions(positions: Vec<[f32; 3]>) -> Self {
        Self {
            positions,
            ..Self::default()
        }
    }

    /// A cloud from all its parts.
    ///
    /// # Errors
    /// When an attribute array's length differs from the number of positions.
    pub fn try_from_parts(
        origin: [f64; 3],
        positions: Vec<[f32; 3]>,
        normals: Option<Vec<[f32; 3]>>,
        intensities: Option<Vec<f32>>,
    ) -> Result<Self, AttributeLengthError> {
        let n = positions.len();
        for (name, len) in [
            ("normals", normals.as_ref().map(Vec::len)),
            ("intensities", intensities.as_ref().map(Vec::len)),
        ] {
            if let Some(len) = len.filter(|&len| len != n) {
                return Err(AttributeLengthError {
                    attribute: name,
                    len,
                    points: n,
                });
            }
        }
        Ok(Self {
            origin,
            positions,
            normals,
            intensities,
        })
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// Whether the cloud has no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// The origin local coordinates are relative to, in the cloud's frame.
    pub fn origin(&self) -> [f64; 3] {
        self.origin
    }

    /// Local positions (relative to [`PointCloud::origin`]).
    pub fn positions(&self) -> &[[f32; 3]] {
        &self.positions
    }

    /// Mutable local positions.
    pub fn positions_mut(&mut self) -> &mut [[f32; 3]] {
        &mut self.positions
    }

    /// Per-point normals, when present.
    pub fn normals(&self) -> Option<&[[f32; 3]]> {
        self.normals.as_deref()
    }

    /// Per-point intensities, when present.
    pub fn intensities(&self) -> Option<&[f32]> {
        self.intensities.as_deref()
    }

    /// Point `i` in the cloud's frame, in `f64`.
    ///
    /// # Panics
    /// When `i` is out of range; see [`PointCloud::try_point_in_frame`].
    pub fn point_in_frame(&self, i: usize) -> [f64; 3] {
        let p = self.positions[i];
        [
            self.origin[0] + f64::from(p[0]),
            self.origin[1] + f64::from(p[1]),
            self.origin[2] + f64::from(p[2]),
        ]
    }

    /// Point `i` in the cloud's frame, or `None` when out of range.
    pub fn try_point_in_frame(&self, i: usize) -> Option<[f64; 3]> {
        (i < self.len()).then(|| self.point_in_frame(i))
    }

    /// Appends a point given in local coordinates.
    ///
    /// Attribute arrays that exist get a zero entry so that lengths stay equal.
    pub fn push_local(&mut self, position: [f32; 3]) {
        self.positions.push(position);
        if let Some(normals) = &mut self.normals {
            normals.push([0.0; 3]);
        }
        if let Some(intensities) = &mut self.intensities {
            intensities.push(0.0);
        }
    }

    /// Reserves room for `additional` more points.
    pub fn reserve(&mut self, additional: usize) {
        self.positions.reserve(additional);
    }

    /// Sets or clears the normals.
    ///
    /// # Errors
    /// When the length differs from the number of points.
    pub fn set_normals(
        &mut self,
        normals: Option<Vec<[f32; 3]>>,
    ) -> Result<(), AttributeLengthError> {
        if let Some(len) = normals.as_ref().map(Vec::len).filter(|&l| l != self.len()) {
            return Err(AttributeLengthError {
                attribute: "normals",
                len,
                points: self.len(),
            });
        }
        self.normals = normals;
        Ok(())
    }

    /// Sets or clears the intensities.
    ///
    /// # Errors
    /// When the length differs from the number of points.
    pub fn set_intensities(
        &mut self,
        intensities: Option<Vec<f32>>,
    ) -> Result<(), AttributeLengthError> {
        if let Some(len) = intensities
            .as_ref()
            .map(Vec::len)
            .filter(|&l| l != self.len())
        {
            return Err(AttributeLengthError {
                attribute: "intensities",
                len,
                points: self.len(),
            });
        }
        self.intensities = intensities;
        Ok(())
    }

    /// A new cloud holding the points at `indices` (in that order), with
    /// their attributes.
    ///
    /// # Panics
    /// When an index is out of range.
    pub fn select(&self, indices: &[u32]) -> Self {
        let pick = |i: &u32| *i as usize;
        Self {
            origin: self.origin,
            positions: indices.iter().map(|i| self.positions[pick(i)]).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|n| indices.iter().map(|i| n[pick(i)]).collect()),
            intensities: self
                .intensities
                .as_ref()
                .map(|v| indices.iter().map(|i| v[pick(i)]).collect()),
        }
    }

    /// Bytes held by the point data (not counting spare capacity).
    pub fn heap_bytes(&self) -> usize {
        self.positions.len() * 12
            + self.normals.as_ref().map_or(0, |n| n.len() * 12)
            + self.intensities.as_ref().map_or(0, |v| v.len() * 4)
    }

    /// Axis-aligned bounds of the local positions, or `None` when empty.
    pub fn local_bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        let first = *self.positions.first()?;
        Some(self.positions.iter().fold((first, first), |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1]), lo[2].min(p[2])],
                [hi[0].max(p[0]), hi[1].max(p[1]), hi[2].max(p[2])],
            )
        }))
    }
}

/// An attribute array does not have one entry per point.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{attribute} has {len} entries but the cloud has {points} points")]
pub struct AttributeLengthError {
    /// Which attribute.
    pub attribute: &'static str,
    /// Its length.
    pub len: usize,
    /// The number of points.
    pub points: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn attributes_must_match_point_count() {
        let err = PointCloud::try_from_parts([0.0; 3], vec![[0.0; 3]; 2], None, Some(vec![1.0]))
            .unwrap_err();
        assert_eq!(err.attribute, "intensities");
    }

    #[test]
    fn select_keeps_attributes_aligned() {
        let cloud = PointCloud::try_from_parts(
            [1.0, 2.0, 3.0],
            vec![[0.0; 3], [1.0; 3], [2.0; 3]],
            Some(vec![[0.0, 0.0, 1.0]; 3]),
            Some(vec![10.0, 11.0, 12.0]),
        )
        .unwrap();
        let sub = cloud.select(&[2, 0]);
        assert_eq!(sub.positions(), &[[2.0; 3], [0.0; 3]]);
        assert_eq!(sub.intensities(), Some(&[12.0, 10.0][..]));
        assert_eq!(sub.origin(), [1.0, 2.0, 3.0]);
        assert_eq!(sub.point_in_frame(0), [3.0, 4.0, 5.0]);
    }

    #[test]
    fn bounds_of_empty_cloud_is_none() {
        assert!(PointCloud::new().local_bounds().is_none());
    }
}
