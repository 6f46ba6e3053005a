//! Drives a run: the run folder and its lock, restoring finished stages on
//! resume, running `Preprocess` once and `TrainStep` per step.

use std::fs::File;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use indicatif::{ProgressBar, ProgressStyle};

use crate::app::{Preprocess, Step, TrainStep, build_world};
use crate::channels::proto::ImageManifest;
use crate::channels::{
    LogTarget, McapLog, ReadError, RunMetadata, checkpoint_files, checkpoint_name, read_stage_file,
};
use crate::config::Pipeline;
use crate::stages::metrics::load_checkpoint;
use crate::stages::{
    PipelineError, RunPlan, RunStatus, Stage, ingest, reference_frame, sift_triplets, training,
};
use crate::train::polish::{bearing_matches, known_at_near, rescale_to_near};
use crate::train::state::TrainState;

/// Name of the lock file in a run folder.
pub const LOCK_FILE: &str = "run.lock";
/// Name of the resolved pipeline written into a run folder.
pub const RESOLVED_CONFIG: &str = "pipeline.resolved.toml";

/// What the command line asks of a run.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RunOptions {
    /// Write here instead of `runs/<run-id>/`.
    pub run_dir: Option<PathBuf>,
    /// Reuse every finished stage of an existing run.
    pub resume: bool,
    /// Recompute from this stage on (earlier stages are restored).
    pub from: Option<Stage>,
    /// Stop cleanly after this stage.
    pub until: Option<Stage>,
    /// Run only this stage (earlier stages are restored).
    pub only: Option<Stage>,
}

/// Errors of a run.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The run folder cannot be used.
    #[error("{path}: {why}")]
    RunDir {
        /// The folder.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// Another process holds the run folder.
    #[error(
        "{path}: the run folder is locked by another sanerf-run ({holder}); wait for it or choose another --run-dir"
    )]
    Locked {
        /// The lock file.
        path: PathBuf,
        /// What the lock file says of its holder.
        holder: String,
    },
    /// A stage that must be restored is not complete.
    #[error("cannot restore stage `{stage}`, which --from/--only needs: {source}")]
    Restore {
        /// The stage.
        stage: Stage,
        /// Why.
        source: ReadError,
    },
    /// A finished run's stage file cannot be read (by `load_run`).
    #[error("cannot load stage `{stage}` of the run: {source}")]
    Load {
        /// The stage.
        stage: Stage,
        /// Why.
        source: ReadError,
    },
    /// A stage failed.
    #[error("stage `{stage}`: {source}")]
    Stage {
        /// The stage.
        stage: Stage,
        /// Why.
        source: PipelineError,
    },
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunReport {
    /// The run folder.
    pub run_dir: PathBuf,
    /// Stages reloaded from their files.
    pub restored: Vec<Stage>,
    /// Stages computed by this run.
    pub computed: Vec<Stage>,
    /// The last stage the plan included.
    pub last: Stage,
}

/// A progress bar with rate and ETA on stderr (hidden when stderr is not a terminal).
pub fn progress_bar(name: &str, len: Option<u64>) -> ProgressBar {
    let bar = ProgressBar::new(len.unwrap_or(0));
    let template = "{prefix:>14} [{bar:30}] {pos}/{len} {per_sec} ETA {eta} {msg}";
    if let Ok(style) = ProgressStyle::with_template(template) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_prefix(name.to_owned());
    bar
}

/// The main of a tool that reads a run: parses `A` from the command line (on `--help`,
/// `--version` or a usage error, prints clap's text and exits 0 or 2), runs `work`, and on
/// an error prints it on one line and exits 1.
pub fn tool_main<A: clap::Parser, T>(
    work: impl FnOnce(&A) -> anyhow::Result<T>,
    done: impl FnOnce(&A, T),
) -> std::process::ExitCode {
    crate::retain_freed_memory();
    let args = match A::try_parse() {
        Ok(a) => a,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return std::process::ExitCode::from(code);
        }
    };
    match work(&args) {
        Ok(out) => {
            done(&args, out);
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}", error_chain(e.as_ref()));
            std::process::ExitCode::from(1)
        }
    }
}

