//! The continuous convolution, forward and backward (CCONV_SPEC §2.1, §2.7), as
//! tiled kernels over a prebuilt [`ConvGeometry`]:
//!
//! forward  `y_q = b + Σ_{i∈N(q)} Σ_j c_{qij} f_i K[cell_{qij}]`
//! with `c = a · w_j / ψ`, computed per tile of output points as
//! `Y_tile = cols_tile · K`, where `cols[q][cell][:] = Σ c f_i` gathers the
//! tile's neighbour features into a (T × cells·Cin) buffer;
//!
//! backward `dK = Σ_tiles cols_tileᵀ · G_tile`,
//! `df_i = Σ_{q: i∈N(q)} Σ_j c_{qij} (G_q K[cell]ᵀ)`, computed as
//! `H_tile = G_tile · Kᵀ` and scattered through the same geometry into
//! per-thread accumulators (no atomics), `db = Σ_q G_q`.
//!
//! Shapes: features (n_in × Cin), kernel (cells·Cin × Cout) = Open3D's
//! [D][H][W][Cin][Cout] flattened, output (n_out × Cout).

use super::geometry::ConvGeometry;
use crate::gemm::{matmul, sgemm};
use rayon::prelude::*;

/// Output points per tile: large enough for an efficient GEMM, small enough that
/// the columns buffer (T × cells·Cin) stays in cache.
pub const TILE: usize = 32;

/// Runs `$body` compiled for the best instruction set this CPU has (AVX-512 or
/// AVX2 on x86-64, chosen at run time), else for the baseline. The body is an
/// `#[inline(always)]` call, so each variant is the same loops vectorised wider;
/// there is no FMA contraction, so every variant gives bit-identical results.
macro_rules! dispatch {
    ($name:ident($($arg:ident: $ty:ty),*) => $body:ident) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl")]
                unsafe fn wide512($($arg: $ty),*) { $body($($arg),*) }
                #[target_feature(enable = "avx2")]
                unsafe fn wide256($($arg: $ty),*) { $body($($arg),*) }
                if std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vl") {
                    // SAFETY: the CPU reports AVX-512F/VL, the only features
                    // `wide512` is compiled to use.
                    return unsafe { wide512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: the CPU reports AVX2, the only feature `wide256` uses.
                    return unsafe { wide256($($arg),*) };
                }
            }
            $body($($arg),*)
        }
    };
}

dispatch!(gather_columns(geom: &ConvGeometry, feats: &[f32], cin: usize, q0: usize, q1: usize, cols: &mut [f32]) => gather_columns_body);
dispatch!(scatter_rows(geom: &ConvGeometry, h: &[f32], cin: usize, q0: usize, q1: usize, df: &mut [f32]) => scatter_rows_body);

/// Gathers `cols (rows q0..q1) = Σ c f_i` for one tile (overwrites `cols`).
#[inline(always)]
fn gather_columns_body(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    q0: usize,
    q1: usize,
    cols: &mut [f32],
) {
    let width = geom.cells * cin;
    cols[..(q1 - q0) * width].fill(0.0);
    let nb = &geom.neighbors;
    for q in q0..q1 {
        let row = &mut cols[(q - q0) * width..(q - q0 + 1) * width];
        for s in nb.row_splits[q]..nb.row_splits[q + 1] {
            let f = &feats[nb.indices[s] as usize * cin..][..cin];
            let cells = &geom.corner_cells[s];
            let coef = &geom.corner_coef[s];
            for j in 0..8 {
                let c = coef[j];
                let dst = &mut row[cells[j] as usize * cin..][..cin];
                for (d, x) in dst.iter_mut().zip(f) {
                    *d += c * x;
                }
            }
        }
    }
}

