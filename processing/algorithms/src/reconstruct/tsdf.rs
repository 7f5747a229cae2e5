//! A truncated signed distance field on a sparse voxel hash.
//!
//! Space is cut into blocks of [`BLOCK_SIDE`]³ voxels; a block exists only
//! once some sample's truncation band reaches it, so memory follows the
//! measured surface (area × band thickness), never the bounding volume. The
//! blocks sit in a `Vec` (boxed, so that growing the vector moves pointers,
//! not 4 KiB blocks) with a hash map from block coordinates to their index.
//!
//! Samples are fused in chunks: every sample of a chunk writes its updates
//! (voxel key, normalised distance, weight) into one array on all cores; the
//! array is sorted by key (a stable sort, so that the running averages are
//! the same whatever the number of threads); each block's run of updates is
//! then applied by one thread. No locks, no atomics, deterministic.
//!
//! Voxel values are lattice samples: voxel `(i, j, k)` sits at
//! `(i, j, k) · voxel` in the volume's local coordinates. The stored value is
//! the weighted mean of `d / τ`, clamped to `[-1, 1]`, where `d` is the
//! distance in front of (positive) or behind (negative) the surface and `τ`
//! the truncation distance.

use std::collections::HashMap;

use rayon::prelude::*;

/// Voxels along each edge of a block.
pub const BLOCK_SIDE: usize = 8;
/// Voxels in a block.
pub const BLOCK_VOXELS: usize = BLOCK_SIDE * BLOCK_SIDE * BLOCK_SIDE;

/// Block coordinates must lie in `[-LIMIT, LIMIT)` on every axis (18 bits in
/// the sort key). With 1 mm voxels that is ±1 km from the local origin.
const BLOCK_LIMIT: i64 = 1 << 17;
/// Samples fused per chunk: bounds the update array to a few tens of MB.
const CHUNK: usize = 1 << 17;

/// One block: distances and weights of its voxels, x fastest.
#[derive(Clone)]
pub(crate) struct Block {
    /// Weighted mean of `d / τ`, in `[-1, 1]` (meaningless where the weight is 0).
    pub(crate) tsdf: [f32; BLOCK_VOXELS],
    /// Sum of the weights fused into each voxel.
    pub(crate) weight: [f32; BLOCK_VOXELS],
}

impl Block {
    fn empty() -> Box<Self> {
        Box::new(Self {
            tsdf: [0.0; BLOCK_VOXELS],
            weight: [0.0; BLOCK_VOXELS],
        })
    }
}

/// Where a voxel lives: block coordinates and the index inside the block.
#[inline]
pub(crate) fn split(lattice: [i64; 3]) -> ([i32; 3], usize) {
    let side = BLOCK_SIDE as i64;
    #[allow(clippy::cast_possible_truncation)]
    let block = lattice.map(|c| c.div_euclid(side) as i32);
    #[allow(clippy::cast_sign_loss, clippy::cast_possible_truncation)]
    let local = lattice.map(|c| c.rem_euclid(side) as usize);
    (block, local_index(local))
}

#[inline]
pub(crate) fn local_index(local: [usize; 3]) -> usize {
    local[0] + BLOCK_SIDE * (local[1] + BLOCK_SIDE * local[2])
}

/// One sample to fuse: a surface point, the unit direction pointing out of
/// the material (towards the scanner or along the outward normal), a weight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// The measured point, in the volume's local coordinates.
    pub point: [f64; 3],
    /// Unit vector from the surface towards free space.
    pub axis: [f64; 3],
    /// Confidence of the sample (1 for an ordinary return).
    pub weight: f32,
}

/// How a sample spreads into the voxels around it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Band {
    /// Truncation distance τ (model units): voxels farther than this along
    /// the axis are not touched.
    pub truncation: f64,
    /// Radius of the sample's footprint across the axis (model units): a
    /// voxel that far to the side gets no weight, one on the axis full weight.
    pub footprint: f64,
}

/// One pending write: packed voxel key, normalised distance, weight.
#[derive(Debug, Clone, Copy)]
struct Update {
    key: u64,
    sdf: f32,
    weight: f32,
}

/// The volume cannot take a sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum VolumeError {
    /// The voxel size or truncation is not a positive finite number.
    #[error("voxel size {voxel} and truncation {truncation} must be positive and finite")]
    BadSize {
        /// Voxel size.
        voxel: f64,
        /// Truncation distance.
        truncation: f64,
    },
    /// A sample lies too far from the local origin for the block keys.
    #[error(
        "sample {index} at {point:?} is more than {limit} voxels from the local origin; use a larger voxel or a nearer origin"
    )]
    OutOfRange {
        /// The sample's index.
        index: usize,
        /// Its position.
        point: [f64; 3],
        /// The limit, in voxels.
        limit: i64,
    },
}