/// An error and its causes, leaving out a cause whose text the message already holds
/// (this crate's errors often print their source in their own message).
pub fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !out.contains(&text) {
            out = format!("{out}: {text}");
        }
        cause = c.source();
    }
    out
}

/// Runs `pipeline` as `opts` asks.
///
/// # Errors
/// [`RunError`]; every stage that finished before the error is saved, and training keeps its
/// last checkpoint.
pub fn run(pipeline: &Pipeline, opts: &RunOptions) -> Result<RunReport, RunError> {
    let reuse = opts.resume || opts.from.is_some() || opts.only.is_some();
    let run_dir = match &opts.run_dir {
        Some(d) => d.clone(),
        None if reuse => latest_run(&pipeline.file.run.runs_dir, pipeline.name())?,
        None => new_run_dir(&pipeline.file.run.runs_dir, pipeline.name()),
    };
    let has_stages = Stage::ALL
        .iter()
        .any(|s| run_dir.join(s.file_name()).exists());
    if has_stages && !reuse {
        return Err(RunError::RunDir {
            path: run_dir,
            why: "holds an earlier run; pass --resume to continue it, or choose another --run-dir"
                .into(),
        });
    }
    if reuse && !run_dir.is_dir() {
        return Err(RunError::RunDir {
            path: run_dir,
            why: "no such run folder to resume".into(),
        });
    }
    if std::path::absolute(&run_dir).is_ok_and(|d| d.starts_with(&pipeline.file.ingest.path)) {
        return Err(RunError::RunDir {
            path: run_dir,
            why: "is inside the scene folder (ingest.path); write runs elsewhere".into(),
        });
    }
    std::fs::create_dir_all(&run_dir).map_err(|e| RunError::RunDir {
        path: run_dir.clone(),
        why: e.to_string(),
    })?;
    let _lock = lock(&run_dir)?;
    let io = |e: std::io::Error| RunError::RunDir {
        path: run_dir.clone(),
        why: e.to_string(),
    };
    std::fs::write(run_dir.join(RESOLVED_CONFIG), pipeline.to_toml()).map_err(io)?;
    log::info!("run folder {}", run_dir.display());
    log::info!(
        "resolved pipeline (hash {}):\n{}",
        pipeline.hash(),
        pipeline.to_toml()
    );

    let first = opts.only.or(opts.from).unwrap_or(Stage::Ingest);
    let last = opts
        .only
        .or(opts.until)
        .or(pipeline.file.run.until)
        .unwrap_or(Stage::Metrics);
    let plan = RunPlan { first, last };
    let meta = RunMetadata {
        config_toml: pipeline.to_toml(),
        config_hash: pipeline.hash(),
        stage_hashes: pipeline.stage_hashes(),
    };
    let log = McapLog::new(LogTarget::Dir(run_dir.clone()), meta.clone());
    let mut world = build_world(pipeline, log, plan);

    // Restore: stages before `first` must be complete; from `first` on, --resume reuses
    // complete stages until the first one that is not.
    let resuming = opts.resume && opts.from.is_none() && opts.only.is_none();
    let mut restored = Vec::new();
    for stage in Stage::ALL
        .into_iter()
        .filter(|s| s.is_preprocess() && *s <= last)
    {
        let must = stage < first;
        if !(must || resuming) {
            break;
        }
        let path = run_dir.join(stage.file_name());
        let hash = meta.stage_hashes.get(&stage).map(String::as_str);
        match restore(&mut world, stage, &path, hash) {
            Ok(()) => {
                log::info!("stage `{stage}`: restored from {}", path.display());
                restored.push(stage);
            }
            Err(source) if must => return Err(RunError::Restore { stage, source }),
            Err(e) => {
                if !matches!(e, ReadError::Missing { .. }) {
                    log::warn!("stage `{stage}` is recomputed: {e}");
                }
                break;
            }
        }
    }

    world.run_schedule(Preprocess);
    check(&mut world)?;
    let mut computed: Vec<Stage> = Stage::ALL
        .into_iter()
        .filter(|s| s.is_preprocess() && *s >= first && *s <= last && !restored.contains(s))
        .collect();
    if last.is_preprocess() {
        return Ok(RunReport {
            run_dir,
            restored,
            computed,
            last,
        });
    }
    train(&mut world, pipeline, &run_dir, opts.resume, &meta)?;
    computed.extend(
        Stage::ALL
            .into_iter()
            .filter(|s| !s.is_preprocess() && *s <= last),
    );
    Ok(RunReport {
        run_dir,
        restored,
        computed,
        last,
    })
}

