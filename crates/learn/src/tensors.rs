//! Named f32 tensors in safetensors files (the published weights, golden vectors,
//! our models): reading with dtype conversion and writing with metadata.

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

fn convert(view: &TensorView<'_>) -> Result<Tensor, String> {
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
        d => return Err(format!("unsupported dtype {d:?}")),
    };
    Ok(t)
}

impl TensorFile {
    /// Reads a safetensors file; errors name the file.
    pub fn read(path: &Path) -> Result<TensorFile, String> {
        let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
        Self::parse(&bytes).map_err(|e| format!("{}: {e}", path.display()))
    }

    /// Parses safetensors bytes.
    pub fn parse(bytes: &[u8]) -> Result<TensorFile, String> {
        let (_, meta) = SafeTensors::read_metadata(bytes)
            .map_err(|e| format!("not a safetensors file ({e})"))?;
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| format!("not a safetensors file ({e})"))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            tensors.insert(
                name.clone(),
                convert(&view).map_err(|e| format!("tensor {name}: {e}"))?,
            );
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
    pub fn get(&self, name: &str, shape: &[usize]) -> Result<&Tensor, String> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| format!("missing tensor {name:?}"))?;
        if t.shape != shape {
            return Err(format!(
                "tensor {name:?} has shape {:?}, expected {shape:?}",
                t.shape
            ));
        }
        Ok(t)
    }

    /// The tensor `name`, any shape.
    pub fn any(&self, name: &str) -> Result<&Tensor, String> {
        self.tensors
            .get(name)
            .ok_or_else(|| format!("missing tensor {name:?}"))
    }
}

/// Writes f32 tensors and string metadata as a safetensors file (atomically).
pub fn write_f32(
    path: &Path,
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: BTreeMap<String, String>,
) -> Result<(), String> {
    let bytes: Vec<Vec<u8>> = tensors
        .iter()
        .map(|(_, _, d)| d.iter().flat_map(|v| v.to_le_bytes()).collect())
        .collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((n, s, _), b)| {
            TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| format!("{n}: {e}"))
        })
        .collect::<Result<_, _>>()?;
    let data = safetensors::serialize(views, Some(metadata.into_iter().collect()))
        .map_err(|e| format!("{}: {e}", path.display()))?;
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
        .map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            format!("{}: {e}", path.display())
        })
}
