//! Builds the `World` and the two schedules; nothing else.

use bevy_ecs::prelude::{IntoScheduleConfigs, Resource};
use bevy_ecs::schedule::{
    LogLevel, Schedule, ScheduleBuildSettings, ScheduleLabel, SingleThreadedExecutor,
};
use bevy_ecs::world::World;

use crate::channels::McapLog;
use crate::config::Pipeline;
use crate::stages::{self, RunPlan, RunStatus, Stage};

/// Runs once: ingest → sift_triplets → reference_frame.
#[derive(ScheduleLabel, Debug, Clone, PartialEq, Eq, Hash)]
pub struct Preprocess;

/// Runs once per training step: pose_net → ray_batch → render → loss → metrics.
#[derive(ScheduleLabel, Debug, Clone, PartialEq, Eq, Hash)]
pub struct TrainStep;

/// The current training step.
#[derive(Resource, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Step(pub u64);

/// The run's seed (never a thread-local RNG in a stage).
#[derive(Resource, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Seed(pub u64);

fn schedule(label: impl ScheduleLabel) -> Schedule {
    let mut s = Schedule::new(label);
    s.set_executor(SingleThreadedExecutor::new());
    s.set_build_settings(ScheduleBuildSettings {
        ambiguity_detection: LogLevel::Error,
        ..Default::default()
    });
    s
}

/// The `Preprocess` schedule with its three stages, chained.
pub fn preprocess_schedule() -> Schedule {
    let mut s = schedule(Preprocess);
    s.configure_sets((Stage::Ingest, Stage::SiftTriplets, Stage::ReferenceFrame).chain());
    stages::ingest::add_to(&mut s);
    stages::sift_triplets::add_to(&mut s);
    stages::reference_frame::add_to(&mut s);
    s
}

/// The `TrainStep` schedule with its five stages, chained.
pub fn train_schedule() -> Schedule {
    let mut s = schedule(TrainStep);
    s.configure_sets(
        (
            Stage::PoseNet,
            Stage::RayBatch,
            Stage::Render,
            Stage::Loss,
            Stage::Metrics,
        )
            .chain(),
    );
    stages::pose_net::add_to(&mut s);
    stages::ray_batch::add_to(&mut s);
    stages::render::add_to(&mut s);
    stages::loss::add_to(&mut s);
    stages::metrics::add_to(&mut s);
    s
}

/// A world holding the pipeline's config sections, the log, the plan and both schedules.
pub fn build_world(pipeline: &Pipeline, log: McapLog, plan: RunPlan) -> World {
    let mut world = World::new();
    let f = &pipeline.file;
    world.insert_resource(f.ingest.clone());
    world.insert_resource(f.sift_triplets.clone());
    world.insert_resource(f.reference_frame.clone());
    world.insert_resource(f.pose_net.clone());
    world.insert_resource(f.ray_batch.clone());
    world.insert_resource(f.render.clone());
    world.insert_resource(f.loss.clone());
    world.insert_resource(f.metrics.clone());
    world.insert_resource(Seed(f.run.seed));
    world.insert_resource(Step(0));
    world.insert_resource(log);
    world.insert_resource(plan);
    world.insert_resource(RunStatus::default());
    world.add_schedule(preprocess_schedule());
    world.add_schedule(train_schedule());
    world
}
