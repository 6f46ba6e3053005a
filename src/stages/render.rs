//! Stage `render`: CPU SIMD volume rendering, coarse then fine (paper §3.3).
//!
//! Not implemented yet (issue #5). Its system stops the run cleanly, after every
//! earlier stage has finished and been saved; it writes no output and fakes none.

use bevy_ecs::schedule::Schedule;

use super::{NoConfig, Stage, add_not_implemented};

/// Config of `[render]`: no keys until the stage is implemented.
pub type RenderConfig = NoConfig;

/// Adds the stage's system to `schedule` (the `TrainStep` schedule).
pub fn add_to(schedule: &mut Schedule) {
    add_not_implemented(schedule, Stage::Render, "issue #5");
}
