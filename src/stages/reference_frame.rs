//! Stage `reference_frame`: picks the paper's reference frame and checks coverage (paper §3.1).
//!
//! Not implemented yet (issue #3). Its system stops the run cleanly, after every
//! earlier stage has finished and been saved; it writes no output and fakes none.

use bevy_ecs::schedule::Schedule;

use super::{NoConfig, Stage, add_not_implemented};

/// Config of `[reference_frame]`: no keys until the stage is implemented.
pub type ReferenceFrameConfig = NoConfig;

/// Adds the stage's system to `schedule` (the `Preprocess` schedule).
pub fn add_to(schedule: &mut Schedule) {
    add_not_implemented(schedule, Stage::ReferenceFrame, "issue #3");
}
