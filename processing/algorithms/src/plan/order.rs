//! Ordering: an open tour through stations (nearest neighbour from the
//! start, then 2-opt), and sweeps inside a station (nearest neighbour in
//! joint space, each sweep run in whichever direction starts nearer).
//!
//! ```
//! use mobiscan_algorithms::plan::order::open_tour;
//! let points = [[3.0, 0.0], [1.0, 0.0], [2.0, 0.0]];
//! assert_eq!(open_tour([0.0, 0.0], &points), vec![1, 2, 0]);
//! ```

/// Visiting order of `points` from `start` (no return): nearest neighbour,
/// improved by 2-opt until no reversal shortens it.
pub fn open_tour(start: [f64; 2], points: &[[f64; 2]]) -> Vec<usize> {
    let d = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let mut left: Vec<usize> = (0..points.len()).collect();
    let mut tour = Vec::with_capacity(points.len());
    let mut at = start;
    while !left.is_empty() {
        let (k, _) = left
            .iter()
            .enumerate()
            .map(|(k, &i)| (k, d(at, points[i])))
            .fold(
                (0, f64::INFINITY),
                |best, c| if c.1 < best.1 { c } else { best },
            );
        let i = left.swap_remove(k);
        tour.push(i);
        at = points[i];
    }
    // 2-opt on the open path start → tour[0] → … → tour[n-1].
    let pos = |tour: &[usize], k: usize| if k == 0 { start } else { points[tour[k - 1]] };
    let mut improved = true;
    while improved {
        improved = false;
        for i in 0..tour.len() {
            for j in i + 1..tour.len() {
                // Reverse tour[i..=j]: edges (i-1, i) and (j, j+1) change.
                let a = pos(&tour, i);
                let b = points[tour[i]];
                let c = points[tour[j]];
                let before = d(a, b) + tour.get(j + 1).map_or(0.0, |&n| d(c, points[n]));
                let after = d(a, c) + tour.get(j + 1).map_or(0.0, |&n| d(b, points[n]));
                if after + 1e-9 < before {
                    tour[i..=j].reverse();
                    improved = true;
                }
            }
        }
    }
    tour
}

/// Length of the open tour.
pub fn tour_length(start: [f64; 2], points: &[[f64; 2]], tour: &[usize]) -> f64 {
    let mut at = start;
    let mut total = 0.0;
    for &i in tour {
        total += (points[i][0] - at[0]).hypot(points[i][1] - at[1]);
        at = points[i];
    }
    total
}

/// Largest joint change, rad.
pub fn joint_distance(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    (0..6).map(|j| (a[j] - b[j]).abs()).fold(0.0, f64::max)
}

/// Order of sweeps given as (start, end) joints, from `home`: nearest
/// neighbour; `true` marks a sweep to run end to start.
pub fn order_sweeps(home: &[f64; 6], sweeps: &[([f64; 6], [f64; 6])]) -> Vec<(usize, bool)> {
    let mut left: Vec<usize> = (0..sweeps.len()).collect();
    let mut at = *home;
    let mut out = Vec::with_capacity(sweeps.len());
    while !left.is_empty() {
        let mut best = (0, false, f64::INFINITY);
        for (k, &i) in left.iter().enumerate() {
            let (s, e) = &sweeps[i];
            for (reversed, entry) in [(false, s), (true, e)] {
                let c = joint_distance(&at, entry);
                if c < best.2 {
                    best = (k, reversed, c);
                }
            }
        }
        let i = left.swap_remove(best.0);
        at = if best.1 { sweeps[i].0 } else { sweeps[i].1 };
        out.push((i, best.1));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_opt_untangles_a_crossing() {
        // Nearest neighbour from the origin zig-zags; 2-opt must not be longer.
        let pts = [
            [1.0, 1.0],
            [1.0, 0.0],
            [2.0, 1.0],
            [2.0, 0.0],
            [3.0, 1.0],
            [3.0, 0.0],
        ];
        let tour = open_tour([0.0, 0.0], &pts);
        let mut sorted = tour.clone();
        sorted.sort_unstable();
        assert_eq!(sorted, vec![0, 1, 2, 3, 4, 5]);
        let identity: Vec<usize> = (0..6).collect();
        assert!(
            tour_length([0.0, 0.0], &pts, &tour) <= tour_length([0.0, 0.0], &pts, &identity) + 1e-9
        );
    }

    #[test]
    fn sweeps_run_from_their_nearer_end() {
        let home = [0.0; 6];
        let sweeps = [(
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [0.1, 0.0, 0.0, 0.0, 0.0, 0.0],
        )];
        assert_eq!(order_sweeps(&home, &sweeps), vec![(0, true)]);
    }
}
