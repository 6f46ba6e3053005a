//! `sanerf-run PIPELINE.toml`: runs a sanerf pipeline.
//!
//! Exit codes: 0 success, 1 error (a stage that is not implemented yet included),
//! 2 usage.

use sanerf::channels::run_log::RunLogLayer;
use std::path::PathBuf;
use std::process::ExitCode;
use tracing_subscriber::filter::LevelFilter;
use tracing_subscriber::layer::{Layer as _, SubscriberExt as _};
use tracing_subscriber::util::SubscriberInitExt as _;

use anyhow::Context as _;
use clap::Parser;
use sanerf::config::Pipeline;
use sanerf::runner::{RunOptions, run};
use sanerf::stages::Stage;

/// Pose-free NeRF (SaNeRF) on the CPU: turns a folder of photographs into camera
/// poses and a radiance field, as a pipeline of stages that each log an MCAP file.
///
/// Stages, in order: ingest, sift_triplets, reference_frame (once), then pose_net,
/// ray_batch, render, loss, metrics (per training step). A run writes
/// `runs/<run-id>/NN_<stage>.mcap`; open them with `rerun` or Foxglove, or merge a run
/// with `sanerf-replay`.
#[derive(Parser, Debug)]
#[command(
    version,
    about,
    long_about,
    after_help = "Exit codes: 0 success, 1 error, 2 usage.\nLogging: RUST_LOG=debug for more, RUST_LOG=warn for less."
)]
struct Cli {
    /// The pipeline file (TOML, one section per stage; see pipelines/).
    pipeline: PathBuf,

    /// Write the run here instead of `<run.runs_dir>/<date>-<time>-<name>/`.
    #[arg(long, value_name = "DIR")]
    run_dir: Option<PathBuf>,

    /// Continue an existing run: every stage whose file is complete and whose config
    /// is unchanged is reloaded, not recomputed. Without --run-dir, the newest run of
    /// this pipeline's name is resumed.
    #[arg(long)]
    resume: bool,

    /// Recompute from STAGE on, reloading the stages before it from an existing run.
    #[arg(long, value_name = "STAGE", conflicts_with = "only")]
    from: Option<Stage>,

    /// Stop cleanly (exit 0) after STAGE has finished.
    #[arg(long, value_name = "STAGE", conflicts_with = "only")]
    until: Option<Stage>,

    /// Run STAGE alone, reloading the stages before it from an existing run.
    #[arg(long, value_name = "STAGE")]
    only: Option<Stage>,

    /// Override a config value: `--set section.key=value` (value in TOML syntax, or a
    /// bare string), e.g. `--set ingest.path=/data/fern --set ingest.width=252`; nested
    /// sections by their dotted path, e.g. `--set render.hash.max_resolution=512`.
    /// Repeatable. A relative ingest.path here is relative to the working directory.
    #[arg(long = "set", value_name = "SECTION.KEY=VALUE")]
    set: Vec<String>,
}

fn main() -> ExitCode {
    sanerf::retain_freed_memory();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let code = if e.use_stderr() { 2 } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    // Lines go to stderr as RUST_LOG says (info by default), and through the run-log layer
    // into the stage files (`/pipeline/log`), info and above whatever RUST_LOG says.
    let stderr = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(ansi)
        .with_filter(filter);
    tracing_subscriber::registry()
        .with(stderr)
        .with(RunLogLayer::new().with_filter(LevelFilter::INFO))
        .init();
    match run_cli(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            log::error!("{}", one_line(&e));
            ExitCode::from(1)
        }
    }
}

fn run_cli(cli: &Cli) -> anyhow::Result<()> {
    let pipeline = Pipeline::load(&cli.pipeline, &cli.set)?;
    let opts = RunOptions {
        run_dir: cli.run_dir.clone(),
        resume: cli.resume,
        from: cli.from,
        until: cli.until,
        only: cli.only,
    };
    let report =
        run(&pipeline, &opts).with_context(|| format!("running {}", cli.pipeline.display()))?;
    log::info!(
        "done: stages restored {:?}, computed {:?}, stopped after `{}`; run folder {}",
        report.restored.iter().map(|s| s.name()).collect::<Vec<_>>(),
        report.computed.iter().map(|s| s.name()).collect::<Vec<_>>(),
        report.last,
        report.run_dir.display()
    );
    Ok(())
}

/// The error and its causes on one line, each cause once (thiserror messages often embed their source).
fn one_line(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if !out.contains(&text) {
            if !out.is_empty() {
                out.push_str(": ");
            }
            out.push_str(&text);
        }
    }
    out
}
