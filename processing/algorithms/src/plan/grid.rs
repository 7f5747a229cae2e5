//! The environment model: an occupancy grid built from LiDAR scans taken at
//! known base poses (log-odds, free space by ray tracing), the component's
//! footprint marked from the design model, a clearance field (exact
//! Euclidean distance transform), A* on the 8-connected grid and path
//! shortcutting with collision checks.
//!
//! ```
//! use mobiscan_algorithms::plan::grid::OccupancyGrid;
//! let mut grid = OccupancyGrid::new([0.0, 0.0], [6.0, 4.0], 0.05).unwrap();
//! // A LiDAR in the middle of the room sees the walls all around.
//! let beams: Vec<f64> = (0..360).map(|_| 0.0).collect();
//! let pi = std::f64::consts::PI;
//! grid.integrate_scan([3.0, 2.0, 0.0], -pi, 2.0 * pi / 360.0, 10.0, &beams);
//! grid.mark_disc([3.0, 3.0], 0.3);
//! grid.finish(0.0);
//! let path = grid.find_path([1.0, 1.0], [5.0, 3.0], 0.3).unwrap();
//! assert!(grid.path_is_clear(&path, 0.3));
//! ```

use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Log-odds added for a beam ending in a cell.
const HIT: f32 = 0.85;
/// Log-odds added for a beam passing through a cell.
const MISS: f32 = -0.4;
/// Log-odds clamp (keeps the map able to change its mind).
const CLAMP: f32 = 4.0;

/// Why a grid or a path could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum GridError {
    /// Bad bounds or resolution.
    #[error("grid bounds {min:?}..{max:?} at {resolution} m are not usable")]
    BadBounds {
        /// Lower corner.
        min: [f64; 2],
        /// Upper corner.
        max: [f64; 2],
        /// Cell size.
        resolution: f64,
    },
    /// The start of a path is blocked.
    #[error("start ({:.2}, {:.2}) is not free (clearance {clearance:.2} m, need {needed:.2} m)", at[0], at[1])]
    StartBlocked {
        /// Where.
        at: [f64; 2],
        /// Clearance there.
        clearance: f64,
        /// Clearance needed.
        needed: f64,
    },
    /// The goal of a path is blocked.
    #[error("goal ({:.2}, {:.2}) is not free (clearance {clearance:.2} m, need {needed:.2} m)", at[0], at[1])]
    GoalBlocked {
        /// Where.
        at: [f64; 2],
        /// Clearance there.
        clearance: f64,
        /// Clearance needed.
        needed: f64,
    },
    /// Start and goal are free but not connected.
    #[error("no collision-free path from ({:.2}, {:.2}) to ({:.2}, {:.2})", from[0], from[1], to[0], to[1])]
    NoPath {
        /// Start.
        from: [f64; 2],
        /// Goal.
        to: [f64; 2],
    },
}

/// An occupancy grid over a rectangular floor area, one cell of wall around it.
#[derive(Debug, Clone)]
pub struct OccupancyGrid {
    origin: [f64; 2],
    resolution: f64,
    width: usize,
    height: usize,
    log_odds: Vec<f32>,
    observed: Vec<bool>,
    part: Vec<bool>,
    /// Distance from each cell centre to the nearest blocked cell's edge, m.
    clearance: Vec<f64>,
}

/// What a cell holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CellState {
    /// Seen free.
    Free,
    /// Seen occupied (obstacle, wall).
    Occupied,
    /// The component's footprint (from the design model).
    Part,
    /// Never observed.
    Unknown,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Open {
    f: f64,
    cell: usize,
}

impl Eq for Open {}

impl Ord for Open {
    fn cmp(&self, other: &Self) -> Ordering {
        // BinaryHeap is a max-heap: the smallest f first.
        other.f.total_cmp(&self.f).then(other.cell.cmp(&self.cell))
    }
}

