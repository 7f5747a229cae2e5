//! What the control cycle tells the scanner thread about the mission: the
//! tag the frames received from now on carry (a plan's station id, or the
//! mission step), whether the scanner is "off" between a plan's sweeps, and
//! whether the mission is over.
//!
//! This is control state, not a receiver counter: the cycle writes it (a
//! relaxed atomic store per event it raises, [`FrameTags::on_event`]) and
//! the scanner thread reads it once per frame ([`FrameTags::for_new_frame`]).
//!
//! ```
//! use mobiscan_rt_control::report::Event;
//! use mobiscan_rt_control::sensors::frame_tags::{FrameTag, FrameTags};
//! let tags = FrameTags::new();
//! tags.set_plan(vec![7, mobiscan_shared::frame::NO_STEP].into());
//! assert_eq!(tags.for_new_frame(), FrameTag::ScannerOff);
//! tags.on_event(&Event::StepStarted(0));
//! assert_eq!(tags.for_new_frame(), FrameTag::Tagged(7));
//! tags.on_event(&Event::Milestone("mission complete", 0));
//! assert_eq!(tags.for_new_frame(), FrameTag::MissionOver);
//! ```

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use mobiscan_shared::frame::NO_STEP;

use crate::report::Event;

/// The mission state frames are tagged with (written by the cycle, read
/// by the scanner thread).
#[derive(Debug)]
pub struct FrameTags {
    /// The tag of frames received now ([`NO_STEP`] outside steps).
    step: AtomicU32,
    /// Set when the mission completed (before its event goes out): later
    /// profiles are not part of it and are not published, so a serve that
    /// starts the next mission never gets this one's tail.
    mission_over: AtomicBool,
    /// With a plan: each step's frame tag (station id, or [`NO_STEP`] while
    /// the scanner is off). Set once, before the first cycle.
    plan: OnceLock<Box<[u32]>>,
}

/// How a frame received now is to be treated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameTag {
    /// Part of the mission, tagged with this step or station
    /// ([`NO_STEP`] outside any step of a mission without a plan).
    Tagged(u32),
    /// A plan's scanner is off (between sweeps): not published.
    ScannerOff,
    /// The mission is over: not published.
    MissionOver,
}

impl Default for FrameTags {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameTags {
    /// Outside any step, no plan, mission running.
    pub fn new() -> Self {
        Self {
            step: AtomicU32::new(NO_STEP),
            mission_over: AtomicBool::new(false),
            plan: OnceLock::new(),
        }
    }

    /// Tags frames by the plan's stations (`tags[step]`); frames of a step
    /// whose tag is [`NO_STEP`] are "scanner off". Only the first call has
    /// an effect (the plan is fixed before the first cycle).
    pub fn set_plan(&self, tags: Box<[u32]>) {
        let _ = self.plan.set(tags);
    }

    /// Follows one event the cycle raised. Called before the event is
    /// published, so no frame accepted after "mission complete" belongs to
    /// the mission.
    pub fn on_event(&self, e: &Event) {
        match *e {
            Event::StepStarted(i) => {
                // A plan tags frames with the station (or switches the
                // scanner off); plain steps tag them with the step.
                let tag = self
                    .plan
                    .get()
                    .map_or(i, |tags| tags.get(i as usize).copied().unwrap_or(NO_STEP));
                self.step.store(tag, Ordering::Relaxed);
            }
            Event::StepDone(_) => self.step.store(NO_STEP, Ordering::Relaxed),
            Event::Milestone("mission complete", _) => {
                self.mission_over.store(true, Ordering::Release);
            }
            _ => {}
        }
    }

    /// How a frame received now is to be treated.
    pub fn for_new_frame(&self) -> FrameTag {
        let step = self.step.load(Ordering::Relaxed);
        // The scanner-off test comes first: it is the common case between
        // sweeps, and a frame then is neither part of the mission nor "late".
        if self.plan.get().is_some() && step == NO_STEP {
            FrameTag::ScannerOff
        } else if self.mission_over() {
            FrameTag::MissionOver
        } else {
            FrameTag::Tagged(step)
        }
    }

    /// Whether the mission has completed.
    pub fn mission_over(&self) -> bool {
        self.mission_over.load(Ordering::Acquire)
    }
}