/// Scatters `df_i += Σ_j c_j H[q][cell_j]` for the rows q0..q1 of a tile, H being
/// `G · Kᵀ` (rows × cells·cin).
#[inline(always)]
fn scatter_rows_body(
    geom: &ConvGeometry,
    h: &[f32],
    cin: usize,
    q0: usize,
    q1: usize,
    df: &mut [f32],
) {
    let nb = &geom.neighbors;
    let width = geom.cells * cin;
    for q in q0..q1 {
        let hq = &h[(q - q0) * width..(q - q0 + 1) * width];
        for s in nb.row_splits[q]..nb.row_splits[q + 1] {
            let dst = &mut df[nb.indices[s] as usize * cin..][..cin];
            let cells = &geom.corner_cells[s];
            let coef = &geom.corner_coef[s];
            for j in 0..8 {
                let c = coef[j];
                let src = &hq[cells[j] as usize * cin..][..cin];
                for (d, x) in dst.iter_mut().zip(src) {
                    *d += c * x;
                }
            }
        }
    }
}

/// Forward pass: `out (n_out × cout) = conv(feats (n_in × cin))` with `kernel`
/// (cells·cin × cout) and `bias` (cout).
pub fn conv_forward(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
    out: &mut [f32],
) {
    let n_out = geom.n_out();
    assert_eq!(feats.len(), geom.n_in * cin, "features must be n_in × cin");
    assert_eq!(
        kernel.len(),
        geom.cells * cin * cout,
        "kernel must be cells·cin × cout"
    );
    assert_eq!(bias.len(), cout, "bias must have cout entries");
    assert_eq!(out.len(), n_out * cout, "output must be n_out × cout");
    if 4 * cout <= cin {
        return conv_forward_transform_first(geom, feats, cin, kernel, bias, cout, out);
    }
    let width = geom.cells * cin;
    out.par_chunks_mut(TILE * cout).enumerate().for_each_init(
        || vec![0f32; TILE * width],
        |cols, (t, out_tile)| {
            let q0 = t * TILE;
            let q1 = (q0 + TILE).min(n_out);
            gather_columns(geom, feats, cin, q0, q1, cols);
            for row in out_tile.chunks_exact_mut(cout) {
                row.copy_from_slice(bias);
            }
            matmul(q1 - q0, cout, width, cols, kernel, out_tile, true);
        },
    );
}

/// Forward pass for narrow outputs (cout ≪ cin, e.g. the 64 → 3 last layer):
/// first `P = F · K'` with K' the kernel as cin × (cells·cout), then
/// `y_q = b + Σ c_j P[i][cell_j]` gathers only cout values per corner. Same sum,
/// other association: cheaper when the GEMM's n = cout would be tiny.
fn conv_forward_transform_first(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
    out: &mut [f32],
) {
    let (cells, n_in) = (geom.cells, geom.n_in);
    let wide = cells * cout;
    // K'[ci][cell·cout + co] = K[(cell·cin + ci)·cout + co]
    let mut kt = vec![0f32; cin * wide];
    for cell in 0..cells {
        for ci in 0..cin {
            kt[ci * wide + cell * cout..][..cout]
                .copy_from_slice(&kernel[(cell * cin + ci) * cout..][..cout]);
        }
    }
    let mut p = vec![0f32; n_in * wide];
    const ROWS: usize = 256;
    p.par_chunks_mut(ROWS * wide)
        .zip(feats.par_chunks(ROWS * cin))
        .for_each(|(pc, fc)| {
            matmul(fc.len() / cin, wide, cin, fc, &kt, pc, false);
        });
    let nb = &geom.neighbors;
    out.par_chunks_mut(cout)
        .enumerate()
        .with_min_len(64)
        .for_each(|(q, y)| {
            y.copy_from_slice(bias);
            for s in nb.row_splits[q]..nb.row_splits[q + 1] {
                let pi = &p[nb.indices[s] as usize * wide..][..wide];
                for j in 0..8 {
                    let c = geom.corner_coef[s][j];
                    let src = &pi[geom.corner_cells[s][j] as usize * cout..][..cout];
                    for (d, x) in y.iter_mut().zip(src) {
                        *d += c * x;
                    }
                }
            }
        });
}

/// Gradients of a convolution.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ConvGrads {
    /// dL/dfeatures (n_in × cin); empty when not requested.
    pub feats: Vec<f32>,
    /// dL/dkernel (cells·cin × cout).
    pub kernel: Vec<f32>,
    /// dL/dbias (cout).
    pub bias: Vec<f32>,
}

