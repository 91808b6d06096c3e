//! Named f32 tensors in safetensors files (the published weights, golden vectors,
//! our models): reading with dtype conversion and writing with metadata.

use crate::error::LearnError;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use std::collections::BTreeMap;
use std::path::Path;

/// A tensor read as f32 (or as integers where the file stores them).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values in row-major order, converted to f32 (f64 files are rounded).
    pub data: Vec<f32>,
    /// The values as i64 when the file stores an integer dtype.
    pub ints: Option<Vec<i64>>,
    /// The values as f64 when the file stores f64 (oracle tensors).
    pub f64s: Option<Vec<f64>>,
}

/// All tensors of a safetensors file plus its `__metadata__`.
#[derive(Clone, Debug, Default)]
pub struct TensorFile {
    /// Tensors by name.
    pub tensors: BTreeMap<String, Tensor>,
    /// String metadata.
    pub metadata: BTreeMap<String, String>,
}

fn convert(name: &str, view: &TensorView<'_>) -> Result<Tensor, LearnError> {
    let b = view.data();
    let shape = view.shape().to_vec();
    let t = match view.dtype() {
        Dtype::F32 => Tensor {
            shape,
            data: b
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            ints: None,
            f64s: None,
        },
        Dtype::BF16 => Tensor {
            shape,
            data: b
                .chunks_exact(2)
                .map(|c| crate::bf16::from_bf16(u16::from_le_bytes([c[0], c[1]])))
                .collect(),
            ints: None,
            f64s: None,
        },
        Dtype::F64 => {
            let v: Vec<f64> = b
                .chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            Tensor {
                shape,
                data: v.iter().map(|&x| x as f32).collect(),
                ints: None,
                f64s: Some(v),
            }
        }
        Dtype::I32 => {
            let v: Vec<i64> = b
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as i64)
                .collect();
            Tensor {
                shape,
                data: v.iter().map(|&x| x as f32).collect(),
                ints: Some(v),
                f64s: None,
            }
        }
        Dtype::I64 => {
            let v: Vec<i64> = b
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect();
            Tensor {
                shape,
                data: v.iter().map(|&x| x as f32).collect(),
                ints: Some(v),
                f64s: None,
            }
        }
        d => {
            return Err(LearnError::Dtype {
                name: name.to_owned(),
                dtype: format!("{d:?}"),
            });
        }
    };
    Ok(t)
}

impl TensorFile {
    /// Reads a safetensors file; errors name the file.
    pub fn read(path: &Path) -> Result<TensorFile, LearnError> {
        let bytes = std::fs::read(path).map_err(|error| LearnError::Io {
            path: path.to_owned(),
            error,
        })?;
        Self::parse(&bytes).map_err(|e| e.in_file(path))
    }

    /// Parses safetensors bytes.
    pub fn parse(bytes: &[u8]) -> Result<TensorFile, LearnError> {
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| LearnError::Safetensors(e.to_string()))?;
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| LearnError::Safetensors(e.to_string()))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            tensors.insert(name.clone(), convert(&name, &view)?);
        }
        let metadata = meta
            .metadata()
            .clone()
            .unwrap_or_default()
            .into_iter()
            .collect();
        Ok(TensorFile { tensors, metadata })
    }

    /// The tensor `name` with the given shape.
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&Tensor, LearnError> {
        let t = self.any(name)?;
        if t.shape != shape {
            return Err(LearnError::Shape {
                name: name.to_owned(),
                found: t.shape.clone(),
                expected: shape.to_vec(),
            });
        }
        Ok(t)
    }

    /// The tensor `name`, any shape.
    pub fn any(&self, name: &str) -> Result<&Tensor, LearnError> {
        self.tensors
            .get(name)
            .ok_or_else(|| LearnError::MissingTensor(name.to_owned()))
    }
}

/// Writes f32 tensors and string metadata as a safetensors file (atomically).
pub fn write_f32(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: BTreeMap<String, String>,
) -> Result<(), LearnError> {
    write(path, tensors, metadata, false)
}

/// [`write_f32`], but a tensor whose every value is a bfloat16 number is stored
/// as BF16: lossless, half the bytes (checkpoints whose Adam moments the
/// trainer keeps in bf16, `TrainConfig::bf16_moments_every`). Readers convert it
/// back to the same f32 values.
pub fn write_compact(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: BTreeMap<String, String>,
) -> Result<(), LearnError> {
    write(path, tensors, metadata, true)
}

fn write(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: BTreeMap<String, String>,
    compact: bool,
) -> Result<(), LearnError> {
    use crate::bf16::{from_bf16, to_bf16};
    let exact_bf16 = |d: &[f32]| {
        d.iter()
            .all(|&v| from_bf16(to_bf16(v)).to_bits() == v.to_bits())
    };
    let encoded: Vec<(Dtype, Vec<u8>)> = tensors
        .iter()
        .map(|(_, _, d)| {
            if compact && exact_bf16(d) {
                let b = d.iter().flat_map(|&v| to_bf16(v).to_le_bytes()).collect();
                (Dtype::BF16, b)
            } else {
                (Dtype::F32, d.iter().flat_map(|v| v.to_le_bytes()).collect())
            }
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .zip(&encoded)
        .map(|((n, s, _), (dtype, b))| {
            TensorView::new(*dtype, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| LearnError::Safetensors(format!("{n}: {e}")))
        })
        .collect::<Result<_, _>>()?;
    let data = safetensors::serialize(views, Some(metadata.into_iter().collect()))
        .map_err(|e| LearnError::Safetensors(e.to_string()).in_file(path))?;
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        path.file_name().and_then(|n| n.to_str()).unwrap_or("model"),
        std::process::id()
    ));
    std::fs::write(&tmp, &data)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|error| {
            let _ = std::fs::remove_file(&tmp);
            LearnError::Io {
                path: path.to_owned(),
                error,
            }
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compact_files_store_bf16_numbers_in_bf16_and_read_back_the_same_values() {
        let dir = std::env::temp_dir().join(format!("micelle-tensors-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bf16_numbers: Vec<f32> = (0..64).map(|i| (i as f32 - 20.0) * 0.5).collect();
        let other: Vec<f32> = (0..64).map(|i| 0.1 + i as f32 * 1e-3).collect();
        let tensors = vec![
            ("a".to_owned(), vec![8, 8], bf16_numbers),
            ("b".to_owned(), vec![64], other),
        ];
        let (plain, compact) = (
            dir.join("plain.safetensors"),
            dir.join("compact.safetensors"),
        );
        write_f32(&plain, &tensors, BTreeMap::new()).unwrap();
        write_compact(&compact, &tensors, BTreeMap::new()).unwrap();
        let size = |p: &Path| std::fs::metadata(p).unwrap().len();
        // Only `a` halves: 64 values of 4 bytes become 2.
        assert_eq!(size(&plain) - size(&compact), 128);
        for p in [&plain, &compact] {
            let f = TensorFile::read(p).unwrap();
            for (name, shape, data) in &tensors {
                let t = f.get(name, shape).unwrap();
                let bits = |d: &[f32]| d.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&t.data), bits(data), "{name} in {}", p.display());
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