/// The newest readable checkpoint of `run_dir` written under config hash `hash`.
fn latest_checkpoint(run_dir: &Path, hash: &str) -> Option<(PathBuf, TrainState)> {
    for (_, path) in checkpoint_files(&run_dir.join("ckpt")).into_iter().rev() {
        match load_checkpoint(&path) {
            Ok((state, h)) if h == hash => return Some((path, state)),
            Ok(_) => log::warn!(
                "{}: written under another config; not resumed",
                path.display()
            ),
            Err(e) => log::warn!("{e}; trying an older checkpoint"),
        }
    }
    None
}

/// What a checkpoint must match to be resumed (see [`training::CheckpointHash`]).
fn checkpoint_hash(pipeline: &Pipeline, meta: &RunMetadata) -> String {
    let f = &pipeline.file;
    let shape = serde_json::json!({
        "preprocess": meta.stage_hashes.get(&Stage::ReferenceFrame),
        "field": f.render.field_config(),
        "fine_field": f.render.separate_fine_field(),
        "pose_net": [format!("{:?}", f.pose_net.init), f.pose_net.output_scale.to_string(), format!("{:?}", f.pose_net.kind), f.pose_net.spread.to_string()],
        "ray_space": [f.ray_batch.ndc.to_string(), f.ray_batch.near.to_string(), f.ray_batch.far.to_string()],
        "seed": f.run.seed,
    });
    let mut shape = shape;
    if f.render.proposal {
        // Only when on, so that the hashes of earlier runs' checkpoints still match.
        shape["proposal"] = serde_json::json!(f.render.proposal_config());
    }
    crate::config::sha256_hex(shape.to_string().as_bytes())
}

/// A run loaded back for evaluation or export: its pipeline, the preprocessing stages'
/// resources, the training setup and the newest matching checkpoint.
#[derive(Debug)]
pub struct LoadedRun {
    /// The run's resolved pipeline.
    pub pipeline: Pipeline,
    /// A world holding the restored preprocessing resources.
    pub world: bevy_ecs::world::World,
    /// The training setup.
    pub setup: training::TrainSetup,
    /// The newest checkpoint's state.
    pub state: TrainState,
    /// That checkpoint's file.
    pub checkpoint: PathBuf,
    /// Each image's file name, as the manifest gives it.
    pub names: Vec<String>,
}

