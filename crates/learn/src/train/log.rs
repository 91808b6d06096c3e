//! The loss log of a run, one row per iteration, kept beside the checkpoint as
//! CSV (`iteration,loss,lr,seconds,scale_loss`) and read back on resume.

use crate::error::LearnError;
use std::path::Path;

/// One logged iteration.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossRow {
    /// Iterations completed.
    pub iteration: u64,
    /// Total loss of the batch.
    pub loss: f64,
    /// Learning rate used.
    pub lr: f32,
    /// Seconds of training so far (over resumes).
    pub seconds: f64,
    /// The scale cross-entropy part of `loss` (0 for CConv).
    pub scale_loss: f64,
}

/// The rows of a run.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LossLog {
    /// Rows in iteration order.
    pub rows: Vec<LossRow>,
}

const HEADER: &str = "iteration,loss,lr,seconds,scale_loss";

impl LossLog {
    /// The CSV text.
    pub fn to_csv(&self) -> String {
        let mut text = format!("{HEADER}\n");
        for r in &self.rows {
            text.push_str(&format!(
                "{},{},{},{},{}\n",
                r.iteration, r.loss, r.lr, r.seconds, r.scale_loss
            ));
        }
        text
    }

    /// Reads the rows of `path` up to iteration `upto` (the checkpoint's); a
    /// missing file is an empty log, a malformed row an error naming the line.
    pub fn read(path: &Path, upto: u64) -> Result<LossLog, LearnError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(LossLog::default()),
            Err(error) => {
                return Err(LearnError::Io {
                    path: path.to_owned(),
                    error,
                });
            }
        };
        let mut rows = Vec::new();
        for (k, line) in text.lines().enumerate().skip(1) {
            let v: Vec<&str> = line.split(',').collect();
            let bad = || LearnError::Metadata(format!("line {}: not a loss row", k + 1));
            let field = |i: usize| v.get(i).copied().ok_or_else(bad);
            let row = LossRow {
                iteration: field(0)?.parse().map_err(|_| bad())?,
                loss: field(1)?.parse().map_err(|_| bad())?,
                lr: field(2)?.parse().map_err(|_| bad())?,
                seconds: field(3)?.parse().map_err(|_| bad())?,
                scale_loss: v.get(4).and_then(|c| c.parse().ok()).unwrap_or(0.0),
            };
            if row.iteration <= upto {
                rows.push(row);
            }
        }
        Ok(LossLog { rows })
    }

    /// Mean loss of the last `k` rows (0 when empty).
    pub fn tail_mean(&self, k: usize) -> f64 {
        let tail = &self.rows[self.rows.len().saturating_sub(k)..];
        tail.iter().map(|r| r.loss).sum::<f64>() / tail.len().max(1) as f64
    }
}