impl PartialOrd for Open {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl OccupancyGrid {
    /// An empty (all unknown) grid over `min..max` with cells of
    /// `resolution` m, plus a ring of wall cells around it.
    ///
    /// # Errors
    /// Non-finite or empty bounds, a non-positive resolution, or more than
    /// 16 million cells.
    pub fn new(min: [f64; 2], max: [f64; 2], resolution: f64) -> Result<Self, GridError> {
        let bad = GridError::BadBounds {
            min,
            max,
            resolution,
        };
        if !(resolution.is_finite()
            && resolution > 0.0
            && min.iter().chain(&max).all(|v| v.is_finite()))
            || max[0] <= min[0]
            || max[1] <= min[1]
        {
            return Err(bad);
        }
        let cols = ((max[0] - min[0]) / resolution).ceil() + 2.0;
        let rows = ((max[1] - min[1]) / resolution).ceil() + 2.0;
        if cols * rows > 16.0e6 {
            return Err(bad);
        }
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (width, height) = (cols as usize, rows as usize);
        let n = width * height;
        let mut grid = Self {
            origin: [min[0] - resolution, min[1] - resolution],
            resolution,
            width,
            height,
            log_odds: vec![0.0; n],
            observed: vec![false; n],
            part: vec![false; n],
            clearance: vec![0.0; n],
        };
        for cx in 0..width {
            for cy in [0, height - 1] {
                grid.set_wall(cx, cy);
            }
        }
        for cy in 0..height {
            for cx in [0, width - 1] {
                grid.set_wall(cx, cy);
            }
        }
        Ok(grid)
    }

    fn set_wall(&mut self, cx: usize, cy: usize) {
        let i = cy * self.width + cx;
        self.log_odds[i] = CLAMP;
        self.observed[i] = true;
    }

    /// Cell size, m.
    pub fn resolution(&self) -> f64 {
        self.resolution
    }

    /// Columns and rows (including the wall ring).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    fn cell_of(&self, p: [f64; 2]) -> Option<usize> {
        let fx = ((p[0] - self.origin[0]) / self.resolution).floor();
        let fy = ((p[1] - self.origin[1]) / self.resolution).floor();
        #[allow(clippy::cast_precision_loss)]
        let inside = fx >= 0.0 && fy >= 0.0 && fx < self.width as f64 && fy < self.height as f64;
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        inside.then(|| fy as usize * self.width + fx as usize)
    }

    fn centre(&self, i: usize) -> [f64; 2] {
        #[allow(clippy::cast_precision_loss)]
        let (cx, cy) = ((i % self.width) as f64, (i / self.width) as f64);
        [
            self.origin[0] + (cx + 0.5) * self.resolution,
            self.origin[1] + (cy + 0.5) * self.resolution,
        ]
    }

    /// Adds one LiDAR scan: `world_from_lidar` is `[x, y, yaw]`, beam `i`
    /// points at `angle_min + i·angle_increment` in the LiDAR frame, range 0
    /// (or ≥ `range_max`) means no return within `range_max`.
    pub fn integrate_scan(
        &mut self,
        world_from_lidar: [f64; 3],
        angle_min: f64,
        angle_increment: f64,
        range_max: f64,
        ranges: &[f64],
    ) {
        let origin = [world_from_lidar[0], world_from_lidar[1]];
        let step = 0.5 * self.resolution;
        for (i, &r) in ranges.iter().enumerate() {
            if !r.is_finite() || r < 0.0 {
                continue;
            }
            #[allow(clippy::cast_precision_loss)]
            let angle = world_from_lidar[2] + angle_min + i as f64 * angle_increment;
            let (s, c) = angle.sin_cos();
            let hit = r > 0.0 && r < range_max;
            let free_to = if hit { r } else { range_max };
            let mut last = usize::MAX;
            let mut t = 0.0;
            while t < free_to - step {
                let Some(cell) = self.cell_of([origin[0] + t * c, origin[1] + t * s]) else {
                    break;
                };
                if cell != last {
                    self.log_odds[cell] = (self.log_odds[cell] + MISS).max(-CLAMP);
                    self.observed[cell] = true;
                    last = cell;
                }
                t += step;
            }
            if hit && let Some(cell) = self.cell_of([origin[0] + r * c, origin[1] + r * s]) {
                // This beam's own pass through the hit cell does not count.
                let undo = if cell == last { -MISS } else { 0.0 };
                self.log_odds[cell] = (self.log_odds[cell] + HIT + undo).min(CLAMP);
                self.observed[cell] = true;
            }
        }
    }