/// A sparse TSDF volume.
pub struct TsdfVolume {
    voxel: f64,
    truncation: f64,
    index: HashMap<[i32; 3], u32>,
    keys: Vec<[i32; 3]>,
    blocks: Vec<Box<Block>>,
}

impl std::fmt::Debug for TsdfVolume {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TsdfVolume")
            .field("voxel", &self.voxel)
            .field("truncation", &self.truncation)
            .field("blocks", &self.blocks.len())
            .finish_non_exhaustive()
    }
}

impl TsdfVolume {
    /// An empty volume with voxels of `voxel` and truncation distance
    /// `truncation` (both in model units).
    ///
    /// # Errors
    /// Non-positive or non-finite sizes.
    pub fn new(voxel: f64, truncation: f64) -> Result<Self, VolumeError> {
        if !(voxel.is_finite() && voxel > 0.0 && truncation.is_finite() && truncation > 0.0) {
            return Err(VolumeError::BadSize { voxel, truncation });
        }
        Ok(Self {
            voxel,
            truncation,
            index: HashMap::new(),
            keys: Vec::new(),
            blocks: Vec::new(),
        })
    }

    /// A volume filled from an exact signed distance function (positive
    /// outside), allocating only the blocks the truncation band reaches
    /// within `lo..hi`. `distance` must be 1-Lipschitz (a true distance), so
    /// that a block whose centre is farther than the band plus half its
    /// diagonal can be skipped. Every written voxel gets weight 1.
    ///
    /// # Errors
    /// As [`TsdfVolume::new`], or bounds beyond the key range.
    pub fn from_distance(
        voxel: f64,
        truncation: f64,
        lo: [f64; 3],
        hi: [f64; 3],
        distance: impl Fn([f64; 3]) -> f64 + Sync,
    ) -> Result<Self, VolumeError> {
        let mut volume = Self::new(voxel, truncation)?;
        let block = voxel * BLOCK_SIDE as f64;
        #[allow(clippy::cast_possible_truncation)]
        let range = |a: usize| {
            (
                (lo[a] / block).floor() as i64 - 1,
                (hi[a] / block).floor() as i64 + 1,
            )
        };
        let (rx, ry, rz) = (range(0), range(1), range(2));
        for (r, point) in [(rx, lo), (ry, lo), (rz, hi)] {
            if r.0 < -BLOCK_LIMIT || r.1 >= BLOCK_LIMIT {
                return Err(VolumeError::OutOfRange {
                    index: 0,
                    point,
                    limit: BLOCK_LIMIT * BLOCK_SIDE as i64,
                });
            }
        }
        let reach = truncation + 0.5 * 3f64.sqrt() * block;
        let mut keys = Vec::new();
        for bz in rz.0..=rz.1 {
            for by in ry.0..=ry.1 {
                for bx in rx.0..=rx.1 {
                    #[allow(clippy::cast_precision_loss)]
                    let centre = [bx, by, bz].map(|b| (b as f64 + 0.5) * block);
                    if distance(centre).abs() <= reach {
                        #[allow(clippy::cast_possible_truncation)]
                        keys.push([bx as i32, by as i32, bz as i32]);
                    }
                }
            }
        }
        let filled: Vec<Box<Block>> = keys
            .par_iter()
            .map(|key| {
                let mut b = Block::empty();
                for z in 0..BLOCK_SIDE {
                    for y in 0..BLOCK_SIDE {
                        for x in 0..BLOCK_SIDE {
                            #[allow(clippy::cast_precision_loss)]
                            let p = [
                                (i64::from(key[0]) * BLOCK_SIDE as i64 + x as i64) as f64 * voxel,
                                (i64::from(key[1]) * BLOCK_SIDE as i64 + y as i64) as f64 * voxel,
                                (i64::from(key[2]) * BLOCK_SIDE as i64 + z as i64) as f64 * voxel,
                            ];
                            let d = distance(p);
                            if d.abs() <= truncation {
                                let i = local_index([x, y, z]);
                                #[allow(clippy::cast_possible_truncation)]
                                {
                                    b.tsdf[i] = (d / truncation) as f32;
                                }
                                b.weight[i] = 1.0;
                            }
                        }
                    }
                }
                b
            })
            .collect();
        for (key, block) in keys.into_iter().zip(filled) {
            volume.insert(key, block);
        }
        Ok(volume)
    }

    fn insert(&mut self, key: [i32; 3], block: Box<Block>) -> u32 {
        #[allow(clippy::cast_possible_truncation)]
        let next = self.blocks.len() as u32;
        self.index.insert(key, next);
        self.keys.push(key);
        self.blocks.push(block);
        next
    }