/// Loads `run_dir`: `pipeline.resolved.toml`, the three preprocessing stage files and the
/// newest checkpoint written under the same config.
///
/// # Errors
/// [`RunError`] naming the file that is missing or incomplete.
pub fn load_run(run_dir: &Path) -> Result<LoadedRun, RunError> {
    let cfg = run_dir.join(RESOLVED_CONFIG);
    let bad = |path: &Path, why: String| RunError::RunDir {
        path: path.to_owned(),
        why,
    };
    if !cfg.is_file() {
        return Err(bad(
            run_dir,
            format!("is not a run folder (it has no {RESOLVED_CONFIG})"),
        ));
    }
    let text = std::fs::read_to_string(&cfg).map_err(|e| bad(&cfg, e.to_string()))?;
    let pipeline = Pipeline::from_toml(&text, &cfg, &[]).map_err(|e| bad(&cfg, e.to_string()))?;
    let meta = RunMetadata {
        config_toml: pipeline.to_toml(),
        config_hash: pipeline.hash(),
        stage_hashes: pipeline.stage_hashes(),
    };
    let log = McapLog::new(LogTarget::Memory, meta.clone());
    let mut world = build_world(&pipeline, log, RunPlan::default());
    let ingest_path = run_dir.join(Stage::Ingest.file_name());
    let ingest_hash = meta.stage_hashes.get(&Stage::Ingest).map(String::as_str);
    let names = restore_ingest(&mut world, &ingest_path, ingest_hash)
        .map_err(|source| RunError::Load {
            stage: Stage::Ingest,
            source,
        })?
        .images
        .into_iter()
        .map(|e| e.file)
        .collect();
    for stage in [Stage::SiftTriplets, Stage::ReferenceFrame] {
        let path = run_dir.join(stage.file_name());
        let hash = meta.stage_hashes.get(&stage).map(String::as_str);
        restore(&mut world, stage, &path, hash)
            .map_err(|source| RunError::Load { stage, source })?;
    }
    let f = &pipeline.file;
    let setup = training::build_setup(&world, f.ray_batch.ndc, f.ray_batch.near, f.ray_batch.far)
        .map_err(|source| RunError::Stage {
        stage: Stage::PoseNet,
        source,
    })?;
    let (checkpoint, state) = latest_checkpoint(run_dir, &checkpoint_hash(&pipeline, &meta))
        .ok_or_else(|| {
            bad(
                &run_dir.join("ckpt"),
                "no checkpoint of this run's config".into(),
            )
        })?;
    Ok(LoadedRun {
        pipeline,
        world,
        setup,
        state,
        checkpoint,
        names,
    })
}