    /// Marks a triangle (world x, y of its corners) as the component's
    /// footprint.
    pub fn mark_triangle(&mut self, a: [f64; 2], b: [f64; 2], c: [f64; 2]) {
        // Dense barycentric sampling: thin (vertical) faces project to slivers
        // that a centre-in-triangle test would miss.
        let longest = [(a, b), (b, c), (c, a)]
            .iter()
            .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
            .fold(0.0, f64::max);
        let n = (longest / (0.5 * self.resolution)).ceil().max(1.0);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let steps = n as usize;
        for i in 0..=steps {
            for j in 0..=(steps - i) {
                #[allow(clippy::cast_precision_loss)]
                let (u, v) = (i as f64 / n, j as f64 / n);
                let w = 1.0 - u - v;
                let p = [
                    w * a[0] + u * b[0] + v * c[0],
                    w * a[1] + u * b[1] + v * c[1],
                ];
                if let Some(cell) = self.cell_of(p) {
                    self.part[cell] = true;
                }
            }
        }
    }

    /// Marks a disc as occupied (a known obstacle).
    pub fn mark_disc(&mut self, centre: [f64; 2], radius: f64) {
        // A disc smaller than a cell still occupies the cell it stands in.
        if let Some(i) = self.cell_of(centre) {
            self.log_odds[i] = CLAMP;
            self.observed[i] = true;
        }
        for i in 0..self.log_odds.len() {
            let p = self.centre(i);
            if (p[0] - centre[0]).hypot(p[1] - centre[1]) <= radius {
                self.log_odds[i] = CLAMP;
                self.observed[i] = true;
            }
        }
    }

    /// The state of the cell holding `p` (outside the grid: occupied).
    pub fn state(&self, p: [f64; 2]) -> CellState {
        self.cell_of(p)
            .map_or(CellState::Occupied, |i| self.state_of(i))
    }

    fn state_of(&self, i: usize) -> CellState {
        if self.part[i] {
            CellState::Part
        } else if !self.observed[i] {
            CellState::Unknown
        } else if self.log_odds[i] > 0.0 {
            CellState::Occupied
        } else {
            CellState::Free
        }
    }

    /// Counts cells per state: (free, occupied, part, unknown).
    pub fn counts(&self) -> (usize, usize, usize, usize) {
        let mut c = (0, 0, 0, 0);
        for i in 0..self.log_odds.len() {
            match self.state_of(i) {
                CellState::Free => c.0 += 1,
                CellState::Occupied => c.1 += 1,
                CellState::Part => c.2 += 1,
                CellState::Unknown => c.3 += 1,
            }
        }
        c
    }

    /// Computes the clearance field once every scan and mark is in:
    /// distance to the nearest occupied or unknown cell, and to the part's
    /// footprint less `part_margin` (how far the real part may sit from its
    /// approximate pose).
    pub fn finish(&mut self, part_margin: f64) {
        let blocked: Vec<bool> = (0..self.log_odds.len())
            .map(|i| matches!(self.state_of(i), CellState::Occupied | CellState::Unknown))
            .collect();
        let obstacles = self.distance_field(&blocked);
        let part = self.distance_field(&self.part);
        let half = 0.5 * self.resolution;
        self.clearance = obstacles
            .iter()
            .zip(&part)
            .map(|(o, p)| (o - half).min(p - half - part_margin).max(0.0))
            .collect();
    }

    /// Exact Euclidean distance (m) from every cell centre to the nearest
    /// `seed` cell centre (Felzenszwalb–Huttenlocher, two 1-D passes).
    fn distance_field(&self, seed: &[bool]) -> Vec<f64> {
        let (w, h) = (self.width, self.height);
        let big = 1e18;
        let mut g: Vec<f64> = seed.iter().map(|&s| if s { 0.0 } else { big }).collect();
        let mut line = vec![0.0; w.max(h)];
        let mut out = vec![0.0; w.max(h)];
        for x in 0..w {
            for y in 0..h {
                line[y] = g[y * w + x];
            }
            edt_1d(&line[..h], &mut out[..h]);
            for y in 0..h {
                g[y * w + x] = out[y];
            }
        }
        for y in 0..h {
            line[..w].copy_from_slice(&g[y * w..(y + 1) * w]);
            edt_1d(&line[..w], &mut out[..w]);
            g[y * w..(y + 1) * w].copy_from_slice(&out[..w]);
        }
        g.iter()
            .map(|d2| {
                if *d2 >= big {
                    f64::INFINITY
                } else {
                    d2.sqrt() * self.resolution
                }
            })
            .collect()
    }

