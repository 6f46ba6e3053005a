//! Stage `loss`: alpha L_pr + beta L_3D, backward pass and Adam step (paper §3.4).
//!
//! Not implemented yet (issue #5). Its system stops the run cleanly, after every
//! earlier stage has finished and been saved; it writes no output and fakes none.

use bevy_ecs::schedule::Schedule;

use super::{NoConfig, Stage, add_not_implemented};

/// Config of `[loss]`: no keys until the stage is implemented.
pub type LossConfig = NoConfig;

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    add_not_implemented(schedule, Stage::Loss, "issue #5");
}