/// Runs the `TrainStep` schedule from step 0, or from the newest checkpoint on `--resume`,
/// to `run.steps`, in a new training segment.
fn train(
    world: &mut bevy_ecs::world::World,
    pipeline: &Pipeline,
    run_dir: &Path,
    resume: bool,
    meta: &RunMetadata,
) -> Result<(), RunError> {
    let f = &pipeline.file;
    let steps = f.run.steps;
    let stage_err = |stage: Stage| move |source: PipelineError| RunError::Stage { stage, source };
    let setup = training::build_setup(world, f.ray_batch.ndc, f.ray_batch.near, f.ray_batch.far)
        .map_err(stage_err(Stage::PoseNet))?;
    let hash = checkpoint_hash(pipeline, meta);
    let resumed = if resume {
        latest_checkpoint(run_dir, &hash)
    } else {
        None
    };
    let mut state = match resumed {
        Some((path, mut state)) => {
            log::info!(
                "training: resumed at step {} from {}",
                state.step,
                path.display()
            );
            // A kill between a checkpoint and the removal of the older ones left them.
            if let Err(e) = crate::channels::prune_checkpoints(
                &run_dir.join("ckpt"),
                state.step,
                f.metrics.keep_checkpoints,
            ) {
                log::warn!("{e}; older checkpoints are kept");
            }
            // Optimiser settings come from this run's config (e.g. a lower rate after a
            // divergence); the moments and step counts are kept.
            let (pose, field) = (f.pose_net.adam(), f.loss.adam(f.render.field));
            for (adams, cfg) in [
                (&mut state.pose_adam, pose),
                (&mut state.coarse_adam, field),
                (&mut state.fine_adam, field),
            ] {
                for a in adams.iter_mut() {
                    a.config = cfg;
                }
            }
            if let Some(fp) = &mut state.frame_poses {
                fp.adam.config = pose;
            }
            state
        }
        None => training::fresh_state(
            setup.setup.images.len(),
            f.run.seed,
            &f.render,
            (f.pose_net.init, f.pose_net.adam()),
            f.loss.adam(f.render.field),
        ),
    };
    if state.step == 0 {
        if let Some(why) = f.pose_net.unproven() {
            log::warn!("{why}");
        }
        state.pose_net.scale = f.pose_net.output_scale;
        if f.pose_net.kind == crate::stages::pose_net::PoseModel::PerFrame {
            let mut fp = crate::train::state::FramePoses::new(
                setup.setup.images.len(),
                setup.setup.reference,
                f.pose_net.spread,
                f.run.seed,
                f.pose_net.adam(),
            );
            // Known poses start there too, so that the run's poses (and sanerf-eval's) are
            // the ones the field was trained at.
            let known = f.pose_net.known_poses;
            if known || f.pose_net.start == crate::stages::pose_net::PoseStart::Reference {
                let started = world
                    .get_resource::<crate::stages::ingest::ReferencePoses>()
                    .map(|r| {
                        let poses = start_poses(&r.poses, &setup.setup, f, known);
                        fp.start_at(&poses, setup.setup.reference)
                    });
                let needs = if known {
                    "which pose_net.known_poses needs"
                } else {
                    "which pose_net.start = \"reference\" needs"
                };
                let why = match started {
                    Some(Ok(())) => None,
                    Some(Err(k)) => Some(format!("camera {k} has no reference pose, {needs}")),
                    None => Some(format!("the scene has no reference poses, {needs}")),
                };
                if let Some(why) = why {
                    return Err(stage_err(Stage::PoseNet)(PipelineError::Train { why }));
                }
            }
            if f.pose_net.start == crate::stages::pose_net::PoseStart::Sfm {
                start_from_sfm(&mut fp, &setup.setup, f)
                    .map_err(|why| stage_err(Stage::PoseNet)(PipelineError::Train { why }))?;
            }
            state.frame_poses = Some(fp);
        }
    }
    let start = state.step;
    let segment = std::fs::read_dir(run_dir)
        .map(|d| {
            d.filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with("03_train.seg"))
                .count()
        })
        .unwrap_or(0);
    log::info!(
        "training: {} triplets of training views, reference frame {}, steps {start}..{steps}",
        setup.setup.train.len(),
        setup.setup.reference
    );
    training::insert(world, setup, state, segment, steps.saturating_sub(1), hash)
        .map_err(stage_err(Stage::PoseNet))?;
    let bar = progress_bar("train", Some(steps));
    bar.set_position(start);
    let mut outcome = Ok(());
    let began = std::time::Instant::now();
    for step in start..steps {
        let over_budget = f
            .run
            .max_minutes
            .is_some_and(|m| began.elapsed().as_secs_f64() >= 60.0 * m);
        if over_budget {
            log::info!(
                "training: the {} min budget is spent; step {step} is the last",
                f.run.max_minutes.unwrap_or(0.0)
            );
            world.insert_resource(training::LastStep(step));
        }
        world.insert_resource(Step(step));
        world.run_schedule(TrainStep);
        if let Err(e) = check(world) {
            outcome = Err(e);
            break;
        }
        bar.set_message(world.resource::<training::Progress>().0.clone());
        bar.inc(1);
        if over_budget {
            break;
        }
    }
    bar.finish_and_clear();
    let done = world.resource::<training::Trainer>().0.step;
    log::info!(
        "training: steps {start}..{done} in {:.1} min, peak RSS {}",
        began.elapsed().as_secs_f64() / 60.0,
        crate::peak_rss_bytes().map_or("unknown".into(), |b| format!("{:.2} GB", b as f64 / 1e9))
    );
    let writer = world.resource_mut::<training::TrainLog>().0.take();
    // On an error the writer is dropped: mcap writes the footer; every mark before the
    // error stays readable.
    if let Some(w) = writer
        && outcome.is_ok()
    {
        let ckpt = checkpoint_name(done);
        world
            .resource_mut::<McapLog>()
            .end(w, &ckpt, done)
            .map_err(|e| RunError::Stage {
                stage: Stage::Metrics,
                source: e.into(),
            })?;
    }
    outcome
}

/// A stage file that was read whole but whose contents its stage could not restore.
fn incomplete(path: &Path, stage: Stage, e: &PipelineError) -> ReadError {
    ReadError::Incomplete {
        path: path.to_owned(),
        stage: stage.name(),
        why: e.to_string(),
    }
}

