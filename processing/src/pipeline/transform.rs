//! The transform stage (one of several workers): each frame's kept points
//! from the scanner frame to the world, as voxel-keyed points seen from
//! the scanner (`point_in_world = world_from_scanner · point_in_scanner`),
//! into a buffer from the pool. The frame's source memory (a live
//! shared-memory sample) is released as soon as that is done. It also picks
//! the ends of the kept line, the probes of the pose check, and hands a
//! thinned copy of the world points to the live view's [`WorldTap`].

use std::sync::atomic::Ordering;
use std::time::Instant;

use crossbeam::channel::{Receiver, Sender};
use mobiscan_shared::frame::flags;
use nalgebra::{Point3, Vector3};

use super::filter::KeepMask;
use super::pose_check::ArmPose;
use super::stats::PipelineStats;
use super::tap::{self, WorldTap};
use super::voxel::VoxelPoint;
use super::{Filtered, FrameData, Transformed, elapsed_ns};

/// Runs until `input` or `output` closes. `buffers` lends the output point
/// buffers, `masks` takes the filter's masks back; `tap` (when there) gets
/// every frame's world points, thinned, without waiting.
pub(super) fn run<F: FrameData>(
    input: &Receiver<Filtered<F>>,
    buffers: &Receiver<Vec<VoxelPoint>>,
    masks: &Sender<Box<KeepMask>>,
    output: &Sender<Transformed>,
    voxel_m: f64,
    tap: Option<&WorldTap>,
    stats: &PipelineStats,
) {
    for Filtered {
        frame,
        seq,
        station,
        keep,
    } in input
    {
        let Ok(mut out) = buffers.recv() else { break };
        let t = Instant::now();
        out.clear();
        let h = *frame.header();
        let world_from_scanner = h.world_from_scanner.to_isometry();
        let scanner_in_world = world_from_scanner.translation.vector;
        let scanner_in_world = [scanner_in_world.x, scanner_in_world.y, scanner_in_world.z];
        let points = frame.points();
        let mut out_of_map = 0u64;
        // The two ends of the kept line, for the pose check.
        let mut ends: Option<[Vector3<f64>; 2]> = None;
        let mut tapped = tap.and_then(WorldTap::take);
        let tap_stride = tap::stride(keep.count());
        for (n, i) in keep.iter().enumerate() {
            let Some(p) = points.get(i) else { break };
            let [x, y, z] = p.point_in_scanner.map(f64::from);
            let here = Vector3::new(x, y, z);
            let e = ends.get_or_insert([here, here]);
            if x < e[0].x {
                e[0] = here;
            }
            if x > e[1].x {
                e[1] = here;
            }
            let point_in_world = world_from_scanner * Point3::new(x, y, z);
            let point_in_world = [point_in_world.x, point_in_world.y, point_in_world.z];
            if let Some(t) = tapped.as_mut().filter(|_| n % tap_stride == 0) {
                // At most TAP_POINTS by the stride.
                #[allow(clippy::cast_possible_truncation)]
                let _ = t.points_in_world.push(point_in_world.map(|v| v as f32));
            }
            match VoxelPoint::try_from_world(point_in_world, voxel_m, p.intensity) {
                Some(v) => out.push(v.seen_from(point_in_world, scanner_in_world)),
                None => out_of_map += 1,
            }
        }
        // Done with the source memory: release the sample
        // before anything else can wait.
        drop(frame);
        let _ = masks.try_send(keep);
        if let (Some(tap), Some(mut t)) = (tap, tapped) {
            t.header = h;
            t.validated = true;
            tap.send(t);
        }
        stats
            .points_out_of_map
            .fetch_add(out_of_map, Ordering::Relaxed);
        stats.transform.done(elapsed_ns(t));
        if output
            .send(Transformed {
                frame_id: h.frame_id,
                seq,
                station,
                host_time_ns: h.host_time_ns,
                points: out,
                arm: ends
                    .filter(|_| h.flags & flags::ARM_POSE != 0)
                    .map(|probes_in_scanner| ArmPose {
                        world_from_scanner,
                        base_from_scanner: h.base_from_scanner.to_isometry(),
                        probes_in_scanner,
                    }),
            })
            .is_err()
        {
            break;
        }
        stats.accumulate.note_depth(output.len());
    }
}
