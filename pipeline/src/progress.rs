//! Progress reporting: indicatif bars on a terminal, nothing (and plain log lines from the
//! runner) otherwise.
//!
//! The runner owns a [`Bars`] for the whole run: one bar per stage counting its jobs (scenes),
//! and one transient bar per running job that the stage drives through its [`Progress`]
//! handle (`set_length`, `inc`). When stderr is not a terminal, or with `-q`, every bar is
//! hidden and the runner logs one line per finished job instead.

use std::io::IsTerminal as _;
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A stage's handle on its own progress bar. Cheap to clone; a no-op when hidden.
#[derive(Clone, Debug)]
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A handle that draws nothing.
    pub fn hidden() -> Self {
        Self {
            bar: ProgressBar::hidden(),
        }
    }
    /// Set the total amount of work, in `unit`s (e.g. "poses", "messages").
    pub fn set_length(&self, len: u64, unit: &str) {
        self.bar.set_length(len);
        self.bar.set_position(0);
        self.bar.set_style(job_style(unit));
        self.bar.reset_eta();
    }
    /// Advance by `n` units.
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
    }
    /// Replace the message shown after the bar.
    pub fn set_message(&self, msg: impl Into<String>) {
        self.bar.set_message(msg.into());
    }
}

fn job_style(unit: &str) -> ProgressStyle {
    let template = format!(
        "  {{prefix:>24.dim}} [{{bar:30}}] {{human_pos}}/{{human_len}} {unit} \
         ({{per_sec}}, eta {{eta}}) {{msg}}"
    );
    ProgressStyle::with_template(&template)
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ")
}

fn stage_style() -> ProgressStyle {
    ProgressStyle::with_template(
        "{prefix:>26.bold} [{bar:30.cyan}] {pos}/{len} jobs ({elapsed}, eta {eta}) {msg}",
    )
    .unwrap_or_else(|_| ProgressStyle::default_bar())
    .progress_chars("=> ")
}

/// All bars of one run.
pub struct Bars {
    multi: MultiProgress,
    visible: bool,
}

impl Bars {
    /// Bars on stderr when it is a terminal and `quiet` is off; hidden otherwise.
    pub fn new(quiet: bool) -> Self {
        let visible = !quiet && std::io::stderr().is_terminal();
        let target = if visible {
            ProgressDrawTarget::stderr_with_hz(10)
        } else {
            ProgressDrawTarget::hidden()
        };
        Self {
            multi: MultiProgress::with_draw_target(target),
            visible,
        }
    }
    /// Whether bars are drawn (otherwise the runner logs plain lines).
    pub fn visible(&self) -> bool {
        self.visible
    }
    /// A bar for a stage with `jobs` jobs.
    pub fn stage(&self, name: &str, jobs: u64) -> ProgressBar {
        let bar = self.multi.add(ProgressBar::new(jobs));
        bar.set_style(stage_style());
        bar.set_prefix(name.to_owned());
        if self.visible {
            bar.enable_steady_tick(Duration::from_millis(200));
        }
        bar
    }
    /// A transient bar for one running job, labelled `label`.
    pub fn job(&self, label: &str) -> Progress {
        let bar = self.multi.add(ProgressBar::new_spinner());
        bar.set_style(job_style("items"));
        bar.set_prefix(label.to_owned());
        Progress { bar }
    }
    /// Remove a finished job's bar.
    pub fn finish_job(&self, p: &Progress) {
        p.bar.finish_and_clear();
        self.multi.remove(&p.bar);
    }
}

static ACTIVE: std::sync::Mutex<Option<MultiProgress>> = std::sync::Mutex::new(None);

impl Bars {
    /// Route log lines through these bars while they are drawn (see [`LogWriter`]).
    pub fn activate(&self) {
        if self.visible
            && let Ok(mut a) = ACTIVE.lock()
        {
            *a = Some(self.multi.clone());
        }
    }
}

impl Drop for Bars {
    fn drop(&mut self) {
        if let Ok(mut a) = ACTIVE.lock() {
            *a = None;
        }
    }
}

/// A `tracing` writer that prints above the progress bars while they are drawn, and to stderr
/// otherwise, so log lines never tear the bars.
#[derive(Default)]
pub struct LogWriter {
    buf: Vec<u8>,
}

impl std::io::Write for LogWriter {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        if self.buf.is_empty() {
            return;
        }
        let text = String::from_utf8_lossy(&self.buf);
        let text = text.trim_end_matches('\n');
        let multi = ACTIVE.lock().ok().and_then(|a| a.clone());
        match multi {
            Some(m) => {
                let _ = m.println(text);
            }
            None => {
                use std::io::Write as _;
                let _ = writeln!(std::io::stderr(), "{text}");
            }
        }
    }
}

/// The [`tracing_subscriber::fmt::MakeWriter`] for [`LogWriter`].
pub fn make_log_writer() -> LogWriter {
    LogWriter::default()
}
