//! Progress of a long command on stderr: on a terminal an `indicatif` bar with the rate and
//! the time left, the per-item lines printed above it; otherwise (a pipe, a CI log) the same
//! lines alone, one per item, with no control characters. stdout is never touched.

use std::io::IsTerminal;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A bar of `len` items, or plain lines.
pub struct Progress {
    bar: Option<ProgressBar>,
}

impl Progress {
    /// A bar over `len` items named `unit` when stderr is a terminal, plain lines otherwise.
    pub fn new(len: u64, unit: &str) -> Self {
        Self::with_bar(std::io::stderr().is_terminal(), len, unit)
    }

    /// As [`Progress::new`], the terminal test given.
    pub fn with_bar(bar: bool, len: u64, unit: &str) -> Self {
        let bar = bar.then(|| {
            let b = ProgressBar::with_draw_target(Some(len), ProgressDrawTarget::stderr());
            let template = format!(
                "{{elapsed_precise}} [{{wide_bar}}] {{pos}}/{{len}} {unit}, {{per_sec}}, ETA {{eta}}"
            );
            b.set_style(
                ProgressStyle::with_template(&template)
                    .unwrap_or_else(|_| ProgressStyle::default_bar())
                    .progress_chars("=> "),
            );
            // Drawn at once, before the first item finishes.
            b.tick();
            b
        });
        Self { bar }
    }

    /// One item done, with its line.
    pub fn done(&self, line: &str) {
        match &self.bar {
            Some(b) => {
                b.println(line);
                b.inc(1);
            }
            None => eprintln!("{line}"),
        }
    }

    /// A line that is not an item (a warning).
    pub fn line(&self, line: &str) {
        match &self.bar {
            Some(b) => b.println(line),
            None => eprintln!("{line}"),
        }
    }

    /// Remove the bar (the lines stay).
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.finish();
    }
}
