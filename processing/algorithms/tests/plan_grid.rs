//! The environment model: obstacles seen by LiDAR scans land in the grid,
//! A* finds a way around them and refuses blocked or cut-off goals.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use mobiscan_algorithms::plan::grid::{CellState, GridError, OccupancyGrid};

/// Ranges a LiDAR at `origin` measures to a circle and the room's walls.
fn scan(
    origin: [f64; 2],
    circle: ([f64; 2], f64),
    room: ([f64; 2], [f64; 2]),
    beams: usize,
) -> Vec<f64> {
    (0..beams)
        .map(|i| {
            let a = -std::f64::consts::PI + i as f64 * std::f64::consts::TAU / beams as f64;
            let d = [a.cos(), a.sin()];
            let mut best = f64::INFINITY;
            // Walls.
            for (axis, value) in [
                (0, room.0[0]),
                (0, room.1[0]),
                (1, room.0[1]),
                (1, room.1[1]),
            ] {
                if d[axis].abs() > 1e-12 {
                    let t = (value - origin[axis]) / d[axis];
                    if t > 0.0 {
                        best = best.min(t);
                    }
                }
            }
            // The circle.
            let f = [origin[0] - circle.0[0], origin[1] - circle.0[1]];
            let b = f[0] * d[0] + f[1] * d[1];
            let disc = b * b - (f[0] * f[0] + f[1] * f[1] - circle.1 * circle.1);
            if disc >= 0.0 && -b - disc.sqrt() > 0.0 {
                best = best.min(-b - disc.sqrt());
            }
            best
        })
        .collect()
}

fn surveyed(circle: ([f64; 2], f64)) -> OccupancyGrid {
    let room = ([0.0, 0.0], [6.0, 4.0]);
    let mut grid = OccupancyGrid::new(room.0, room.1, 0.05).unwrap();
    let beams = 720;
    let inc = std::f64::consts::TAU / beams as f64;
    let origins = [
        [0.7, 0.7],
        [0.7, 3.3],
        [5.3, 0.7],
        [5.3, 3.3],
        [3.0, 0.5],
        [3.0, 3.5],
    ];
    // The LiDAR stands in free space only.
    let outside = |o: &[f64; 2]| (o[0] - circle.0[0]).hypot(o[1] - circle.0[1]) > circle.1;
    for origin in origins.into_iter().filter(outside) {
        let ranges = scan(origin, circle, room, beams);
        grid.integrate_scan(
            [origin[0], origin[1], 0.0],
            -std::f64::consts::PI,
            inc,
            20.0,
            &ranges,
        );
    }
    grid.finish(0.0);
    grid
}

#[test]
fn scans_build_the_obstacle_and_free_space() {
    let grid = surveyed(([3.0, 2.0], 0.6));
    assert_eq!(grid.state([1.5, 2.0]), CellState::Free);
    assert_eq!(grid.state([3.0 - 0.6 + 0.01, 2.0]), CellState::Occupied);
    // The obstacle's inside is never seen.
    assert_eq!(grid.state([3.0, 2.0]), CellState::Unknown);
    let (free, occupied, _, _) = grid.counts();
    assert!(free > 5000 && occupied > 100, "{free} {occupied}");
}

#[test]
fn astar_goes_around_an_obstacle() {
    let grid = surveyed(([3.0, 2.0], 0.6));
    let radius = 0.35;
    let path = grid.find_path([1.0, 2.0], [5.0, 2.0], radius).unwrap();
    assert_eq!(path.first(), Some(&[1.0, 2.0]));
    assert_eq!(path.last(), Some(&[5.0, 2.0]));
    assert!(grid.path_is_clear(&path, radius));
    // It bends: a straight line would cross the obstacle.
    assert!(!grid.segment_is_clear([1.0, 2.0], [5.0, 2.0], radius));
    let length: f64 = path
        .windows(2)
        .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
        .sum();
    assert!(length > 4.0 && length < 6.0, "{length}");
    // Shortcutting leaves few waypoints, each segment checked.
    assert!(path.len() <= 6, "{path:?}");
    for w in path.windows(2) {
        for k in 0..=20 {
            let t = f64::from(k) / 20.0;
            let p = [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
            assert!(
                (p[0] - 3.0).hypot(p[1] - 2.0) >= 0.6 + radius - 0.05,
                "{p:?}"
            );
        }
    }
}

#[test]
fn astar_refuses_a_blocked_goal_and_a_cut_off_one() {
    let grid = surveyed(([3.0, 2.0], 0.6));
    let err = grid.find_path([1.0, 2.0], [3.0, 2.0], 0.35).unwrap_err();
    assert!(matches!(err, GridError::GoalBlocked { .. }), "{err}");
    // A wall across the room (a huge circle) cuts the goal off.
    let grid = surveyed(([3.0, 2.0], 2.1));
    let err = grid.find_path([0.5, 2.0], [5.5, 2.0], 0.3).unwrap_err();
    assert!(
        matches!(
            err,
            GridError::NoPath { .. } | GridError::GoalBlocked { .. }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("5.50"), "{err}");
}
