//! Stage `reference_frame`: picks the paper's reference frame, "the image with the
//! most matched images and correspondences", whose camera frame becomes the world
//! frame (paper §3.1), and checks that usable triplets reach every frame.
//!
//! - Reads: [`PairMatches`], [`Triplets`], [`Images`] (for duplicates), the `[reference_frame]` config.
//! - Writes: [`ReferenceFrame`].
//! - Topic: `/reference_frame/selection` (sanerf.ReferenceSelection).
//! - Rule (DESIGN.md §5): a pair is matched, and a triplet usable, with more than
//!   `min_correspondences` (3) verified correspondences. Candidates rank by the frames
//!   their usable triplets cover, then matched images, then correspondences, then the
//!   lower index. Frames no usable triplet reaches from the reference (through anchors
//!   it reaches) are an error unless `allow_uncovered`; they are never dropped silently.

use std::collections::VecDeque;
use std::path::Path;

use bevy_ecs::prelude::{
    Commands, IntoScheduleConfigs, IntoSystem, Res, ResMut, Resource, not, resource_exists,
};
use bevy_ecs::schedule::Schedule;
use prost::Message as _;
use serde::{Deserialize, Serialize};

use super::ingest::Images;
use super::sift_triplets::{PairMatches, Triplets, duplicates};
use super::{PipelineError, Stage, record_outcome, stage_enabled};
use crate::channels::proto::{ReferenceCandidate, ReferenceSelection};
use crate::channels::{McapLog, StageRecord};

/// The selection topic.
pub const SELECTION_TOPIC: &str = "/reference_frame/selection";

/// Config of `[reference_frame]`.
#[derive(Resource, Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ReferenceFrameConfig {
    /// A pair is matched, and a triplet usable, with more than this many correspondences (paper: 3).
    pub min_correspondences: usize,
    /// Warn instead of failing when some frames are not covered.
    pub allow_uncovered: bool,
}

impl Default for ReferenceFrameConfig {
    fn default() -> Self {
        Self {
            min_correspondences: 3,
            allow_uncovered: false,
        }
    }
}

/// Errors of the stage.
#[derive(Debug, thiserror::Error)]
pub enum ReferenceFrameError {
    /// No image has a usable triplet.
    #[error(
        "no usable triplet: no image shares more than {min} verified correspondences with two others (textureless or non-overlapping images?)"
    )]
    NoTriplets {
        /// The threshold.
        min: usize,
    },
    /// Some frames are not reached.
    #[error(
        "frames {uncovered:?} are not covered by any usable triplet reached from the reference frame {reference}; set reference_frame.allow_uncovered = true to continue without them"
    )]
    Uncovered {
        /// The reference.
        reference: u32,
        /// The frames.
        uncovered: Vec<u32>,
    },
}

/// The reference frame and the coverage report, as logged.
#[derive(Resource, Debug, Clone, PartialEq)]
pub struct ReferenceFrame(pub ReferenceSelection);

impl ReferenceFrame {
    /// The reference frame's index.
    pub fn index(&self) -> usize {
        self.0.reference as usize
    }
}

