//! Stage `metrics`: PSNR, SSIM and ATE every k steps, checkpoints every m steps.
//!
//! Not implemented yet (issue #6). Its system stops the run cleanly, after every
//! earlier stage has finished and been saved; it writes no output and fakes none.

use bevy_ecs::schedule::Schedule;

use super::{NoConfig, Stage, add_not_implemented};

/// Config of `[metrics]`: no keys until the stage is implemented.
pub type MetricsConfig = NoConfig;

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    add_not_implemented(schedule, Stage::Metrics, "issue #6");
}