/// Backward pass for upstream gradient `grad_out` (n_out × cout). Positions and
/// the window get no gradient (Open3D's op, §2.7). `want_feats = false` skips
/// dL/dfeatures (for inputs that are data, like the wall normals).
pub fn conv_backward(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    cout: usize,
    grad_out: &[f32],
    want_feats: bool,
) -> ConvGrads {
    let n_out = geom.n_out();
    let n_in = geom.n_in;
    assert_eq!(
        grad_out.len(),
        n_out * cout,
        "upstream gradient must be n_out × cout"
    );
    assert_eq!(feats.len(), n_in * cin, "features must be n_in × cin");
    let width = geom.cells * cin;
    let n_tiles = n_out.div_ceil(TILE);
    // A fixed number of chunks of consecutive tiles, each folded into its own dK
    // and df, then added in chunk order: no two tasks write the same place, and
    // the sums do not depend on thread scheduling (bit-identical runs, exact
    // training resumes).
    const CHUNKS: usize = 8;
    let per_chunk = n_tiles.div_ceil(CHUNKS).max(1);
    let partials: Vec<(Vec<f32>, Vec<f32>)> = (0..n_tiles.div_ceil(per_chunk))
        .into_par_iter()
        .map(|c| {
            let mut buf = vec![0f32; TILE * width];
            let mut dk = vec![0f32; width * cout];
            let mut df = if want_feats {
                vec![0f32; n_in * cin]
            } else {
                Vec::new()
            };
            for t in c * per_chunk..((c + 1) * per_chunk).min(n_tiles) {
                let q0 = t * TILE;
                let q1 = (q0 + TILE).min(n_out);
                let rows = q1 - q0;
                let g = &grad_out[q0 * cout..q1 * cout];
                // dK += colsᵀ · G   (the forward line was Y = cols · K)
                gather_columns(geom, feats, cin, q0, q1, &mut buf);
                sgemm(
                    width, cout, rows, &buf, 1, width, g, cout, 1, &mut dk, cout, 1, true,
                );
                if want_feats {
                    // H = G · Kᵀ (rows × cells·cin), then df_i += Σ_j c_j H[q][cell_j]
                    sgemm(
                        rows, width, cout, g, cout, 1, kernel, 1, cout, &mut buf, width, 1, false,
                    );
                    scatter_rows(geom, &buf, cin, q0, q1, &mut df);
                }
            }
            (dk, df)
        })
        .collect();
    let mut dk = vec![0f32; width * cout];
    let mut df = if want_feats {
        vec![0f32; n_in * cin]
    } else {
        Vec::new()
    };
    for (pk, pf) in &partials {
        for (x, y) in dk.iter_mut().zip(pk) {
            *x += y;
        }
        for (x, y) in df.iter_mut().zip(pf) {
            *x += y;
        }
    }
    let mut bias = vec![0f32; cout];
    for row in grad_out.chunks_exact(cout) {
        for (b, g) in bias.iter_mut().zip(row) {
            *b += g;
        }
    }
    ConvGrads {
        feats: df,
        kernel: dk,
        bias,
    }
}