    /// Voxel size (model units).
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    /// Truncation distance (model units).
    pub fn truncation(&self) -> f64 {
        self.truncation
    }

    /// Allocated blocks.
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Voxels with a positive weight.
    pub fn observed_voxels(&self) -> usize {
        self.blocks
            .par_iter()
            .map(|b| b.weight.iter().filter(|&&w| w > 0.0).count())
            .sum()
    }

    /// Bytes held by the blocks and their index (an estimate of the hash
    /// map's overhead included).
    pub fn heap_bytes(&self) -> usize {
        let per_block = size_of::<Block>()
            + size_of::<Box<Block>>()
            + size_of::<[i32; 3]>()
            // hash map entry: key, value, control byte, load-factor slack
            + (size_of::<([i32; 3], u32)>() + 1) * 8 / 7;
        self.blocks.len() * per_block
    }

    /// Block coordinates, in allocation order.
    pub(crate) fn keys(&self) -> &[[i32; 3]] {
        &self.keys
    }

    /// The block at `index`.
    pub(crate) fn block(&self, index: usize) -> &Block {
        &self.blocks[index]
    }

    /// The index of the block at `key`, if allocated.
    pub(crate) fn find(&self, key: [i32; 3]) -> Option<u32> {
        self.index.get(&key).copied()
    }

    /// The value and weight of voxel `lattice`, when its block exists.
    pub fn voxel_value(&self, lattice: [i64; 3]) -> Option<(f32, f32)> {
        let (key, i) = split(lattice);
        let b = self.find(key)?;
        let block = &self.blocks[b as usize];
        Some((block.tsdf[i], block.weight[i]))
    }

    /// Fuses `count` samples produced by `sample(i)` (`None` skips one).
    ///
    /// # Errors
    /// A sample beyond the key range; samples before it are fused.
    pub fn integrate<F>(&mut self, count: usize, band: Band, sample: F) -> Result<(), VolumeError>
    where
        F: Fn(usize) -> Option<Sample> + Sync,
    {
        let band = Band {
            truncation: band.truncation.min(self.truncation),
            footprint: band.footprint.max(1e-9 * self.voxel),
        };
        for start in (0..count).step_by(CHUNK) {
            let end = (start + CHUNK).min(count);
            let per_sample: Vec<Result<Vec<Update>, VolumeError>> = (start..end)
                .into_par_iter()
                .map(|i| {
                    let mut out = Vec::new();
                    if let Some(s) = sample(i) {
                        self.updates_of(i, &s, band, &mut out)?;
                    }
                    Ok(out)
                })
                .collect();
            let mut updates = Vec::new();
            for u in per_sample {
                updates.extend(u?);
            }
            self.apply(updates);
        }
        Ok(())
    }

