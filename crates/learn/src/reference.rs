//! Checks against golden vectors made with Open3D's ContinuousConv and the
//! published weights, in the safetensors format of `shared/reference/cconv/`
//! (its README gives the tensors and the tolerances used here):
//!
//! - `cconv_layer` files: one layer — output, dL/dfeatures, dL/dkernel, dL/dbias,
//!   the neighbour sets and window values;
//! - `network_step` files: one network step — every intermediate, the neighbour
//!   counts, the output, and a 5-step rollout.

use crate::bf16::Precision;
use crate::cconv::geometry::{
    ConvConfig, ConvGeometry, CoordinateMapping, Radius, radius_of_extent,
};
use crate::cconv::op::{ConvWeights, conv_backward, conv_forward};
use crate::cconv_net::CConvNet;
use crate::error::LearnError;
use crate::tensors::{Tensor, TensorFile};
use serde::Serialize;
use std::path::Path;

/// One compared tensor.
#[derive(Clone, Debug, Serialize)]
pub struct CaseResult {
    /// File name.
    pub file: String,
    /// Tensor (or check) name.
    pub tensor: String,
    /// Largest absolute difference.
    pub max_abs: f64,
    /// `max_abs / max|reference|`.
    pub max_rel: f64,
    /// The tolerance applied.
    pub tolerance: f64,
    /// Whether the tolerance holds.
    pub pass: bool,
    /// Meaning of the tolerance: "abs" or "rel" (to the reference's max |value|).
    pub kind: &'static str,
}

fn compare(
    file: &str,
    name: &str,
    got: &[f32],
    want: &Tensor,
    tolerance: f64,
    kind: &'static str,
) -> CaseResult {
    let scale = want
        .data
        .iter()
        .fold(0f64, |m, v| m.max(v.abs() as f64))
        .max(1e-30);
    let max_abs = if got.len() != want.data.len() {
        f64::INFINITY
    } else {
        got.iter()
            .zip(&want.data)
            .fold(0f64, |m, (a, b)| m.max((*a as f64 - *b as f64).abs()))
    };
    let max_rel = max_abs / scale;
    let pass = match kind {
        "abs" => max_abs <= tolerance,
        _ => max_rel <= tolerance,
    };
    CaseResult {
        file: file.into(),
        tensor: name.into(),
        max_abs,
        max_rel,
        tolerance,
        pass,
        kind,
    }
}

fn exact(file: &str, name: &str, mismatches: usize) -> CaseResult {
    CaseResult {
        file: file.into(),
        tensor: name.into(),
        max_abs: mismatches as f64,
        max_rel: mismatches as f64,
        tolerance: 0.0,
        pass: mismatches == 0,
        kind: "abs",
    }
}

