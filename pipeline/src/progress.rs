//! Progress reporting: indicatif bars on a terminal, nothing (and plain log lines from the
//! runner) otherwise.
//!
//! The runner owns a [`Bars`] for the whole run: one bar per stage counting its jobs (scenes),
//! and one transient bar per running job that the stage drives through its [`Progress`]
//! handle (`set_length`, `inc`). When stderr is not a terminal, or with `-q`, every bar is
//! hidden and the runner logs one line per finished job instead; without `-q`, a running job
//! also logs a progress line every 30 s (`AFFMAP_PROGRESS_SECS` sets another interval):
//! `featurise[room_03]: 1.2M/1.9M poses (61%, 40k/s, eta 17s)`.

use std::collections::BTreeMap;
use std::io::IsTerminal as _;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A stage's handle on its own progress bar. Cheap to clone; a no-op when hidden.
#[derive(Clone, Debug)]
pub struct Progress {
    bar: ProgressBar,
    unit: Arc<Mutex<String>>,
}

impl Progress {
    /// A handle that draws nothing.
    pub fn hidden() -> Self {
        Self {
            bar: ProgressBar::hidden(),
            unit: Arc::default(),
        }
    }
    /// Set the total amount of work, in `unit`s (e.g. "poses", "messages").
    pub fn set_length(&self, len: u64, unit: &str) {
        self.bar.set_length(len);
        self.bar.set_position(0);
        self.bar.set_style(job_style(unit));
        self.bar.reset_eta();
        self.bar.reset_elapsed();
        if let Ok(mut u) = self.unit.lock() {
            unit.clone_into(&mut u);
        }
    }
    /// `label: pos/len unit (pct, rate, eta)`, for the log.
    fn line(&self, label: &str) -> String {
        let pos = self.bar.position();
        let unit = self.unit.lock().map(|u| u.clone()).unwrap_or_default();
        match self.bar.length().filter(|l| *l > 0) {
            Some(len) => {
                let pct = 100 * pos / len;
                // The mean rate since the length was set: indicatif's smoothed estimate is
                // meaningless when each step takes minutes.
                let elapsed = self.bar.elapsed().as_secs_f64();
                let rate = if elapsed > 0.0 {
                    pos as f64 / elapsed
                } else {
                    0.0
                };
                let eta = if rate > 0.0 && pos > 0 {
                    format!(", eta {}", secs((len.saturating_sub(pos)) as f64 / rate))
                } else {
                    String::new()
                };
                let rate = if rate >= 1.0 || pos == 0 {
                    format!("{}/s", count(rate as u64))
                } else if rate * 60.0 >= 1.0 {
                    format!("{:.1}/min", rate * 60.0)
                } else {
                    format!("{:.1}/h", rate * 3600.0)
                };
                format!(
                    "{label}: {}/{} {unit} ({pct}%, {rate}{eta})",
                    count(pos),
                    count(len)
                )
            }
            None => format!(
                "{label}: running for {}",
                secs(self.bar.elapsed().as_secs_f64())
            ),
        }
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

/// `1.2M`, `40k`, `812`.
fn count(n: u64) -> String {
    #[allow(clippy::cast_precision_loss)]
    let f = n as f64;
    if n >= 1_000_000 {
        format!("{:.1}M", f / 1e6)
    } else if n >= 10_000 {
        format!("{:.0}k", f / 1e3)
    } else {
        n.to_string()
    }
}

/// `17s`, `4m05s`, `1h02m`.
fn secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s < 60 {
        format!("{s}s")
    } else if s < 3600 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    }
}

/// The running jobs a log ticker reports on.
type Running = Arc<Mutex<BTreeMap<String, Progress>>>;

/// All bars of one run.
pub struct Bars {
    multi: MultiProgress,
    visible: bool,
    /// Without bars (and without `-q`): the running jobs and the ticker that logs them.
    logged: Option<(Running, std::sync::mpsc::Sender<()>)>,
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
        let logged = (!visible && !quiet).then(|| {
            let running: Running = Arc::default();
            let (stop, stopped) = std::sync::mpsc::channel::<()>();
            let every = std::env::var("AFFMAP_PROGRESS_SECS")
                .ok()
                .and_then(|v| v.parse::<f64>().ok())
                .filter(|v| *v > 0.0)
                .map_or(Duration::from_secs(30), Duration::from_secs_f64);
            let jobs = Arc::clone(&running);
            let _ = std::thread::Builder::new()
                .name("affmap-progress".into())
                .spawn(move || {
                    while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) =
                        stopped.recv_timeout(every)
                    {
                        let lines: Vec<String> = jobs
                            .lock()
                            .map(|m| m.iter().map(|(l, p)| p.line(l)).collect())
                            .unwrap_or_default();
                        for l in lines {
                            tracing::info!("{l}");
                        }
                    }
                });
            (running, stop)
        });
        Self {
            multi: MultiProgress::with_draw_target(target),
            visible,
            logged,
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
        let p = Progress {
            bar,
            unit: Arc::default(),
        };
        if let Some((running, _)) = &self.logged
            && let Ok(mut m) = running.lock()
        {
            m.insert(label.to_owned(), p.clone());
        }
        p
    }
    /// Remove a finished job's bar.
    pub fn finish_job(&self, p: &Progress) {
        p.bar.finish_and_clear();
        self.multi.remove(&p.bar);
        if let Some((running, _)) = &self.logged
            && let Ok(mut m) = running.lock()
        {
            m.retain(|_, q| !Arc::ptr_eq(&q.unit, &p.unit));
        }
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