    /// The voxel updates of one sample: every lattice point within the
    /// truncation band along the axis and within the footprint across it.
    fn updates_of(
        &self,
        index: usize,
        s: &Sample,
        band: Band,
        out: &mut Vec<Update>,
    ) -> Result<(), VolumeError> {
        let (tau, rho) = (band.truncation, band.footprint);
        let (p, a) = (s.point, s.axis);
        let v = self.voxel;
        let limit = BLOCK_LIMIT * BLOCK_SIDE as i64;
        let mut lo = [0i64; 3];
        let mut hi = [0i64; 3];
        for k in 0..3 {
            let extent = tau * a[k].abs() + rho * (1.0 - a[k] * a[k]).max(0.0).sqrt();
            let (l, h) = (((p[k] - extent) / v).ceil(), ((p[k] + extent) / v).floor());
            #[allow(clippy::cast_precision_loss)]
            if !(l >= -(limit as f64) && h < limit as f64) {
                return Err(VolumeError::OutOfRange {
                    index,
                    point: p,
                    limit,
                });
            }
            #[allow(clippy::cast_possible_truncation)]
            {
                lo[k] = l as i64;
                hi[k] = h as i64;
            }
        }
        let rho2 = rho * rho;
        // Behind the surface the weight falls off linearly to the end of the
        // band (as voxblox does): what lies behind a return was not seen, and
        // a thin wall's far side must not be overwritten by the near side's
        // band.
        let behind_from = v.min(0.5 * tau);
        for z in lo[2]..=hi[2] {
            for y in lo[1]..=hi[1] {
                for x in lo[0]..=hi[0] {
                    #[allow(clippy::cast_precision_loss)]
                    let r = [
                        x as f64 * v - p[0],
                        y as f64 * v - p[1],
                        z as f64 * v - p[2],
                    ];
                    let d = r[0] * a[0] + r[1] * a[1] + r[2] * a[2];
                    if d.abs() > tau {
                        continue;
                    }
                    let lateral2 = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2] - d * d).max(0.0);
                    if lateral2 >= rho2 {
                        continue;
                    }
                    let mut w = f64::from(s.weight) * (1.0 - lateral2 / rho2);
                    if d < -behind_from {
                        w *= ((tau + d) / (tau - behind_from)).max(0.0);
                    }
                    if w <= 1e-6 {
                        continue;
                    }
                    #[allow(clippy::cast_possible_truncation)]
                    out.push(Update {
                        key: pack([x, y, z]),
                        sdf: (d / tau) as f32,
                        weight: w as f32,
                    });
                }
            }
        }
        Ok(())
    }

    /// Applies a chunk of updates: sort by voxel, allocate the blocks that
    /// are new, then let one thread apply each block's run.
    fn apply(&mut self, mut updates: Vec<Update>) {
        if updates.is_empty() {
            return;
        }
        updates.par_sort_by_key(|u| u.key);
        let mut runs: Vec<(u32, usize, usize)> = Vec::new();
        let mut start = 0;
        while start < updates.len() {
            let block_key = updates[start].key >> 9;
            let mut end = start + 1;
            while end < updates.len() && updates[end].key >> 9 == block_key {
                end += 1;
            }
            let coords = unpack_block(block_key);
            let index = match self.index.get(&coords) {
                Some(&i) => i,
                None => self.insert(coords, Block::empty()),
            };
            runs.push((index, start, end));
            start = end;
        }
        let mut slots: Vec<Option<&mut Block>> =
            self.blocks.iter_mut().map(|b| Some(&mut **b)).collect();
        let mut work: Vec<(&mut Block, &[Update])> = Vec::with_capacity(runs.len());
        for (index, s, e) in runs {
            if let Some(block) = slots[index as usize].take() {
                work.push((block, &updates[s..e]));
            }
        }
        work.into_par_iter().for_each(|(block, run)| {
            for u in run {
                #[allow(clippy::cast_possible_truncation)]
                let i = (u.key & 511) as usize;
                let old = block.weight[i];
                let total = old + u.weight;
                block.tsdf[i] = ((block.tsdf[i] * old + u.sdf * u.weight) / total).clamp(-1.0, 1.0);
                block.weight[i] = total;
            }
        });
    }
}

/// Packs a voxel's lattice coordinates (checked to be in range by the
/// caller) into a sort key: block coordinates (18 bits each, offset), then
/// the index inside the block (9 bits), so that sorting groups by block.
#[inline]
fn pack(lattice: [i64; 3]) -> u64 {
    let (block, local) = split(lattice);
    #[allow(clippy::cast_sign_loss)]
    let b = block.map(|c| (i64::from(c) + BLOCK_LIMIT) as u64);
    (b[0] << 45) | (b[1] << 27) | (b[2] << 9) | local as u64
}

#[inline]
fn unpack_block(key: u64) -> [i32; 3] {
    let mask = (1u64 << 18) - 1;
    #[allow(clippy::cast_possible_truncation, clippy::cast_possible_wrap)]
    let c = |shift: u32| (((key >> shift) & mask) as i64 - BLOCK_LIMIT) as i32;
    [c(36), c(18), c(0)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_and_sort_by_block() {
        for lattice in [
            [0, 0, 0],
            [-1, 7, 8],
            [1_000_000, -1_000_000, 3],
            [-9, -8, -7],
        ] {
            let key = pack(lattice);
            let (block, local) = split(lattice);
            assert_eq!(unpack_block(key >> 9), block);
            assert_eq!((key & 511) as usize, local);
        }
        assert!(pack([7, 0, 0]) < pack([8, 0, 0]));
    }

    #[test]
    fn a_plane_of_samples_gives_its_distance() {
        let mut volume = TsdfVolume::new(0.1, 0.3).unwrap();
        // Samples on z = 0.04 with the axis +z, on a fine grid.
        let n = 40;
        let band = Band {
            truncation: 0.3,
            footprint: 0.1,
        };
        volume
            .integrate(n * n, band, |i| {
                Some(Sample {
                    point: [(i % n) as f64 * 0.05, (i / n) as f64 * 0.05, 0.04],
                    axis: [0.0, 0.0, 1.0],
                    weight: 1.0,
                })
            })
            .unwrap();
        for z in -2..=2 {
            let (v, w) = volume.voxel_value([10, 10, z]).unwrap();
            assert!(w > 1.0);
            let want = (z as f64 * 0.1 - 0.04) / 0.3;
            assert!((f64::from(v) - want).abs() < 1e-5, "z {z}: {v} vs {want}");
        }
        // Nothing beyond the band.
        assert_eq!(volume.voxel_value([10, 10, 4]).map(|v| v.1), Some(0.0));
    }
}