/// Loads the complete ingest file back into the world, and returns its manifest (which holds
/// the images' file names).
fn restore_ingest(
    world: &mut bevy_ecs::world::World,
    path: &Path,
    hash: Option<&str>,
) -> Result<ImageManifest, ReadError> {
    let record = read_stage_file(path, Stage::Ingest, hash)?;
    let mut out =
        ingest::restore(&record, path).map_err(|e| incomplete(path, Stage::Ingest, &e))?;
    let manifest = std::mem::take(&mut out.manifest);
    out.insert_into(world);
    Ok(manifest)
}

/// Loads one complete stage file back into the world.
fn restore(
    world: &mut bevy_ecs::world::World,
    stage: Stage,
    path: &Path,
    hash: Option<&str>,
) -> Result<(), ReadError> {
    if stage == Stage::Ingest {
        return restore_ingest(world, path, hash).map(drop);
    }
    let bad = |e: PipelineError| incomplete(path, stage, &e);
    let record = read_stage_file(path, stage, hash)?;
    match stage {
        Stage::SiftTriplets => {
            let n = world
                .get_resource::<ingest::Images>()
                .map_or(0, |i| i.0.len());
            sift_triplets::restore(&record, path, n)
                .map_err(bad)?
                .insert_into(world);
        }
        Stage::ReferenceFrame => {
            world.insert_resource(reference_frame::restore(&record, path).map_err(bad)?);
        }
        _ => {
            return Err(ReadError::Missing {
                path: path.to_owned(),
            });
        }
    }
    Ok(())
}

fn check(world: &mut bevy_ecs::world::World) -> Result<(), RunError> {
    let mut status = world.resource_mut::<RunStatus>();
    match status.failure.take() {
        Some((stage, source)) => Err(RunError::Stage { stage, source }),
        None => Ok(()),
    }
}

/// Takes the run folder's lock for the life of the returned file.
fn lock(dir: &Path) -> Result<File, RunError> {
    let path = dir.join(LOCK_FILE);
    let file = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(|e| RunError::RunDir {
            path: path.clone(),
            why: e.to_string(),
        })?;
    match file.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path)
                .unwrap_or_default()
                .trim()
                .to_owned();
            return Err(RunError::Locked {
                path,
                holder: if holder.is_empty() {
                    "unknown".into()
                } else {
                    holder
                },
            });
        }
        Err(std::fs::TryLockError::Error(e)) => {
            return Err(RunError::RunDir {
                path,
                why: e.to_string(),
            });
        }
    }
    let mut f = &file;
    let _ = f.set_len(0);
    let _ = writeln!(f, "pid {}", std::process::id());
    Ok(file)
}

/// `runs/<YYYYmmdd-HHMMSS>-<name>`, with a counter if that exists.
fn new_run_dir(runs: &Path, name: &str) -> PathBuf {
    let secs = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (y, mo, d) = civil_from_days((secs / 86_400) as i64);
    let t = secs % 86_400;
    let id = format!(
        "{y:04}{mo:02}{d:02}-{:02}{:02}{:02}-{name}",
        t / 3600,
        t / 60 % 60,
        t % 60
    );
    let mut dir = runs.join(&id);
    let mut n = 2;
    while dir.exists() {
        dir = runs.join(format!("{id}-{n}"));
        n += 1;
    }
    dir
}

/// The newest run folder of `name` under `runs`.
fn latest_run(runs: &Path, name: &str) -> Result<PathBuf, RunError> {
    let none = || RunError::RunDir {
        path: runs.to_owned(),
        why: format!("no run of `{name}` to resume; pass --run-dir"),
    };
    let entries = std::fs::read_dir(runs).map_err(|_| none())?;
    let suffix = format!("-{name}");
    let mut dirs: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_dir()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| is_run_of(n, &suffix))
        })
        .collect();
    dirs.sort();
    dirs.pop().ok_or_else(none)
}

/// Whether the folder name `dir` is `<id>-<name>` or `<id>-<name>-<counter>` (`suffix` is `-<name>`).
fn is_run_of(dir: &str, suffix: &str) -> bool {
    let base = match dir.rsplit_once('-') {
        Some((head, counter))
            if !counter.is_empty() && counter.bytes().all(|b| b.is_ascii_digit()) =>
        {
            head
        }
        _ => dir,
    };
    dir.ends_with(suffix) || base.ends_with(suffix)
}