    /// A lower bound on the clearance (m) of any point in the cell holding
    /// `p`: distance to the nearest blocked cell, less half a cell diagonal.
    pub fn clearance(&self, p: [f64; 2]) -> f64 {
        self.cell_of(p).map_or(0.0, |i| {
            (self.clearance[i] - std::f64::consts::FRAC_1_SQRT_2 * self.resolution).max(0.0)
        })
    }

    /// Whether the segment `a`–`b` keeps `radius` from everything blocked.
    pub fn segment_is_clear(&self, a: [f64; 2], b: [f64; 2], radius: f64) -> bool {
        let len = (b[0] - a[0]).hypot(b[1] - a[1]);
        let n = (len / (0.25 * self.resolution)).ceil().max(1.0);
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let steps = n as usize;
        (0..=steps).all(|k| {
            #[allow(clippy::cast_precision_loss)]
            let t = k as f64 / n;
            self.clearance([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]) >= radius
        })
    }

    /// Whether every segment of a polyline keeps `radius` from everything blocked.
    pub fn path_is_clear(&self, path: &[[f64; 2]], radius: f64) -> bool {
        match path {
            [] => false,
            [p] => self.clearance(*p) >= radius,
            _ => path
                .windows(2)
                .all(|w| self.segment_is_clear(w[0], w[1], radius)),
        }
    }

    /// A* on the 8-connected grid for a disc of `radius`, then shortcut
    /// smoothing (each waypoint is joined to the farthest later waypoint
    /// the straight segment to which is clear). The result starts at
    /// `from` and ends at `to`.
    ///
    /// # Errors
    /// Blocked start or goal, or no connection.
    pub fn find_path(
        &self,
        from: [f64; 2],
        to: [f64; 2],
        radius: f64,
    ) -> Result<Vec<[f64; 2]>, GridError> {
        let passable = |i: usize| {
            (self.clearance[i] - std::f64::consts::FRAC_1_SQRT_2 * self.resolution) >= radius
        };
        let start = self
            .cell_of(from)
            .filter(|&i| passable(i))
            .ok_or(GridError::StartBlocked {
                at: from,
                clearance: self.clearance(from),
                needed: radius,
            })?;
        let goal = self
            .cell_of(to)
            .filter(|&i| passable(i))
            .ok_or(GridError::GoalBlocked {
                at: to,
                clearance: self.clearance(to),
                needed: radius,
            })?;
        let (w, h) = (self.width, self.height);
        let heuristic = |i: usize| {
            #[allow(clippy::cast_precision_loss)]
            let dx = ((i % w) as f64 - (goal % w) as f64).abs();
            #[allow(clippy::cast_precision_loss)]
            let dy = ((i / w) as f64 - (goal / w) as f64).abs();
            // Octile distance: exact on an empty 8-connected grid.
            dx.max(dy) + (std::f64::consts::SQRT_2 - 1.0) * dx.min(dy)
        };
        let mut cost = vec![f64::INFINITY; w * h];
        let mut parent = vec![usize::MAX; w * h];
        let mut heap = BinaryHeap::new();
        cost[start] = 0.0;
        heap.push(Open {
            f: heuristic(start),
            cell: start,
        });
        let mut found = false;
        while let Some(Open { f, cell }) = heap.pop() {
            if cell == goal {
                found = true;
                break;
            }
            if f - heuristic(cell) > cost[cell] + 1e-9 {
                continue; // stale entry
            }
            let (cx, cy) = (cell % w, cell / w);
            for (dx, dy) in [
                (-1i64, 0i64),
                (1, 0),
                (0, -1),
                (0, 1),
                (-1, -1),
                (-1, 1),
                (1, -1),
                (1, 1),
            ] {
                let (nx, ny) = (cx as i64 + dx, cy as i64 + dy);
                if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                    continue;
                }
                #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                let next = ny as usize * w + nx as usize;
                if !passable(next) {
                    continue;
                }
                let diagonal = dx != 0 && dy != 0;
                if diagonal {
                    // No corner cutting between two blocked side cells.
                    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                    let (side_a, side_b) = (cy * w + nx as usize, ny as usize * w + cx);
                    if !passable(side_a) || !passable(side_b) {
                        continue;
                    }
                }
                let step = if diagonal {
                    std::f64::consts::SQRT_2
                } else {
                    1.0
                };
                let c = cost[cell] + step;
                if c < cost[next] {
                    cost[next] = c;
                    parent[next] = cell;
                    heap.push(Open {
                        f: c + heuristic(next),
                        cell: next,
                    });
                }
            }
        }
        if !found {
            return Err(GridError::NoPath { from, to });
        }
        let mut cells = vec![goal];
        let mut at = goal;
        while at != start {
            at = parent[at];
            cells.push(at);
        }
        cells.reverse();
        let mut raw: Vec<[f64; 2]> = cells.iter().map(|&c| self.centre(c)).collect();
        raw[0] = from;
        if let Some(last) = raw.last_mut() {
            *last = to;
        }
        Ok(self.shortcut(&raw, radius))
    }

    fn shortcut(&self, raw: &[[f64; 2]], radius: f64) -> Vec<[f64; 2]> {
        let mut out = vec![raw[0]];
        let mut i = 0;
        while i + 1 < raw.len() {
            let mut j = raw.len() - 1;
            while j > i + 1 && !self.segment_is_clear(raw[i], raw[j], radius) {
                j -= 1;
            }
            out.push(raw[j]);
            i = j;
        }
        out
    }
}

