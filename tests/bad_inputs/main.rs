//! The bad-input corpus: each case gives a clear error that names the file or key,
//! exit 1, no panic, and leaves earlier runs' files untouched. The cases are generated
//! here, one module per kind of input.
#![allow(clippy::unwrap_used, reason = "test helpers fail the test loudly")]

#[path = "../common/mod.rs"]
mod common;

mod configs;
mod images;
mod mcap;
mod pose_files;
mod scenes;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::{Synthetic, pipeline, run_ok, sanerf_run, snapshot, temp_dir};

/// One bad input.
pub struct Case {
    /// What the case is.
    pub name: &'static str,
    /// Text that the error must contain (the file or the key).
    pub names: String,
    /// The command, with its arguments.
    pub command: Command,
}

impl Case {
    /// `sanerf-run` with `args`.
    pub fn run(name: &'static str, names: impl Into<String>, args: &[&str]) -> Self {
        let mut command = sanerf_run();
        command.args(args);
        Self {
            name,
            names: names.into(),
            command,
        }
    }

    /// `sanerf-export` with `args`.
    pub fn export(name: &'static str, names: impl Into<String>, args: &[&str]) -> Self {
        let mut command = Command::new(env!("CARGO_BIN_EXE_sanerf-export"));
        command.env("RUST_LOG", "warn").args(args);
        Self {
            name,
            names: names.into(),
            command,
        }
    }
}

/// A temporary folder with a good scene and an earlier, good run whose files must
/// stay untouched by every case.
pub struct Fixture {
    /// The fixture's folder.
    pub dir: PathBuf,
    /// The runs folder, whose files every case must leave unchanged.
    pub runs: PathBuf,
    /// A good three-image scene.
    pub good_scene: PathBuf,
    /// The good scene's pipeline file (`until = "ingest"`).
    pub good: PathBuf,
    /// The earlier, good run.
    pub earlier: PathBuf,
}

impl Fixture {
    /// Makes the fixture in a fresh temporary folder `name`.
    pub fn new(name: &str) -> Self {
        let dir = temp_dir(name);
        let runs = dir.join("runs");
        let good_scene = dir.join("good");
        Synthetic::new(3, 16, 12).write_poses_json(&good_scene);
        let good = pipeline(&dir, &good_scene, "");
        let earlier = runs.join("earlier");
        run_ok(&[
            good.to_str().unwrap(),
            "--run-dir",
            earlier.to_str().unwrap(),
        ]);
        Self {
            dir,
            runs,
            good_scene,
            good,
            earlier,
        }
    }

    /// Where a case's run goes (removed after each case).
    pub fn new_run(&self) -> PathBuf {
        self.runs.join("new")
    }

    /// A pipeline file for `scene` with `extra` lines in `[ingest]`, in its own folder.
    pub fn pipeline(&self, name: &str, scene: &Path, extra: &str) -> String {
        let d = self.dir.join("pipes").join(name);
        std::fs::create_dir_all(&d).unwrap();
        pipeline(&d, scene, extra).display().to_string()
    }

    /// `sanerf-run PIPE --run-dir <new run> MORE...`.
    pub fn args(&self, pipe: &str, more: &[&str]) -> Vec<String> {
        let mut v = vec![
            pipe.to_owned(),
            "--run-dir".to_owned(),
            self.new_run().display().to_string(),
        ];
        v.extend(more.iter().map(|s| (*s).to_owned()));
        v
    }

    /// A `sanerf-run` case on `pipe` into the new run folder.
    pub fn case(&self, name: &'static str, names: impl Into<String>, pipe: &str) -> Case {
        let args = self.args(pipe, &[]);
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        Case::run(name, names, &a)
    }

    /// Runs every case and checks it: exit 1, no panic, one error line (warnings
    /// aside) that names what it must, and the earlier run's files unchanged.
    pub fn check(&self, cases: Vec<Case>) {
        let before = snapshot(&self.runs);
        let count = cases.len();
        for mut case in cases {
            let out = case.command.output().unwrap();
            let stderr = String::from_utf8_lossy(&out.stderr);
            assert_eq!(
                out.status.code(),
                Some(1),
                "{}: exit {:?}: {stderr}",
                case.name,
                out.status.code()
            );
            assert!(
                !stderr.contains("panicked"),
                "{}: panic: {stderr}",
                case.name
            );
            let lines: Vec<&str> = stderr
                .lines()
                .filter(|l| !l.trim().is_empty() && !l.contains(" WARN "))
                .collect();
            assert_eq!(lines.len(), 1, "{}: not one line: {stderr}", case.name);
            assert!(
                lines[0].contains(&case.names),
                "{}: the error does not name `{}`: {stderr}",
                case.name,
                case.names
            );
            eprintln!("{}: {}", case.name, lines[0].trim());
            let _ = std::fs::remove_dir_all(self.new_run());
            assert_eq!(
                snapshot(&self.runs),
                before,
                "{}: an earlier run's files changed",
                case.name
            );
        }
        eprintln!("{count} cases passed");
    }
}
