//! The run's progress bar: episodes done, steps/s and running TC, on stderr, hidden when
//! stderr is not a terminal (logs and CI stay clean).
use std::io::IsTerminal;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

pub struct RunProgress {
    bar: ProgressBar,
    started: Instant,
}

impl RunProgress {
    pub fn new(episodes: usize, enabled: bool) -> Self {
        let target = if enabled && std::io::stderr().is_terminal() {
            ProgressDrawTarget::stderr()
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(episodes as u64), target);
        bar.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} episodes {msg} [{elapsed_precise}]")
                .expect("static template"),
        );
        Self {
            bar,
            started: Instant::now(),
        }
    }

    pub fn update(&self, done: usize, steps: u64, correct: usize) {
        let secs = self.started.elapsed().as_secs_f64().max(1e-9);
        let tc = if done > 0 {
            correct as f64 / done as f64 * 100.0
        } else {
            0.0
        };
        self.bar.set_position(done as u64);
        self.bar
            .set_message(format!("{:.0} steps/s TC {tc:.1}", steps as f64 / secs));
    }

    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
