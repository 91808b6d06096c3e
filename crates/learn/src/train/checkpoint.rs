//! The checkpoint format, written and read here only: the weights under their
//! tensor names, Adam's moments as `adam.m.<name>` / `adam.v.<name>`, and the
//! metadata keys `iteration` and `adam_t` beside the run's own (architecture,
//! settings, configuration). A finished model is the same file without the
//! moments. A run that keeps its moments in bf16 (`TrainConfig::bf16_moments_every`)
//! stores any tensor whose values are all bfloat16 numbers in BF16 (lossless). Writes are atomic
//! (temporary file + rename).

use super::{TrainState, Trainable};
use crate::error::LearnError;
use crate::tensors::{TensorFile, write_compact, write_f32};
use std::collections::BTreeMap;
use std::path::Path;

impl<M: Trainable> TrainState<M> {
    /// The state as named tensors: `<param>`, and with the optimizer
    /// `adam.m.<param>`, `adam.v.<param>`.
    pub fn tensors(&self, with_optimizer: bool) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut out = self.net.named_params();
        if with_optimizer {
            let shapes: Vec<(String, Vec<usize>)> =
                out.iter().map(|(n, s, _)| (n.clone(), s.clone())).collect();
            for ((n, s), (m, v)) in shapes.iter().zip(self.adam.m.iter().zip(&self.adam.v)) {
                out.push((format!("adam.m.{n}"), s.clone(), m.clone()));
                out.push((format!("adam.v.{n}"), s.clone(), v.clone()));
            }
        }
        out
    }

    /// Writes the state to `path` with `meta` (plus `iteration`, `adam_t` and the
    /// network's own settings); `with_optimizer` false writes a model file.
    pub fn save(
        &self,
        path: &Path,
        with_optimizer: bool,
        meta: &BTreeMap<String, String>,
    ) -> Result<(), LearnError> {
        let mut m = meta.clone();
        m.insert("iteration".into(), self.iteration.to_string());
        m.insert("adam_t".into(), self.adam.t.to_string());
        m.extend(self.net.metadata());
        let tensors = self.tensors(with_optimizer);
        if with_optimizer && self.adam.moments_in_bf16 {
            // Moments that the run keeps in bf16 are stored in bf16, exactly
            // (where they were rounded since the last update).
            write_compact(path, &tensors, m)
        } else {
            write_f32(path, &tensors, m)
        }
    }

    /// Restores a state written by [`TrainState::save`] with the optimizer.
    pub fn from_checkpoint(file: &TensorFile) -> Result<TrainState<M>, LearnError> {
        let net = M::from_tensors(file)?;
        let mut st = TrainState::new(net);
        let names: Vec<String> = st.net.named_params().into_iter().map(|p| p.0).collect();
        for (i, n) in names.iter().enumerate() {
            st.adam.m[i] = file.any(&format!("adam.m.{n}"))?.data.clone();
            st.adam.v[i] = file.any(&format!("adam.v.{n}"))?.data.clone();
        }
        let num = |k: &str| {
            file.metadata
                .get(k)
                .and_then(|v| v.parse::<u64>().ok())
                .ok_or_else(|| LearnError::Metadata(format!("checkpoint metadata lacks {k}")))
        };
        st.iteration = num("iteration")?;
        st.adam.t = num("adam_t")?;
        Ok(st)
    }

    /// Loads the checkpoint at `path` if its metadata `keys` equal `meta`'s (the
    /// same run); an error names the file otherwise.
    pub fn resume(
        path: &Path,
        meta: &BTreeMap<String, String>,
        keys: &[&str],
    ) -> Result<TrainState<M>, LearnError> {
        let file = TensorFile::read(path)?;
        if keys.iter().any(|k| file.metadata.get(*k) != meta.get(*k)) {
            return Err(LearnError::Metadata(format!(
                "checkpoint was made with other settings ({})",
                file.metadata.get("config").cloned().unwrap_or_default()
            ))
            .in_file(path));
        }
        Self::from_checkpoint(&file).map_err(|e| e.in_file(path))
    }
}
