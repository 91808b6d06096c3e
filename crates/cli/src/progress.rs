//! Progress bars for work longer than a second (hidden when stderr is not a
//! terminal or with `--json`).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `len` items labelled `what`.
pub fn bar(len: u64, what: &str, quiet: bool) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:32}] {pos}/{len} ({elapsed}, eta {eta})")
            .expect("valid template")
            .progress_chars("=> "),
    );
    pb.set_message(what.to_owned());
    pb
}

/// A bar as the library's progress reports.
pub struct Bar(pub ProgressBar);

impl micelle_sim::Progress for Bar {
    fn length(&self, n: u64) {
        self.0.set_length(n);
    }
    fn advance(&self, n: u64) {
        self.0.inc(n);
    }
    fn message(&self, msg: &str) {
        self.0.set_message(msg.to_owned());
    }
    fn warn(&self, msg: &str) {
        // A hidden bar (--json, no terminal) prints nothing: warnings go to
        // stderr themselves.
        if self.0.is_hidden() {
            eprintln!("warning: {msg}");
        } else {
            self.0.println(format!("warning: {msg}"));
        }
    }
}
