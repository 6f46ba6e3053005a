//! The pipeline file: a raw [`PipelineFile`] (serde only) becomes a validated,
//! resolved [`Pipeline`] (STYLE.md §6). One TOML section per stage, each owned by
//! that stage's config struct; unknown keys are errors.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::stages::{
    Stage, ingest::IngestConfig, loss, metrics, pose_net, ray_batch, reference_frame, render,
    sift_triplets,
};

/// What a config value must be: the range checks that the sections' `validate` share.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bound {
    /// A finite number.
    Finite,
    /// A finite number > 0.
    Positive,
    /// A finite number >= 0.
    NonNegative,
    /// In (0, 1].
    Fraction,
    /// In [0, 1).
    BelowOne,
    /// In (0, 1).
    Open,
}

impl Bound {
    fn holds(self, v: f64) -> bool {
        match self {
            Self::Finite => v.is_finite(),
            Self::Positive => v.is_finite() && v > 0.0,
            Self::NonNegative => v.is_finite() && v >= 0.0,
            Self::Fraction => v > 0.0 && v <= 1.0,
            Self::BelowOne => (0.0..1.0).contains(&v),
            Self::Open => v > 0.0 && v < 1.0,
        }
    }

    fn text(self) -> &'static str {
        match self {
            Self::Finite => "a finite number",
            Self::Positive => "a finite number > 0",
            Self::NonNegative => "a finite number >= 0",
            Self::Fraction => "in (0, 1]",
            Self::BelowOne => "in [0, 1)",
            Self::Open => "in (0, 1)",
        }
    }
}

/// Checks that the value `v` of `key` lies within `bound`.
///
/// # Errors
/// `(key, "must be <bound>, got <v>")` when it does not.
pub fn check<T>(key: &str, v: T, bound: Bound) -> Result<(), (String, String)>
where
    T: Into<f64> + Copy + std::fmt::Display,
{
    if bound.holds(v.into()) {
        return Ok(());
    }
    // `v` as given: an f32 widened to f64 would print digits that the file does not have.
    Err((key.to_owned(), format!("must be {}, got {v}", bound.text())))
}

/// Default training-step budget.
pub const DEFAULT_STEPS: u64 = 2000;

/// Config of `[run]`: run-wide keys. CLI flags override these only.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Seed of every random choice of the run.
    pub seed: u64,
    /// Training-step budget (>= 1).
    pub steps: u64,
    /// Stop cleanly after this stage (as `--until`).
    pub until: Option<Stage>,
    /// Folder of the run folders, relative to the working directory.
    pub runs_dir: PathBuf,
    /// Name of the run; defaults to the pipeline file's stem.
    pub name: Option<String>,
    /// Wall-clock budget of training in minutes: the step that crosses it is the last (with
    /// its evaluation and checkpoint). None: no budget.
    pub max_minutes: Option<f64>,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            steps: DEFAULT_STEPS,
            until: None,
            runs_dir: PathBuf::from("runs"),
            name: None,
            max_minutes: None,
        }
    }
}

/// The pipeline file as written: one section per stage.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineFile {
    /// `[run]`.
    pub run: RunConfig,
    /// `[ingest]`.
    pub ingest: IngestConfig,
    /// `[sift_triplets]`.
    pub sift_triplets: sift_triplets::SiftTripletsConfig,
    /// `[reference_frame]`.
    pub reference_frame: reference_frame::ReferenceFrameConfig,
    /// `[pose_net]`.
    pub pose_net: pose_net::PoseNetConfig,
    /// `[ray_batch]`.
    pub ray_batch: ray_batch::RayBatchConfig,
    /// `[render]`.
    pub render: render::RenderConfig,
    /// `[loss]`.
    pub loss: loss::LossConfig,
    /// `[metrics]`.
    pub metrics: metrics::MetricsConfig,
}

