//! Executing a scan plan (`rt-control run --plan PLAN.yaml`): the plan's
//! stations, base paths and arm sweeps become the controller's mission
//! steps, and each step gets the tag its scanner frames carry.
//!
//! rt-control executes plans, it never plans (`processing plan` writes
//! them). Per station: the base path, a settle wait, then per sweep a joint
//! move to its start, the Cartesian line with the scanner on, and the arm
//! back home before the base drives on ([`Plan::to_steps`]). Frames exposed
//! during a sweep's line are tagged with the station id (so processing can
//! keep one cloud per station); frames outside sweeps are not published at
//! all, as a real line scanner's laser is off between sweeps.
//!
//! ```
//! use mobiscan_rt_control::plan_exec::PlanProgram;
//! use mobiscan_shared::frame::NO_STEP;
//! use mobiscan_shared::plan::Plan;
//! let plan = Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap();
//! let program = PlanProgram::try_from_plan(&plan).unwrap();
//! // Two stations, one sweep each: only the two lines scan.
//! let scanning: Vec<u32> = program.frame_tags().iter().copied().filter(|t| *t != NO_STEP).collect();
//! assert_eq!(scanning, vec![0, 1]);
//! assert_eq!(program.initial_pose().x, 0.0);
//! ```

use mobiscan_shared::frame::NO_STEP;
use mobiscan_shared::mobile::Pose2;
use mobiscan_shared::plan::{Plan, PlanStep};

use crate::controller::{MAX_STEPS, Step};

/// A plan turned into controller steps.
#[derive(Debug, Clone)]
pub struct PlanProgram {
    steps: Vec<Step>,
    /// Per step: the station id its frames carry, [`NO_STEP`] when the
    /// scanner is off.
    frame_tags: Vec<u32>,
    initial_pose: Pose2,
}

/// The plan does not fit the controller.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum PlanProgramError {
    /// More steps than the controller holds.
    #[error(
        "the plan needs {needed} mission steps; rt-control runs at most {MAX_STEPS} (split the mission or plan fewer, longer sweeps)"
    )]
    TooManySteps {
        /// Steps the plan needs.
        needed: usize,
    },
    /// A sweep without its line.
    #[error("station {station}: a scanner-on without a sweep line after it")]
    SweepWithoutLine {
        /// The station.
        station: usize,
    },
}

impl PlanProgram {
    /// Converts a (validated) plan.
    ///
    /// # Errors
    /// [`PlanProgramError`] when the plan does not fit.
    pub fn try_from_plan(plan: &Plan) -> Result<Self, PlanProgramError> {
        let plan_steps = plan.to_steps();
        let needed = plan_steps.iter().filter(|s| s.is_controller_step()).count();
        if needed > MAX_STEPS {
            return Err(PlanProgramError::TooManySteps { needed });
        }
        let mut steps = Vec::with_capacity(needed);
        let mut frame_tags = Vec::with_capacity(needed);
        let mut station = 0usize;
        let mut scanner_on = false;
        let mut push = |step: Step, tag: u32| {
            steps.push(step);
            frame_tags.push(tag);
        };
        for s in plan_steps {
            match s {
                PlanStep::StationStart(id) | PlanStep::StationEnd(id) => station = id,
                PlanStep::ScannerOn => scanner_on = true,
                PlanStep::ScannerOff => scanner_on = false,
                PlanStep::Base { x, y, theta } => push(Step::Base(Pose2 { x, y, theta }), NO_STEP),
                PlanStep::Wait(s) => push(Step::Wait(s), NO_STEP),
                PlanStep::ArmJoints(q) => {
                    if scanner_on {
                        return Err(PlanProgramError::SweepWithoutLine { station });
                    }
                    push(Step::ArmJoints(q), NO_STEP);
                }
                PlanStep::ArmLine(p) => {
                    let tag = if scanner_on {
                        u32::try_from(station).unwrap_or(NO_STEP - 1)
                    } else {
                        NO_STEP
                    };
                    push(Step::ArmLine(p), tag);
                }
            }
        }
        let [x, y, theta] = plan.start;
        Ok(Self {
            steps,
            frame_tags,
            initial_pose: Pose2 { x, y, theta },
        })
    }

    /// The controller's mission steps.
    pub fn steps(&self) -> &[Step] {
        &self.steps
    }

    /// Per step, the tag its frames carry ([`NO_STEP`]: scanner off).
    pub fn frame_tags(&self) -> &[u32] {
        &self.frame_tags
    }

    /// Where the plan starts (`world_from_base`).
    pub fn initial_pose(&self) -> Pose2 {
        self.initial_pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sweeps_tag_their_lines_with_the_station_and_nothing_else_scans() {
        let plan = Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap();
        let program = PlanProgram::try_from_plan(&plan).unwrap();
        assert_eq!(program.steps().len(), program.frame_tags().len());
        for (step, tag) in program.steps().iter().zip(program.frame_tags()) {
            match step {
                Step::ArmLine(_) => assert_ne!(*tag, NO_STEP),
                _ => assert_eq!(*tag, NO_STEP, "{step:?} must not scan"),
            }
        }
        // The first step drives towards the first station.
        assert!(matches!(program.steps()[0], Step::Base(_)));
    }

    /// Thousands of steps (a 20 m blade): the old 255-step cap refused
    /// a 1.6 m panel's 258.
    #[test]
    fn a_plan_of_thousands_of_steps_runs() {
        let mut plan = Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap();
        let sweep = plan.stations[0].sweeps[0].clone();
        plan.stations[0].sweeps = vec![sweep; 3000];
        let program = PlanProgram::try_from_plan(&plan).unwrap();
        assert!(program.steps().len() > 6000, "{}", program.steps().len());
        assert_eq!(program.steps().len(), plan.controller_steps());
        assert_eq!(program.frame_tags().len(), program.steps().len());
    }

    #[test]
    fn a_plan_longer_than_the_controller_holds_is_refused_before_anything_moves() {
        let mut plan = Plan::from_yaml_str(Plan::EXAMPLE_YAML, "example").unwrap();
        let station = plan.stations[0].clone();
        let sweep = station.sweeps[0].clone();
        // Two steps a sweep: one more sweep than half the bound.
        plan.stations[0].sweeps = vec![sweep; MAX_STEPS / 2 + 1];
        let err = PlanProgram::try_from_plan(&plan).unwrap_err();
        assert!(
            matches!(err, PlanProgramError::TooManySteps { needed } if needed > MAX_STEPS),
            "{err}"
        );
    }
}
