//! What the five `TrainStep` stages share: the training state, the setup derived from the
//! preprocessing stages, the training segment's log, and the step budget. The runner builds
//! them once before the first step ([`prepare`]) and closes the log after the last.

use bevy_ecs::prelude::Resource;
use bevy_ecs::world::World;

use super::ingest::{Images, Intrinsics, Split};
use super::reference_frame::ReferenceFrame;
use super::render::RenderConfig;
use super::sift_triplets::{Features, Triplets};
use super::{PipelineError, Stage};
use crate::channels::{McapLog, StageWriter};
use crate::rng::SplitMix64;
use crate::train::rays::{ImageF32, Space};
use crate::train::state::{Setup, TrainState, TripletView};

/// The training state (parameters, optimiser, RNG, step).
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct Trainer(pub TrainState);

/// What training reads.
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct TrainSetup {
    /// Images, cameras, triplets, the reference.
    pub setup: Setup,
    /// Sample range along rays: `[0, 1]` in NDC, else the configured bounds.
    pub t_range: (f32, f32),
}

/// The open training segment (`03_train.segNNN.mcap`).
#[derive(Resource, Debug)]
pub struct TrainLog(pub Option<StageWriter>);

impl TrainLog {
    /// The writer; an error when the segment is closed.
    pub fn writer(&mut self) -> Result<&mut StageWriter, PipelineError> {
        self.0.as_mut().ok_or(PipelineError::Train {
            why: "the training segment is closed".into(),
        })
    }
}

/// The last step of this run (`run.steps - 1`).
#[derive(Resource, Debug, Clone, Copy, PartialEq, Eq)]
pub struct LastStep(pub u64);

/// When, and at which step, the current rays/s window began.
#[derive(Resource, Debug, Clone, Copy, PartialEq)]
pub struct TrainClock {
    /// Start of the window.
    pub since: std::time::Instant,
    /// First step of the window.
    pub step: u64,
}

/// What a checkpoint must match to be resumed: the preprocessing stages, the fields' and
/// pose net's shapes and the seed. Learning rates and loss weights may change on resume
/// (e.g. a lower rate after a divergence).
#[derive(Resource, Debug, Clone, PartialEq, Eq)]
pub struct CheckpointHash(pub String);

/// A one-line summary of the latest figures, for the progress bar.
#[derive(Resource, Debug, Clone, Default, PartialEq)]
pub struct Progress(pub String);