/// Reference forward pass: the double sum of §2.1 written out, no tiles, no GEMM.
pub fn conv_forward_naive(
    geom: &ConvGeometry,
    feats: &[f32],
    cin: usize,
    kernel: &[f32],
    bias: &[f32],
    cout: usize,
) -> Vec<f32> {
    let nb = &geom.neighbors;
    let mut out = vec![0f32; geom.n_out() * cout];
    for q in 0..geom.n_out() {
        let y = &mut out[q * cout..(q + 1) * cout];
        y.copy_from_slice(bias);
        for s in nb.row_splits[q]..nb.row_splits[q + 1] {
            let i = nb.indices[s] as usize;
            for j in 0..8 {
                let cell = geom.corner_cells[s][j] as usize;
                for ci in 0..cin {
                    let x = geom.corner_coef[s][j] * feats[i * cin + ci];
                    for co in 0..cout {
                        y[co] += x * kernel[(cell * cin + ci) * cout + co];
                    }
                }
            }
        }
    }
    out
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::cconv::geometry::{ConvConfig, Radius};

    fn scene(n: usize, seed: u32) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let t = (i as f32 + seed as f32 * 0.1) * 0.7548;
                [
                    0.2 * (t * 1.3).sin(),
                    0.2 * (t * 0.77).cos(),
                    0.2 * (t * 2.1).sin() * (t * 0.3).cos(),
                ]
            })
            .collect()
    }

    /// Deterministic test values in [-1, 1].
    pub(crate) fn data(len: usize, salt: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                (((i as u32).wrapping_mul(2654435761).wrapping_add(salt) >> 8) % 2001) as f32
                    / 1000.0
                    - 1.0
            })
            .collect()
    }

    #[test]
    fn tiled_forward_equals_the_naive_sum() {
        let inp = scene(300, 1);
        let out = scene(140, 2);
        let (cin, cout) = (5, 7);
        for cfg in [
            ConvConfig::default(),
            ConvConfig {
                normalize: true,
                window: false,
                ..ConvConfig::default()
            },
        ] {
            let g = ConvGeometry::build(&inp, &out, Radius::Fixed(0.1125), &cfg);
            let feats = data(inp.len() * cin, 3);
            let k = data(64 * cin * cout, 4);
            let b = data(cout, 5);
            let mut y = vec![0.0; out.len() * cout];
            conv_forward(&g, &feats, cin, &k, &b, cout, &mut y);
            let want = conv_forward_naive(&g, &feats, cin, &k, &b, cout);
            for (a, w) in y.iter().zip(&want) {
                approx::assert_abs_diff_eq!(a, w, epsilon = 2e-4);
            }
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        // L = Σ G ⊙ conv(f): check dL/df, dL/dK, dL/db against central
        // differences of the (linear) forward pass, in f64 on the naive sum.
        let inp = scene(120, 7);
        let out = scene(60, 8);
        let (cin, cout) = (3, 4);
        let cfg = ConvConfig::default();
        let g = ConvGeometry::build(&inp, &out, Radius::Fixed(0.15), &cfg);
        let feats = data(inp.len() * cin, 1);
        let k = data(64 * cin * cout, 2);
        let b = data(cout, 3);
        let up = data(out.len() * cout, 4);
        let grads = conv_backward(&g, &feats, cin, &k, cout, &up, true);
        let loss = |f: &[f32], k: &[f32], b: &[f32]| -> f64 {
            conv_forward_naive(&g, f, cin, k, b, cout)
                .iter()
                .zip(&up)
                .map(|(y, u)| *y as f64 * *u as f64)
                .sum()
        };
        let eps = 1e-2f32;
        for idx in [0usize, 17, 101, 250, 359] {
            let (mut fp, mut fm) = (feats.clone(), feats.clone());
            fp[idx] += eps;
            fm[idx] -= eps;
            let fd = (loss(&fp, &k, &b) - loss(&fm, &k, &b)) / (2.0 * eps as f64);
            approx::assert_relative_eq!(
                grads.feats[idx] as f64,
                fd,
                max_relative = 1e-3,
                epsilon = 1e-4
            );
        }
        for idx in [0usize, 5, 333, 500, 767] {
            let (mut kp, mut km) = (k.clone(), k.clone());
            kp[idx] += eps;
            km[idx] -= eps;
            let fd = (loss(&feats, &kp, &b) - loss(&feats, &km, &b)) / (2.0 * eps as f64);
            approx::assert_relative_eq!(
                grads.kernel[idx] as f64,
                fd,
                max_relative = 1e-3,
                epsilon = 1e-4
            );
        }
        for idx in 0..cout {
            let (mut bp, mut bm) = (b.clone(), b.clone());
            bp[idx] += eps;
            bm[idx] -= eps;
            let fd = (loss(&feats, &k, &bp) - loss(&feats, &k, &bm)) / (2.0 * eps as f64);
            approx::assert_relative_eq!(
                grads.bias[idx] as f64,
                fd,
                max_relative = 1e-3,
                epsilon = 1e-4
            );
        }
    }
}