/// The paper's reference frame and the coverage of every frame.
///
/// # Errors
/// [`ReferenceFrameError`] when no triplet is usable, or frames are uncovered and that is not allowed.
pub fn select_reference_frame(
    n: usize,
    pairs: &PairMatches,
    triplets: &Triplets,
    duplicate_of: &[Option<usize>],
    cfg: &ReferenceFrameConfig,
) -> Result<ReferenceFrame, ReferenceFrameError> {
    let min = cfg.min_correspondences;
    let mut candidates: Vec<ReferenceCandidate> = (0..n)
        .map(|k| ReferenceCandidate {
            index: k as u32,
            ..ReferenceCandidate::default()
        })
        .collect();
    // Indices out of range (a damaged restored file) are ignored, never indexed.
    let in_range = |k: u32| (k as usize) < n;
    for p in pairs
        .pairs
        .iter()
        .filter(|p| in_range(p.i) && in_range(p.j))
    {
        let v = p.inliers();
        for k in [p.i, p.j] {
            let c = &mut candidates[k as usize];
            c.correspondences += v as u64;
            if v > min {
                c.matched_images += 1;
            }
        }
    }
    let usable: Vec<_> = triplets
        .0
        .iter()
        .filter(|t| t.correspondences.len() > min && [t.anchor, t.i, t.j].into_iter().all(in_range))
        .collect();
    let mut covers = vec![vec![false; n]; n];
    for t in &usable {
        for k in [t.anchor, t.i, t.j] {
            covers[t.anchor as usize][k as usize] = true;
        }
    }
    for (k, c) in candidates.iter_mut().enumerate() {
        c.covered_frames = covers[k].iter().filter(|&&b| b).count() as u32;
    }
    let best = candidates
        .iter()
        .max_by(|a, b| {
            (
                a.covered_frames,
                a.matched_images,
                a.correspondences,
                std::cmp::Reverse(a.index),
            )
                .cmp(&(
                    b.covered_frames,
                    b.matched_images,
                    b.correspondences,
                    std::cmp::Reverse(b.index),
                ))
        })
        .filter(|c| c.covered_frames > 0);
    let Some(best) = best else {
        return Err(ReferenceFrameError::NoTriplets { min });
    };
    let reference = best.index;
    // Hops: breadth-first from the reference; a reached anchor reaches its triplets' frames.
    let mut hops = vec![-1i32; n];
    hops[reference as usize] = 0;
    let mut queue = VecDeque::from([reference as usize]);
    while let Some(a) = queue.pop_front() {
        for t in usable.iter().filter(|t| t.anchor as usize == a) {
            for k in [t.i as usize, t.j as usize] {
                if hops[k] < 0 {
                    hops[k] = hops[a] + 1;
                    queue.push_back(k);
                }
            }
        }
    }
    let uncovered: Vec<u32> = (0..n).filter(|&k| hops[k] < 0).map(|k| k as u32).collect();
    if !uncovered.is_empty() && !cfg.allow_uncovered {
        return Err(ReferenceFrameError::Uncovered {
            reference,
            uncovered,
        });
    }
    Ok(ReferenceFrame(ReferenceSelection {
        step: 0,
        reference,
        candidates,
        hops,
        uncovered,
        duplicate_of: duplicate_of
            .iter()
            .map(|d| d.map_or(-1, |k| k as i32))
            .collect(),
    }))
}

/// Rebuilds the stage's output from its complete stage file.
///
/// # Errors
/// [`PipelineError::Restore`] when the selection is missing or malformed.
pub fn restore(record: &StageRecord, path: &Path) -> Result<ReferenceFrame, PipelineError> {
    let bad = |why: String| PipelineError::Restore {
        path: path.display().to_string(),
        stage: Stage::ReferenceFrame,
        why,
    };
    let m = record
        .on(SELECTION_TOPIC)
        .next()
        .ok_or_else(|| bad("no selection".into()))?;
    let s = ReferenceSelection::decode(m.data.as_slice()).map_err(|e| bad(e.to_string()))?;
    Ok(ReferenceFrame(s))
}

fn reference_frame_system(
    mut commands: Commands,
    cfg: Res<ReferenceFrameConfig>,
    images: Res<Images>,
    pairs: Res<PairMatches>,
    triplets: Res<Triplets>,
    mut log: ResMut<McapLog>,
) -> Result<(), PipelineError> {
    // Opened first, so that the stage's time (/pipeline/stage_secs) covers its work.
    let mut w = log.begin(Stage::ReferenceFrame)?;
    let dup = duplicates(&images);
    for (k, d) in dup.iter().enumerate() {
        if let Some(first) = d {
            log::warn!(
                "reference_frame: image {k} repeats image {first} pixel for pixel; their pair is not used"
            );
        }
    }
    let frame = select_reference_frame(images.0.len(), &pairs, &triplets, &dup, &cfg)?;
    let s = &frame.0;
    let c = &s.candidates[s.reference as usize];
    log::info!(
        "reference_frame: frame {} covers {} frames, matches {} images with {} correspondences; {} of {} frames reached, max {} hops",
        s.reference,
        c.covered_frames,
        c.matched_images,
        c.correspondences,
        s.hops.iter().filter(|h| **h >= 0).count(),
        s.hops.len(),
        s.hops.iter().max().copied().unwrap_or(0)
    );
    if !s.uncovered.is_empty() {
        log::warn!(
            "reference_frame: frames {:?} are not covered (allowed by reference_frame.allow_uncovered)",
            s.uncovered
        );
    }
    w.write(SELECTION_TOPIC, &frame.0)?;
    log.end(w, "", 0)?;
    commands.insert_resource(frame);
    Ok(())
}