/// Errors of loading a pipeline. Each names the file or the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The TOML does not parse, or does not fit the sections.
    #[error("{path}:{line}: {message} (in `{text}`)")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line of the problem.
        line: usize,
        /// That line's text.
        text: String,
        /// What is wrong.
        message: String,
    },
    /// A `--set` argument is malformed or names an unknown key.
    #[error("--set {arg}: {why}")]
    Override {
        /// The argument.
        arg: String,
        /// What is wrong.
        why: String,
    },
    /// A value is out of range or a path does not exist.
    #[error("{path}: {key}: {why}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The `section.key`.
        key: String,
        /// What is wrong.
        why: String,
    },
}

/// A validated pipeline with every path resolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Pipeline {
    /// The pipeline file.
    pub path: PathBuf,
    /// Its resolved content.
    pub file: PipelineFile,
}

impl Pipeline {
    /// Loads `path`, applies `--set section.key=value` overrides, validates and resolves.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file or key.
    pub fn load(path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml(&text, path, overrides)
    }

    /// As [`Pipeline::load`], from the file's text.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file or key.
    pub fn from_toml(text: &str, path: &Path, overrides: &[String]) -> Result<Self, ConfigError> {
        let parse_error = |e: toml::de::Error| {
            let at = e.span().map_or(0, |s| s.start).min(text.len());
            let line = text[..at].matches('\n').count() + 1;
            let line_text = text.lines().nth(line - 1).unwrap_or("").trim().to_owned();
            ConfigError::Parse {
                path: path.to_owned(),
                line,
                text: line_text,
                message: e.message().trim().to_owned(),
            }
        };
        // Parse into the typed sections first, so that errors carry their line.
        let mut file: PipelineFile = toml::from_str(text).map_err(parse_error)?;
        let base = path
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        if file.ingest.path.is_relative() {
            file.ingest.path = base.join(&file.ingest.path);
        }
        if !overrides.is_empty() {
            file = apply_overrides(&file, overrides)?;
        }
        if file.run.name.is_none() {
            file.run.name = Some(
                path.file_stem()
                    .map_or("run".into(), |s| s.to_string_lossy().into_owned()),
            );
        }
        let invalid = |key: &str, why: String| ConfigError::Invalid {
            path: path.to_owned(),
            key: key.to_owned(),
            why,
        };
        match std::fs::canonicalize(&file.ingest.path) {
            Ok(p) if p.is_dir() => file.ingest.path = p,
            Ok(p) => {
                return Err(invalid(
                    "ingest.path",
                    format!("{} is not a folder", p.display()),
                ));
            }
            Err(e) => {
                return Err(invalid(
                    "ingest.path",
                    format!("{}: {e}", file.ingest.path.display()),
                ));
            }
        }
        file.ingest
            .validate()
            .map_err(|(key, why)| invalid(&key, why))?;
        file.sift_triplets
            .validate()
            .map_err(|(key, why)| invalid(&key, why))?;
        file.render
            .validate()
            .map_err(|(key, why)| invalid(&key, why))?;
        file.pose_net
            .validate()
            .map_err(|(key, why)| invalid(&key, why))?;
        file.ray_batch
            .validate()
            .map_err(|(key, why)| invalid(&key, why))?;
        file.loss
            .validate()
            .map_err(|(key, why)| invalid(&key, why))?;
        if let Some(m) = file.run.max_minutes {
            check("run.max_minutes", m, Bound::Positive)
                .map_err(|(key, why)| invalid(&key, why))?;
        }
        if file.run.steps == 0 {
            return Err(invalid("run.steps", "must be at least 1".into()));
        }
        if let Some(name) = &file.run.name
            && (name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.'))
        {
            return Err(invalid(
                "run.name",
                format!("`{name}` cannot name a folder"),
            ));
        }
        Ok(Self {
            path: path.to_owned(),
            file,
        })
    }

    /// The run name.
    pub fn name(&self) -> &str {
        self.file.run.name.as_deref().unwrap_or("run")
    }

    /// The resolved pipeline as TOML (logged with every stage file).
    pub fn to_toml(&self) -> String {
        toml::to_string(&self.file).unwrap_or_default()
    }

    /// Hash of the whole resolved pipeline.
    pub fn hash(&self) -> String {
        sha256_hex(self.to_toml().as_bytes())
    }

    /// Per stage: the hash of its section and of every earlier stage's section (and
    /// the seed, for training stages). A change upstream invalidates everything after it.
    pub fn stage_hashes(&self) -> BTreeMap<Stage, String> {
        let f = &self.file;
        let sections: [String; 8] = [
            json(&f.ingest),
            json(&f.sift_triplets),
            json(&f.reference_frame),
            json(&f.pose_net),
            json(&f.ray_batch),
            json(&f.render),
            json(&f.loss),
            json(&f.metrics),
        ];
        let mut acc = String::new();
        Stage::ALL
            .iter()
            .zip(sections)
            .map(|(&stage, section)| {
                acc.push_str(&section);
                if stage == Stage::PoseNet {
                    acc.push_str(&format!("seed={}", f.run.seed));
                }
                (stage, sha256_hex(acc.as_bytes()))
            })
            .collect()
    }
}

/// Canonical JSON of a section, for hashing.
fn json<T: Serialize>(section: &T) -> String {
    serde_json::to_string(section).unwrap_or_default()
}

pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Applies `section.key=value` overrides; a value is read as TOML, else as a string.
/// A relative `ingest.path` given here is relative to the working directory.
fn apply_overrides(file: &PipelineFile, overrides: &[String]) -> Result<PipelineFile, ConfigError> {
    let mut table = toml::Table::try_from(file).map_err(|e| ConfigError::Override {
        arg: String::new(),
        why: e.to_string(),
    })?;
    for arg in overrides {
        let bad = |why: String| ConfigError::Override {
            arg: arg.clone(),
            why,
        };
        let Some((key, value)) = arg.split_once('=') else {
            return Err(bad("expected section.key=value".into()));
        };
        let Some((sections, field)) = key.trim().rsplit_once('.') else {
            return Err(bad("the key must be section.key, e.g. ingest.path".into()));
        };
        let value = value.trim();
        let mut parsed = toml::from_str::<toml::Table>(&format!("v = {value}"))
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_owned()));
        if key.trim() == "ingest.path"
            && let toml::Value::String(s) = &parsed
            && Path::new(s).is_relative()
        {
            let cwd = std::env::current_dir().map_err(|e| bad(e.to_string()))?;
            parsed = toml::Value::String(cwd.join(s).display().to_string());
        }
        // Nested sections by their dotted path, e.g. render.hash.max_resolution.
        let mut sec = &mut table;
        for (depth, name) in sections.split('.').enumerate() {
            let Some(toml::Value::Table(sub)) = sec.get_mut(name) else {
                let path: Vec<&str> = sections.split('.').take(depth + 1).collect();
                return Err(bad(format!("unknown section `{}`", path.join("."))));
            };
            sec = sub;
        }
        sec.insert(field.to_owned(), parsed);
        let checked: Result<PipelineFile, _> = table.clone().try_into();
        if let Err(e) = checked {
            return Err(bad(e.message().trim().to_owned()));
        }
    }
    table
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Override {
            arg: overrides.join(" "),
            why: e.message().to_owned(),
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str, overrides: &[&str]) -> Result<Pipeline, ConfigError> {
        let overrides: Vec<String> = overrides.iter().map(|s| (*s).to_owned()).collect();
        Pipeline::from_toml(text, Path::new("p.toml"), &overrides)
    }

    #[test]
    fn a_bound_names_the_key_the_range_and_the_value() {
        assert_eq!(check("loss.eps", 1e-15, Bound::Positive), Ok(()));
        let (key, why) = check("loss.eps", -2.5, Bound::Positive).unwrap_err();
        assert_eq!(key, "loss.eps");
        assert_eq!(why, "must be a finite number > 0, got -2.5");
        let (_, why) = check("sift_triplets.ratio", 1.1f32, Bound::Fraction).unwrap_err();
        assert_eq!(why, "must be in (0, 1], got 1.1");
        for bound in [
            Bound::Finite,
            Bound::Positive,
            Bound::NonNegative,
            Bound::Fraction,
            Bound::BelowOne,
            Bound::Open,
        ] {
            assert!(check("k", f64::NAN, bound).is_err(), "{bound:?} takes NaN");
            assert!(
                check("k", f64::INFINITY, bound).is_err(),
                "{bound:?} takes inf"
            );
            assert!(check("k", 0.5, bound).is_ok(), "{bound:?} refuses 0.5");
        }
        // The ends of each interval.
        assert!(check("k", 0.0, Bound::NonNegative).is_ok());
        assert!(check("k", 0.0, Bound::Positive).is_err());
        assert!(check("k", 1.0, Bound::Fraction).is_ok());
        assert!(check("k", 0.0, Bound::Fraction).is_err());
        assert!(check("k", 0.0, Bound::BelowOne).is_ok());
        assert!(check("k", 1.0, Bound::BelowOne).is_err());
        assert!(check("k", 1.0, Bound::Open).is_err());
        assert!(check("k", 0.0, Bound::Open).is_err());
    }

    #[test]
    fn unknown_key_names_line_and_key() {
        let Err(e) = load("[ingest]\npath = \".\"\nwidht = 3\n", &[]) else {
            panic!("accepted a typo")
        };
        let msg = e.to_string();
        assert!(msg.starts_with("p.toml:3:"), "{msg}");
        assert!(msg.contains("widht"), "{msg}");
    }

    #[test]
    fn set_overrides_and_validates() -> Result<(), Box<dyn std::error::Error>> {
        let p = load(
            "[ingest]\npath = \".\"\n",
            &["ingest.width=64", "run.seed=7"],
        )?;
        assert_eq!(p.file.ingest.width, Some(64));
        assert_eq!(p.file.run.seed, 7);
        let Err(e) = load("[ingest]\npath = \".\"\n", &["ingest.nope=1"]) else {
            panic!("accepted unknown key")
        };
        assert!(e.to_string().contains("nope"), "{e}");
        let Err(e) = load("[ingest]\npath = \".\"\n", &["ingest.width=0"]) else {
            panic!("accepted width 0")
        };
        assert!(e.to_string().contains("ingest.width"), "{e}");
        // Nested sections by their dotted path.
        let p = load(
            "[ingest]\npath = \".\"\n",
            &["render.hash.max_resolution=512"],
        )?;
        assert_eq!(p.file.render.hash.max_resolution, 512);
        let Err(e) = load("[ingest]\npath = \".\"\n", &["render.nope.levels=4"]) else {
            panic!("accepted an unknown nested section")
        };
        assert!(
            e.to_string().contains("unknown section `render.nope`"),
            "{e}"
        );
        Ok(())
    }

    #[test]
    fn upstream_change_changes_downstream_hashes() -> Result<(), Box<dyn std::error::Error>> {
        let a = load("[ingest]\npath = \".\"\n", &[])?.stage_hashes();
        let b = load("[ingest]\npath = \".\"\nwidth = 32\n", &[])?.stage_hashes();
        let c = load("[ingest]\npath = \".\"\n[run]\nseed = 3\n", &[])?.stage_hashes();
        assert!(Stage::ALL.iter().all(|s| a[s] != b[s]));
        assert_eq!(a[&Stage::ReferenceFrame], c[&Stage::ReferenceFrame]);
        assert_ne!(a[&Stage::PoseNet], c[&Stage::PoseNet]);
        Ok(())
    }
}