/// 1-D squared distance transform of `f` (cells) into `d`.
fn edt_1d(f: &[f64], d: &mut [f64]) {
    let n = f.len();
    let mut v = vec![0usize; n];
    let mut z = vec![0.0f64; n + 1];
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    #[allow(clippy::cast_precision_loss)]
    let sq = |q: usize| (q * q) as f64;
    for q in 1..n {
        loop {
            let p = v[k];
            #[allow(clippy::cast_precision_loss)]
            let s = ((f[q] + sq(q)) - (f[p] + sq(p))) / (2.0 * (q as f64 - p as f64));
            if s <= z[k] && k > 0 {
                k -= 1;
            } else {
                k += 1;
                v[k] = q;
                z[k] = s;
                z[k + 1] = f64::INFINITY;
                break;
            }
        }
    }
    k = 0;
    for (q, out) in d.iter_mut().enumerate() {
        #[allow(clippy::cast_precision_loss)]
        while z[k + 1] < q as f64 {
            k += 1;
        }
        #[allow(clippy::cast_precision_loss)]
        let diff = q as f64 - v[k] as f64;
        *out = diff * diff + f[v[k]];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn open_room() -> OccupancyGrid {
        let mut g = OccupancyGrid::new([0.0, 0.0], [4.0, 3.0], 0.05).unwrap();
        for x in 1..4 {
            for y in 1..3 {
                let ranges = vec![0.0; 720];
                let pi = std::f64::consts::PI;
                g.integrate_scan(
                    [f64::from(x), f64::from(y), 0.0],
                    -pi,
                    2.0 * pi / 720.0,
                    8.0,
                    &ranges,
                );
            }
        }
        g
    }

    #[test]
    fn distance_field_is_euclidean() {
        let mut g = open_room();
        g.mark_disc([2.0, 1.5], 0.01);
        g.finish(0.0);
        // 1 m away along a diagonal: exact, not a chamfer approximation.
        let p = [2.0 + 0.6, 1.5 + 0.8];
        let c = g.clearance(p);
        // A lower bound: the cell-centre distance less half a cell (the
        // obstacle cell's extent) and half a cell diagonal (where in its
        // cell the query point lies), so at most about 1.5 cells short.
        let cell = 0.05;
        assert!(c <= 1.0 + 1e-9, "{c} overstates the clearance");
        assert!(
            c >= 1.0 - 1.5 * cell - 0.5 * cell * std::f64::consts::SQRT_2,
            "{c}"
        );
    }

    #[test]
    fn scans_mark_walls_and_free_space() {
        let mut g = OccupancyGrid::new([0.0, 0.0], [4.0, 3.0], 0.05).unwrap();
        // Ranges to a wall at x = 3 straight ahead only.
        let ranges = vec![2.0];
        g.integrate_scan([1.0, 1.5, 0.0], 0.0, 0.01, 8.0, &ranges);
        assert_eq!(g.state([2.0, 1.5]), CellState::Free);
        assert_eq!(g.state([3.0, 1.5]), CellState::Occupied);
        assert_eq!(g.state([1.0, 2.5]), CellState::Unknown);
    }
}