/// Days since 1970-01-01 to (year, month, day), proleptic Gregorian (H. Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (yoe + era * 400 + i64::from(m <= 2), m, d)
}

/// Moves per-frame poses `fp` to the start of [`crate::train::sfm_start`], then scales the world
/// as a polish does where `pose_net.rescale_near` is set. Views it cannot register keep their
/// random start, with a warning.
fn start_from_sfm(
    fp: &mut crate::train::state::FramePoses,
    setup: &crate::train::state::Setup,
    f: &crate::config::PipelineFile,
) -> Result<(), String> {
    let s = crate::train::sfm_start::sfm_start(setup)
        .map_err(|e| format!("pose_net.start = \"sfm\": {e}"))?;
    log::info!(
        "sfm start: the reference camera {} and camera {} from the essential matrix ({} of {} \
         correspondences); {} more cameras by PnP",
        setup.reference,
        s.partner.frame,
        s.partner.inliers,
        s.partner.matches,
        s.registered.len(),
    );
    for p in &s.resected {
        log::info!(
            "sfm start: camera {} resected by PnP, {} of {} 2D-3D matches inliers",
            p.frame,
            p.inliers,
            p.matches
        );
    }
    if let Some(b) = &s.bundle {
        log::info!(
            "sfm start: bundle adjustment of {} observations, RMS {:.3} -> {:.3} px in {} steps",
            b.observations,
            b.rms_px_before,
            b.rms_px_after,
            b.steps
        );
    }
    let mut world: Vec<glam::DAffine3> = Vec::with_capacity(s.poses.len());
    for (k, p) in s.poses.iter().enumerate() {
        if p.is_none() && !setup.is_test[k] {
            let held = if f.loss.freeze_poses {
                ", which loss.freeze_poses holds: its pixels train the field at a wrong pose"
            } else {
                ""
            };
            log::warn!("sfm start: camera {k} not registered; it keeps its random start{held}");
        }
        world.push(p.unwrap_or_else(|| crate::geom::affine_f64(&fp.pose(k).affine())));
    }
    let near = f.pose_net.rescale_near * f64::from(f.ray_batch.near);
    if near > 0.0 {
        match rescale_to_near(&mut world, &bearing_matches(setup), near) {
            Some(k) => log::info!("sfm start: the world scaled by {k:.3} (rescale_near)"),
            None => log::warn!("sfm start: no plausible triangulation, the scale kept"),
        }
    }
    let placed: Vec<_> = world.into_iter().map(Some).collect();
    // Every frame has a pose, so this cannot fail.
    let _ = fp.start_at(&placed, setup.reference);
    Ok(())
}

/// The reference poses that per-frame poses start at: with `known` poses and
/// `pose_net.rescale_near`, scaled as a polish would scale the world ([`known_at_near`]), since
/// the reference's units are its own.
fn start_poses(
    reference: &[Option<glam::DAffine3>],
    setup: &crate::train::state::Setup,
    f: &crate::config::PipelineFile,
    known: bool,
) -> Vec<Option<glam::DAffine3>> {
    let near = f.pose_net.rescale_near * f64::from(f.ray_batch.near);
    if !known || near <= 0.0 {
        return reference.to_vec();
    }
    match known_at_near(reference, setup.reference, &bearing_matches(setup), near) {
        Some((poses, k)) => {
            log::info!("known poses: the world scaled by {k:.3} (rescale_near)");
            poses
        }
        None => {
            log::warn!(
                "known poses: no correspondence triangulated, the reference's own scale kept \
                 (rescale_near)"
            );
            reference.to_vec()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_are_matched_by_their_exact_name() {
        assert!(is_run_of("20261214-053758-quickstart", "-quickstart"));
        assert!(is_run_of("20261214-053758-quickstart-2", "-quickstart"));
        assert!(!is_run_of("20261214-053758-quickstart2", "-quickstart"));
        assert!(!is_run_of("20261214-053758-fern", "-quickstart"));
    }

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(20_436), (2025, 12, 14));
    }
}
