//! Progress on stderr for long work (indicatif draws nothing when stderr is not a terminal, so
//! logs and scripts stay quiet).

use std::time::Duration;

use indicatif::{ProgressBar, ProgressStyle};

/// A spinner with a running message.
pub fn spinner(label: &str) -> ProgressBar {
    let bar = ProgressBar::new_spinner().with_prefix(label.to_owned());
    if let Ok(style) = ProgressStyle::with_template("{spinner} {prefix} {elapsed_precise} {msg}") {
        bar.set_style(style);
    }
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}
