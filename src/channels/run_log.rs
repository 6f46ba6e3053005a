//! `/pipeline/log` (foxglove.Log): the run's log lines, kept with its stage files.
//!
//! [`RunLogLayer`], a `tracing` layer that `sanerf-run` installs beside its stderr output,
//! queues every log line that passes the run's filter; each stage file takes the queued lines
//! when it is marked complete ([`super::StageWriter::mark`]: at its end, and for training at
//! every checkpoint), so a line lands in the file that was open when it was logged, or in the
//! next one. Lines logged after the last file closes stay on stderr only. Without the layer
//! (the library's tests, the other tools) nothing is queued.

use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};

use foxglove::messages::Log;
use foxglove::messages::log::Level;
use tracing::field::{Field, Visit};
use tracing_subscriber::layer::Context;

/// Topic of the run's log lines.
pub const LOG_TOPIC: &str = "/pipeline/log";

/// Lines queued at most; beyond it new lines are counted, not kept.
const MAX_PENDING: usize = 100_000;

struct Pending {
    lines: Vec<Log>,
    dropped: u64,
}

static PENDING: Mutex<Pending> = Mutex::new(Pending {
    lines: Vec::new(),
    dropped: 0,
});

/// Whether a [`RunLogLayer`] was made: stage files then take the queued lines.
static ENABLED: AtomicBool = AtomicBool::new(false);

/// Queues the log lines it sees for the next stage file (see the module); made by
/// [`RunLogLayer::new`].
#[derive(Debug)]
pub struct RunLogLayer(());

impl RunLogLayer {
    /// The layer; from now on every stage file marked complete takes the queued lines.
    pub fn new() -> Self {
        ENABLED.store(true, Ordering::Relaxed);
        Self(())
    }
}

impl Default for RunLogLayer {
    fn default() -> Self {
        Self::new()
    }
}

/// The fields of one event: its message, and the `log` crate's origin when it came from there.
#[derive(Default)]
struct Fields {
    message: String,
    target: Option<String>,
    file: Option<String>,
    line: Option<u32>,
}

impl Visit for Fields {
    fn record_str(&mut self, field: &Field, value: &str) {
        match field.name() {
            "message" => self.message = value.to_owned(),
            "log.target" => self.target = Some(value.to_owned()),
            "log.file" => self.file = Some(value.to_owned()),
            _ => self.other(field, &value),
        }
    }

    fn record_u64(&mut self, field: &Field, value: u64) {
        if field.name() == "log.line" {
            self.line = u32::try_from(value).ok();
        } else {
            self.other(field, &value);
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.message = format!("{value:?}");
        } else {
            self.other(field, value);
        }
    }
}

impl Fields {
    fn other(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if !field.name().starts_with("log.") {
            self.message
                .push_str(&format!(" {}={value:?}", field.name()));
        }
    }
}

fn level(l: tracing::Level) -> Level {
    match l {
        tracing::Level::ERROR => Level::Error,
        tracing::Level::WARN => Level::Warning,
        tracing::Level::INFO => Level::Info,
        _ => Level::Debug,
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for RunLogLayer {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let meta = event.metadata();
        let mut f = Fields::default();
        event.record(&mut f);
        let line = Log {
            timestamp: Some(foxglove::messages::Timestamp::now()),
            level: level(*meta.level()) as i32,
            message: f.message,
            name: f.target.unwrap_or_else(|| meta.target().to_owned()),
            file: f
                .file
                .or_else(|| meta.file().map(str::to_owned))
                .unwrap_or_default(),
            line: f.line.or(meta.line()).unwrap_or(0),
        };
        let mut p = PENDING
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if p.lines.len() < MAX_PENDING {
            p.lines.push(line);
        } else {
            p.dropped += 1;
        }
    }
}

/// The queued lines for a stage file: none unless a [`RunLogLayer`] was made.
pub(super) fn take_for_file() -> Vec<Log> {
    if ENABLED.load(Ordering::Relaxed) {
        take_pending()
    } else {
        Vec::new()
    }
}

/// Takes the queued lines, oldest first (with one more line saying how many were dropped,
/// when the queue overflowed).
fn take_pending() -> Vec<Log> {
    let mut p = PENDING
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let mut lines = std::mem::take(&mut p.lines);
    if p.dropped > 0 {
        lines.push(Log {
            level: Level::Warning as i32,
            message: format!(
                "{} log lines were dropped (over {MAX_PENDING} queued)",
                p.dropped
            ),
            name: "sanerf".into(),
            ..Log::default()
        });
        p.dropped = 0;
    }
    lines
}

#[cfg(test)]
mod tests {
    use super::*;
    use tracing_subscriber::layer::SubscriberExt as _;

    #[test]
    fn the_layer_queues_a_line_with_its_fields_level_and_origin() {
        let subscriber = tracing_subscriber::registry().with(RunLogLayer(()));
        tracing::subscriber::with_default(subscriber, || {
            tracing::warn!(step = 3, "a tracing line");
        });
        let lines = take_pending();
        let ours: Vec<&Log> = lines
            .iter()
            .filter(|l| l.message.starts_with("a tracing line"))
            .collect();
        assert_eq!(ours.len(), 1, "{lines:?}");
        assert_eq!(ours[0].message, "a tracing line step=3");
        assert_eq!(ours[0].level, Level::Warning as i32);
        assert!(ours[0].file.ends_with("run_log.rs") && ours[0].line > 0);
        assert!(
            take_pending()
                .iter()
                .all(|l| !l.message.starts_with("a tracing line"))
        );
    }
}
