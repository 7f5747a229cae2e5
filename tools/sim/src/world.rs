//! The simulated cell: walls, the component's footprint (a polygon) and
//! obstacles (circles), a 2D LiDAR ray caster, and the base's clearance to
//! obstacles.
//!
//! ```
//! use mobiscan_sim::world::Cell;
//! use mobiscan_shared::mobile::Pose2;
//! let cell = Cell::default();
//! let r = cell.ray((0.0, 0.0), 0.0, 30.0);
//! assert!(r.is_some_and(|d| d > 1.0));
//! ```

use mobiscan_shared::mobile::Pose2;

/// A circular obstacle.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Obstacle {
    /// Centre x, m.
    pub x: f64,
    /// Centre y, m.
    pub y: f64,
    /// Radius, m.
    pub r: f64,
}

/// The cell.
#[derive(Debug, Clone)]
pub struct Cell {
    /// Line segments (walls and the part's outline).
    pub segments: Vec<((f64, f64), (f64, f64))>,
    /// Obstacles.
    pub obstacles: Vec<Obstacle>,
}

impl Cell {
    /// An empty rectangular hall with its walls at `min` and `max` (x, y).
    pub fn hall(min: [f64; 2], max: [f64; 2]) -> Self {
        let ([x0, y0], [x1, y1]) = (min, max);
        Self {
            segments: vec![
                ((x0, y0), (x1, y0)),
                ((x1, y0), (x1, y1)),
                ((x1, y1), (x0, y1)),
                ((x0, y1), (x0, y0)),
            ],
            obstacles: Vec::new(),
        }
    }
}

impl Default for Cell {
    /// A 24 m × 14 m hall with a 6 m blade-like part footprint at (8, 3).
    fn default() -> Self {
        let mut segments = Vec::new();
        let rect = |s: &mut Vec<_>, x0: f64, y0: f64, x1: f64, y1: f64| {
            s.push(((x0, y0), (x1, y0)));
            s.push(((x1, y0), (x1, y1)));
            s.push(((x1, y1), (x0, y1)));
            s.push(((x0, y1), (x0, y0)));
        };
        rect(&mut segments, -6.0, -7.0, 18.0, 7.0);
        // Blade footprint: a thin lens (airfoil-like) polygon.
        let n = 16;
        let mut pts = Vec::new();
        for i in 0..=n {
            let t = f64::from(i) / f64::from(n);
            pts.push((5.0 + 6.0 * t, 3.0 + 0.5 * (std::f64::consts::PI * t).sin()));
        }
        for i in (0..n).rev() {
            let t = f64::from(i) / f64::from(n);
            pts.push((5.0 + 6.0 * t, 3.0 - 0.2 * (std::f64::consts::PI * t).sin()));
        }
        for w in pts.windows(2) {
            segments.push((w[0], w[1]));
        }
        Self {
            segments,
            obstacles: Vec::new(),
        }
    }
}

fn ray_segment(o: (f64, f64), d: (f64, f64), a: (f64, f64), b: (f64, f64)) -> Option<f64> {
    let e = (b.0 - a.0, b.1 - a.1);
    let den = d.0 * e.1 - d.1 * e.0;
    if den.abs() < 1e-12 {
        return None;
    }
    let w = (a.0 - o.0, a.1 - o.1);
    let t = (w.0 * e.1 - w.1 * e.0) / den;
    let u = (w.0 * d.1 - w.1 * d.0) / den;
    (t > 0.0 && (0.0..=1.0).contains(&u)).then_some(t)
}

fn ray_circle(o: (f64, f64), d: (f64, f64), c: &Obstacle) -> Option<f64> {
    let f = (o.0 - c.x, o.1 - c.y);
    let b = f.0 * d.0 + f.1 * d.1;
    let cc = f.0 * f.0 + f.1 * f.1 - c.r * c.r;
    let disc = b * b - cc;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    let t1 = -b - s;
    let t2 = -b + s;
    if t1 > 0.0 {
        Some(t1)
    } else if t2 > 0.0 {
        Some(t2)
    } else {
        None
    }
}

impl Cell {
    /// Distance along a ray from `origin` at world angle `angle`, if a
    /// surface lies within `max_range`.
    pub fn ray(&self, origin: (f64, f64), angle: f64, max_range: f64) -> Option<f64> {
        let d = (angle.cos(), angle.sin());
        let mut best = f64::INFINITY;
        for (a, b) in &self.segments {
            if let Some(t) = ray_segment(origin, d, *a, *b) {
                best = best.min(t);
            }
        }
        for c in &self.obstacles {
            if let Some(t) = ray_circle(origin, d, c) {
                best = best.min(t);
            }
        }
        (best <= max_range).then_some(best)
    }

    /// Smallest distance between the base footprint (rectangle at `pose`)
    /// and any obstacle surface (negative: overlap). `None` without obstacles.
    pub fn obstacle_clearance(
        &self,
        pose: &Pose2,
        half_length: f64,
        half_width: f64,
    ) -> Option<f64> {
        self.obstacles
            .iter()
            .map(|o| {
                let (bx, by) = pose.base_from_world((o.x, o.y));
                let dx = (bx.abs() - half_length).max(0.0);
                let dy = (by.abs() - half_width).max(0.0);
                dx.hypot(dy) - o.r
            })
            .reduce(f64::min)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_walls_parts_and_obstacles() {
        let mut c = Cell::default();
        let r = c.ray((0.0, 0.0), 0.0, 30.0).unwrap();
        assert!((r - 18.0).abs() < 1e-9);
        c.obstacles.push(Obstacle {
            x: 3.0,
            y: 0.0,
            r: 0.5,
        });
        assert!((c.ray((0.0, 0.0), 0.0, 30.0).unwrap() - 2.5).abs() < 1e-9);
        assert!(c.ray((0.0, 0.0), 0.0, 2.0).is_none());
        // The part at (8, 3): looking up from (8, 0) hits its lower edge.
        let up = c
            .ray((8.0, 0.0), std::f64::consts::FRAC_PI_2, 30.0)
            .unwrap();
        assert!(up > 2.7 && up < 3.0, "{up}");
        let cl = c
            .obstacle_clearance(
                &Pose2 {
                    x: 1.0,
                    y: 0.0,
                    theta: 0.0,
                },
                0.5,
                0.35,
            )
            .unwrap();
        assert!((cl - 1.0).abs() < 1e-9);
    }
}