/// Builds [`TrainSetup`] from the preprocessing stages' resources.
///
/// # Errors
/// [`PipelineError::Train`] when no triplet of three training views exists.
pub fn build_setup(
    world: &World,
    ndc: bool,
    near: f32,
    far: f32,
) -> Result<TrainSetup, PipelineError> {
    let images = world.resource::<Images>();
    let cams = world.resource::<Intrinsics>();
    let split = world.resource::<Split>();
    let features = world.resource::<Features>();
    let triplets = world.resource::<Triplets>();
    let reference = world.resource::<ReferenceFrame>();
    let min = world
        .get_resource::<super::reference_frame::ReferenceFrameConfig>()
        .map_or(3, |c| c.min_correspondences);
    let r = reference.index();
    let hops = &reference.0.hops;
    let n = images.0.len();
    let hop = |k: u32| hops.get(k as usize).copied().unwrap_or(-1);
    let view = |t: &super::sift_triplets::Triplet| {
        let frames = [t.anchor as usize, t.i as usize, t.j as usize];
        let pix = |f: usize, k: u32| {
            let kp = &features.0[f].keypoints[k as usize];
            [kp.x, kp.y]
        };
        TripletView {
            frames,
            correspondences: t
                .correspondences
                .iter()
                .map(|c| {
                    [
                        pix(frames[0], c[0]),
                        pix(frames[1], c[1]),
                        pix(frames[2], c[2]),
                    ]
                })
                .collect(),
        }
    };
    let mut usable: Vec<&super::sift_triplets::Triplet> = triplets
        .0
        .iter()
        .filter(|t| t.correspondences.len() > min && hop(t.anchor) >= 0)
        .filter(|t| [t.anchor, t.i, t.j].iter().all(|&k| (k as usize) < n))
        .collect();
    usable.sort_by_key(|t| (hop(t.anchor), t.anchor, t.i, t.j));
    // Training uses the triplets that pose a frame from an anchor one hop nearer the
    // reference (all of the reference's own triplets): a triplet between two frames of the
    // same hop would train on an anchor pose that is itself still being learned.
    let train: Vec<usize> = (0..usable.len())
        .filter(|&k| {
            let t = usable[k];
            let training = [t.anchor, t.i, t.j]
                .iter()
                .all(|&f| !split.is_test[f as usize]);
            training && hop(t.i).max(hop(t.j)) == hop(t.anchor) + 1
        })
        .collect();
    if train.is_empty() {
        return Err(PipelineError::Train {
            why: format!(
                "no triplet of three training views (more than {min} correspondences) is reached from reference frame {r}; add overlapping images"
            ),
        });
    }
    // Each frame's pose: the first usable triplet (fewest anchor hops) that contains it.
    let mut order: Vec<(usize, usize)> = Vec::new();
    let mut placed = vec![false; n];
    placed[r] = true;
    for (k, t) in usable.iter().enumerate() {
        for f in [t.i as usize, t.j as usize] {
            if !placed[f] && placed[t.anchor as usize] {
                placed[f] = true;
                order.push((f, k));
            }
        }
    }
    let data: Vec<ImageF32> = images
        .0
        .iter()
        .map(|i| ImageF32::from_rgb8(i.width as usize, i.height as usize, &i.rgb))
        .collect();
    let c = &cams.0[r];
    let space = if ndc {
        Space::ndc(c, near)
    } else {
        Space::Metric
    };
    Ok(TrainSetup {
        setup: Setup {
            images: data,
            cameras: cams.0.clone(),
            reference: r,
            is_test: split.is_test.clone(),
            triplets: usable.iter().map(|t| view(t)).collect(),
            train,
            pose_order: order,
            space,
        },
        t_range: if ndc { (0.0, 1.0) } else { (near, far) },
    })
}

/// A fresh training state from the config and seed.
pub fn fresh_state(
    frames: usize,
    seed: u64,
    render: &RenderConfig,
    pose_net: (crate::nn::pose_net::Init, crate::nn::adam::AdamConfig),
    field_adam: crate::nn::adam::AdamConfig,
) -> TrainState {
    let mut rng = SplitMix64::new(seed ^ 0xf1e1d);
    let mut uniform = || rng.unit();
    let cfg = render.field_config();
    let first = if render.proposal {
        render.proposal_config()
    } else {
        cfg
    };
    let coarse = crate::nn::field::Field::new(first, &mut uniform);
    let fine = render
        .separate_fine_field()
        .then(|| crate::nn::field::Field::new(cfg, &mut uniform));
    TrainState::new(frames, seed, (coarse, fine), pose_net, field_adam)
}

/// Inserts the shared training resources and opens segment `segment` of the training log.
///
/// # Errors
/// When the log cannot be opened.
pub fn insert(
    world: &mut World,
    setup: TrainSetup,
    state: TrainState,
    segment: usize,
    last_step: u64,
    hash: String,
) -> Result<(), PipelineError> {
    let state_step = state.step;
    let w = world
        .resource::<McapLog>()
        .begin_file(Stage::Loss, &format!("03_train.seg{segment:03}.mcap"))?;
    world.insert_resource(setup);
    world.insert_resource(Trainer(state));
    world.insert_resource(TrainLog(Some(w)));
    world.insert_resource(LastStep(last_step));
    world.insert_resource(Progress::default());
    world.insert_resource(CheckpointHash(hash));
    world.insert_resource(TrainClock {
        since: std::time::Instant::now(),
        step: state_step,
    });
    Ok(())
}
