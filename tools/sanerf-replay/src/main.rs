//! `sanerf-replay RUN_DIR [-o run.rrd | --connect URL]`: one Rerun recording of a run.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

/// Merges the stage files of a sanerf run (`runs/<run-id>/`) into one Rerun recording:
/// Rerun's native MCAP mapping of every file, plus a `step` timeline, Scalars for every
/// sanerf.Scalar channel, and the images under their cameras (Pinhole + Transform3D).
/// Crashed stage files are read up to their first damaged record.
#[derive(Parser, Debug)]
#[command(version, about, long_about)]
struct Cli {
    /// The run folder.
    run_dir: PathBuf,
    /// Write an .rrd file (open it with `rerun run.rrd`).
    #[arg(short, long, value_name = "FILE", conflicts_with = "connect")]
    output: Option<PathBuf>,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "URL")]
    connect: Option<String>,
    /// Skip Rerun's native MCAP mapping; log only what sanerf-replay adds.
    #[arg(long)]
    no_native: bool,
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(1)
        }
    }
}

fn run(cli: &Cli) -> anyhow::Result<()> {
    let builder = rerun::RecordingStreamBuilder::new("sanerf");
    let rec = match (&cli.output, &cli.connect) {
        (Some(path), _) => builder.save(path)?,
        (None, Some(url)) => builder.connect_grpc_opts(url.clone())?,
        (None, None) => anyhow::bail!("give -o FILE.rrd or --connect URL"),
    };
    let summary = sanerf_replay::replay(&rec, &cli.run_dir, !cli.no_native)?;
    rec.flush_blocking()?;
    eprintln!(
        "replayed {} stage files ({} damaged): {} images, {} pinholes, {} scalars",
        summary.files, summary.damaged, summary.images, summary.pinholes, summary.scalars
    );
    Ok(())
}
