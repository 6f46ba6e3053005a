//! The two schedules: eight stages in their sets, in order, with no ambiguities.

use bevy_ecs::world::World;
use sanerf::app::{preprocess_schedule, train_schedule};
use sanerf::channels::{LogTarget, McapLog, RunMetadata};
use sanerf::stages::ingest::IngestConfig;
use sanerf::stages::{RunPlan, RunStatus};

#[test]
fn schedules_build_without_ambiguities() {
    let mut world = World::new();
    world.insert_resource(IngestConfig::default());
    world.insert_resource(McapLog::new(LogTarget::Memory, RunMetadata::default()));
    world.insert_resource(RunPlan::default());
    world.insert_resource(RunStatus::default());
    for (mut schedule, systems) in [(preprocess_schedule(), 3), (train_schedule(), 6)] {
        // ambiguity_detection is LogLevel::Error, so an ambiguity fails the build.
        schedule
            .initialize(&mut world)
            .unwrap_or_else(|e| panic!("{:?}: {e}", schedule.label()));
        assert!(
            schedule.graph().conflicting_systems().is_empty(),
            "{:?} has ambiguities",
            schedule.label()
        );
        // One system per stage (pose_net has two: the epipolar polish, then the forward
        // pass), plus the sync points bevy inserts after `Commands`.
        let stages = schedule
            .systems()
            .unwrap()
            .filter(|(_, s)| {
                s.system_type() != std::any::TypeId::of::<bevy_ecs::schedule::ApplyDeferred>()
            })
            .count();
        assert_eq!(stages, systems, "{:?}", schedule.label());
    }
}