/// Adds the stage's system to `schedule` (the `Preprocess` schedule).
pub fn add_to(schedule: &mut Schedule) {
    schedule.add_systems(
        reference_frame_system
            .pipe(record_outcome(Stage::ReferenceFrame))
            .in_set(Stage::ReferenceFrame)
            .run_if(stage_enabled(Stage::ReferenceFrame))
            .run_if(not(resource_exists::<ReferenceFrame>)),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::sift_triplets::{PairMatch, Triplet};

    fn triplet(anchor: u32, i: u32, j: u32, n: usize) -> Triplet {
        Triplet {
            anchor,
            i,
            j,
            correspondences: vec![[0, 0, 0]; n],
        }
    }

    fn pair(i: u32, j: u32, inliers: usize) -> PairMatch {
        PairMatch {
            i,
            j,
            matches: vec![[0, 0]; inliers],
            inlier: vec![true; inliers],
        }
    }

    #[test]
    fn picks_the_best_connected_frame_and_reports_hops() -> Result<(), Box<dyn std::error::Error>> {
        // 0-1-2 share triplets anchored at 1; 2 anchors a triplet reaching 3 and 4.
        let pairs = PairMatches {
            verification: "fundamental".into(),
            pairs: vec![
                pair(0, 1, 50),
                pair(1, 2, 60),
                pair(2, 3, 40),
                pair(2, 4, 40),
            ],
        };
        let triplets = Triplets(vec![
            triplet(1, 0, 2, 20),
            triplet(2, 3, 4, 10),
            triplet(2, 1, 3, 8),
            triplet(0, 1, 4, 2),
        ]);
        let f = select_reference_frame(
            5,
            &pairs,
            &triplets,
            &[None; 5],
            &ReferenceFrameConfig::default(),
        )?;
        // Frame 2 covers {1, 2, 3, 4}; frame 1 covers {0, 1, 2}.
        assert_eq!(f.0.reference, 2);
        assert_eq!(f.0.candidates[2].covered_frames, 4);
        assert_eq!(f.0.hops, vec![2, 1, 0, 1, 1]);
        assert!(f.0.uncovered.is_empty());
        Ok(())
    }

    #[test]
    fn uncovered_frames_are_an_error_or_a_report() {
        let pairs = PairMatches {
            verification: "fundamental".into(),
            pairs: vec![pair(0, 1, 50), pair(0, 2, 50)],
        };
        let triplets = Triplets(vec![triplet(0, 1, 2, 30)]);
        let cfg = ReferenceFrameConfig::default();
        let Err(ReferenceFrameError::Uncovered {
            reference,
            uncovered,
        }) = select_reference_frame(4, &pairs, &triplets, &[None; 4], &cfg)
        else {
            panic!("frame 3 is not covered");
        };
        assert_eq!((reference, uncovered), (0, vec![3]));
        let cfg = ReferenceFrameConfig {
            allow_uncovered: true,
            ..cfg
        };
        let f = select_reference_frame(4, &pairs, &triplets, &[None; 4], &cfg).unwrap();
        assert_eq!(f.0.hops, vec![0, 1, 1, -1]);
    }

    #[test]
    fn no_usable_triplet_is_a_clear_error() {
        let pairs = PairMatches {
            verification: "fundamental".into(),
            pairs: vec![pair(0, 1, 2)],
        };
        let triplets = Triplets(vec![triplet(0, 1, 2, 3)]);
        let r = select_reference_frame(
            3,
            &pairs,
            &triplets,
            &[None; 3],
            &ReferenceFrameConfig::default(),
        );
        assert!(
            matches!(r, Err(ReferenceFrameError::NoTriplets { min: 3 })),
            "{r:?}"
        );
    }
}