fn flat3(t: &Tensor) -> Vec<[f32; 3]> {
    t.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Reads the JSON `config` metadata into a layer configuration.
fn layer_config(meta: &serde_json::Value) -> Result<ConvConfig, LearnError> {
    let mut cfg = ConvConfig::default();
    if let Some(k) = meta["kernel_size"].as_array() {
        let v: Vec<usize> = k
            .iter()
            .filter_map(|x| x.as_u64().map(|x| x as usize))
            .collect();
        if v.len() != 3 {
            return Err(LearnError::Reference(
                "config kernel_size must have 3 entries".into(),
            ));
        }
        cfg.kernel_size = [v[0], v[1], v[2]];
    }
    if let Some(m) = meta["coordinate_mapping"].as_str() {
        cfg.mapping = CoordinateMapping::parse(m)
            .ok_or_else(|| LearnError::Reference(format!("unknown coordinate mapping {m:?}")))?;
    }
    if let Some(b) = meta["align_corners"].as_bool() {
        cfg.align_corners = b;
    }
    if let Some(b) = meta["normalize"].as_bool() {
        cfg.normalize = b;
    }
    if let Some(b) = meta["radius_search_ignore_query_points"].as_bool() {
        cfg.ignore_query_point = b;
    }
    cfg.window = match &meta["window"] {
        serde_json::Value::Bool(b) => *b,
        serde_json::Value::Null => cfg.window,
        serde_json::Value::String(s) => !s.is_empty() && s != "none",
        _ => true,
    };
    Ok(cfg)
}

fn config_of(file: &TensorFile) -> Result<serde_json::Value, LearnError> {
    match file.metadata.get("config") {
        Some(c) => serde_json::from_str(c)
            .map_err(|e| LearnError::Metadata(format!("config metadata is not JSON ({e})"))),
        None => Ok(serde_json::Value::Null),
    }
}

/// Checks a `cconv_layer` file.
pub fn check_layer(name: &str, file: &TensorFile) -> Result<Vec<CaseResult>, LearnError> {
    let cfg = layer_config(&config_of(file)?)?;
    let inp = flat3(file.any("inp_positions")?);
    let out = flat3(file.any("out_positions")?);
    let feats = file.any("inp_features")?;
    let cin = feats
        .shape
        .get(1)
        .copied()
        .ok_or_else(|| LearnError::Reference("inp_features must be 2-D".into()))?;
    let kernel = file.any("kernel")?;
    let cout = *kernel
        .shape
        .last()
        .ok_or_else(|| LearnError::Reference("kernel has no shape".into()))?;
    let bias = file.get("bias", &[cout])?;
    let extent = file
        .any("extent")?
        .data
        .first()
        .copied()
        .ok_or_else(|| LearnError::Reference("extent is empty".into()))?;
    let grad_out = file.get("grad_out_features", &[out.len(), cout])?;
    let geom = ConvGeometry::build(&inp, &out, Radius::Fixed(radius_of_extent(extent)), &cfg);
    let mut y = vec![0f32; out.len() * cout];
    conv_forward(
        &geom,
        &feats.data,
        ConvWeights::new(&kernel.data, &bias.data, cin, cout),
        &mut y,
        Precision::F32,
    );
    let g = conv_backward(
        &geom,
        &feats.data,
        ConvWeights::new(&kernel.data, &[], cin, cout),
        &grad_out.data,
        true,
        Precision::F32,
    );
    let mut res = vec![
        compare(
            name,
            "out_features",
            &y,
            file.any("out_features")?,
            1e-5,
            "rel",
        ),
        compare(
            name,
            "grad_inp_features",
            &g.feats,
            file.any("grad_inp_features")?,
            2e-5,
            "rel",
        ),
        compare(
            name,
            "grad_kernel",
            &g.kernel,
            file.any("grad_kernel")?,
            2e-5,
            "rel",
        ),
        compare(
            name,
            "grad_bias",
            &g.bias,
            file.any("grad_bias")?,
            2e-5,
            "rel",
        ),
    ];
    if let (Ok(idx), Ok(splits)) = (
        file.any("neighbors_index"),
        file.any("neighbors_row_splits"),
    ) {
        let (idx, splits) = (
            idx.ints.clone().unwrap_or_default(),
            splits.ints.clone().unwrap_or_default(),
        );
        let mut mismatches = 0;
        let mut imp_got = Vec::new();
        let mut imp_want = Vec::new();
        let want_imp = file.any("neighbors_importance").ok();
        for q in 0..out.len() {
            let (a, b) = (splits[q] as usize, splits[q + 1] as usize);
            let mut theirs: Vec<(i64, usize)> = (a..b).map(|s| (idx[s], s)).collect();
            theirs.sort_unstable();
            let ours: Vec<u32> = {
                let mut v = geom.neighbors.neighbors(q).to_vec();
                v.sort_unstable();
                v
            };
            if ours.len() != theirs.len() || ours.iter().zip(&theirs).any(|(o, t)| *o as i64 != t.0)
            {
                mismatches += 1;
                continue;
            }
            if let Some(w) = want_imp {
                let r2 = radius_of_extent(extent).powi(2);
                let mut row: Vec<(u32, f32)> = geom
                    .neighbors
                    .neighbors(q)
                    .iter()
                    .zip(geom.neighbors.distances_sq(q))
                    .map(|(&i, &d2)| (i, crate::cconv::geometry::window(d2 / r2)))
                    .collect();
                row.sort_unstable_by_key(|x| x.0);
                for ((_, s), (_, wv)) in theirs.iter().zip(&row) {
                    imp_want.push(w.data[*s]);
                    imp_got.push(*wv);
                }
            }
        }
        res.push(exact(name, "neighbor_sets (mismatching rows)", mismatches));
        if !imp_want.is_empty() {
            let t = Tensor {
                shape: vec![imp_want.len()],
                data: imp_want,
                ints: None,
                f64s: None,
            };
            res.push(compare(
                name,
                "neighbors_importance",
                &imp_got,
                &t,
                1e-6,
                "abs",
            ));
        }
    }
    Ok(res)
}

/// Checks a `network_step` file.
pub fn check_network_step(name: &str, file: &TensorFile) -> Result<Vec<CaseResult>, LearnError> {
    let mut net = CConvNet::from_tensors(file, "param.")?;
    let config = config_of(file)?;
    if let Some(dt) = config["timestep_s"].as_f64() {
        net.dt = dt as f32;
    }
    if let Some(e) = config["filter_extent_m"].as_f64() {
        net.extent = e as f32;
    }
    let pos = flat3(file.any("input.pos")?);
    let vel = flat3(file.any("input.vel")?);
    let bx = flat3(file.any("input.box")?);
    let bn = flat3(file.any("input.box_normals")?);
    let walls = net.wall_grid(&bx);
    let out = net.step(&pos, &vel, &bx, &bn, &walls);
    let t = &out.trace;
    let f3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let mut res = Vec::new();
    let inter: [(&str, Vec<f32>); 11] = [
        ("intermediate.pos_pred", f3(&t.pos_pred)),
        ("intermediate.vel_pred", f3(&t.vel_pred)),
        ("intermediate.fluid_feats", t.fluid_feats.to_vec()),
        ("intermediate.conv0_fluid", t.conv0_fluid.to_vec()),
        ("intermediate.conv0_obstacle", t.conv0_obstacle.to_vec()),
        ("intermediate.dense0_fluid", t.dense0_fluid.to_vec()),
        ("intermediate.h0", t.h[0].to_vec()),
        ("intermediate.h1", t.h[1].to_vec()),
        ("intermediate.h2", t.h[2].to_vec()),
        ("intermediate.h3", t.h[3].to_vec()),
        ("intermediate.pos_correction", f3(&t.pos_correction)),
    ];
    for (k, v) in inter {
        if let Ok(want) = file.any(k) {
            res.push(compare(name, k, &v, want, 1e-4, "rel"));
        }
    }
    for (k, got) in [
        ("count.fluid_neighbors", &t.fluid_counts),
        ("count.box_neighbors", &t.wall_counts),
    ] {
        if let Ok(want) = file.any(k) {
            let mism = got.iter().zip(&want.data).filter(|(a, b)| a != b).count()
                + got.len().abs_diff(want.data.len());
            res.push(exact(name, k, mism));
        }
    }
    res.push(compare(
        name,
        "output.pos",
        &f3(&out.pos),
        file.any("output.pos")?,
        1e-5,
        "abs",
    ));
    res.push(compare(
        name,
        "output.vel",
        &f3(&out.vel),
        file.any("output.vel")?,
        5e-4,
        "abs",
    ));
    if let (Ok(rp), Ok(rv)) = (file.any("rollout5.pos"), file.any("rollout5.vel")) {
        let (mut x, mut v) = (pos.clone(), vel.clone());
        for _ in 0..5 {
            let o = net.step(&x, &v, &bx, &bn, &walls);
            x = o.pos;
            v = o.vel;
        }
        res.push(compare(name, "rollout5.pos", &f3(&x), rp, 1e-4, "abs"));
        res.push(compare(name, "rollout5.vel", &f3(&v), rv, 5e-3, "abs"));
    }
    Ok(res)
}

/// Checks one golden file, choosing the case by its `case` metadata (or its
/// tensor names).
pub fn check_file(path: &Path) -> Result<Vec<CaseResult>, LearnError> {
    let file = TensorFile::read(path)?;
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("?")
        .to_owned();
    let case = file.metadata.get("case").cloned().unwrap_or_else(|| {
        if file.tensors.contains_key("input.pos") {
            "network_step".into()
        } else {
            "cconv_layer".into()
        }
    });
    let r = match case.as_str() {
        "cconv_layer" => check_layer(&name, &file),
        "network_step" => check_network_step(&name, &file),
        other => Err(LearnError::Reference(format!("unknown case {other:?}"))),
    };
    r.map_err(|e| e.in_file(path))
}

/// Checks every `*.safetensors` file of `dir` (in name order).
pub fn check_dir(dir: &Path) -> Result<Vec<CaseResult>, LearnError> {
    let mut files: Vec<_> = std::fs::read_dir(dir)
        .map_err(|error| LearnError::Io {
            path: dir.to_owned(),
            error,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().and_then(|e| e.to_str()) == Some("safetensors"))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(LearnError::Reference(format!(
            "{}: no .safetensors golden files",
            dir.display()
        )));
    }
    let mut all = Vec::new();
    for f in files {
        all.extend(check_file(&f)?);
    }
    Ok(all)
}
