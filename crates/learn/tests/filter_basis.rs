//! Filter bases through every convolution form (docs/cconv.md, "Filter
//! bases"): one added from outside the library, as a new convolution's file
//! would add one — radial shells, each pair's weight split linearly between the
//! two shells nearest its distance |d| / R — and the Table 1 baselines' bases
//! (SplineCNN's B-splines, KPConv's kernel points, ConvSP's SPH cells, PCNN's
//! kernel MLP). Each forward is checked against the sum written out, each
//! backward — to the features, the kernel and the coefficients — against the
//! forward's adjoint; SplineCNN of degree 1 against CConv's trilinear cube.

use micelle_learn::bf16::Precision;
use micelle_learn::cconv::cellwise::{in_form, picks_cell_major};
use micelle_learn::cconv::{
    BSpline, ConvConfig, ConvGeometry, ConvWeights, CoordinateMapping, FilterBasis, KernelPoints,
    Radius, SphCells, TrilinearCube, conv_backward, conv_forward,
};
use micelle_learn::layers::ConvLayer;
use micelle_learn::pcnn::{KernelMlp, coefficient_gradients};

/// `shells` cells at radii 0, 1/(shells − 1), …, 1 (of R).
struct RadialShells {
    shells: usize,
}

impl RadialShells {
    /// The two shells around u = |d|/R · (shells − 1) and their weights.
    fn taps_of(&self, d: [f32; 3], inv_radius: f32) -> ([u16; 2], [f32; 2]) {
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() * inv_radius;
        let u = (r * (self.shells - 1) as f32).clamp(0.0, (self.shells - 1) as f32);
        let lo = (u as usize).min(self.shells - 2);
        let f = u - lo as f32;
        ([lo as u16, lo as u16 + 1], [1.0 - f, f])
    }
}

impl FilterBasis for RadialShells {
    const TAPS: usize = 2;

    fn cells(&self) -> usize {
        self.shells
    }

    #[inline(always)]
    fn pair_taps(&self, d: [f32; 3], inv_radius: f32, cells: &mut [u16], weights: &mut [f32]) {
        let (c2, w2) = self.taps_of(d, inv_radius);
        cells.copy_from_slice(&c2);
        weights.copy_from_slice(&w2);
    }
}

/// Points of a jittered lattice, deterministic.
fn points(n: usize, salt: u32) -> Vec<[f32; 3]> {
    let mut h = 0x9E37_79B9u32 ^ salt;
    let mut next = || {
        h ^= h << 13;
        h ^= h >> 17;
        h ^= h << 5;
        h as f32 / u32::MAX as f32
    };
    (0..n)
        .map(|i| {
            let (x, y, z) = ((i % 8) as f32, ((i / 8) % 8) as f32, (i / 64) as f32);
            [
                0.05 * x + 0.01 * next(),
                0.05 * y + 0.01 * next(),
                0.05 * z + 0.01 * next(),
            ]
        })
        .collect()
}

fn values(len: usize, salt: u32) -> Vec<f32> {
    (0..len)
        .map(|i| ((i as f32 * 0.618 + salt as f32 * 0.37).fract() - 0.5) * 2.0)
        .collect()
}

/// The taps of one pair by the basis alone.
fn taps_of<B: FilterBasis>(basis: &B, d: [f32; 3], inv_r: f32) -> (Vec<u16>, Vec<f32>) {
    let (mut cells, mut w) = (vec![0u16; B::TAPS], vec![0f32; B::TAPS]);
    basis.pair_taps(d, inv_r, &mut cells, &mut w);
    (cells, w)
}

#[test]
fn a_basis_from_outside_runs_through_every_conv_form_forward_and_backward() {
    let basis = RadialShells { shells: 5 };
    check_every_form(&basis, &ConvConfig::default(), |d, inv_r| {
        let (c, w) = basis.taps_of(d, inv_r);
        (c.to_vec(), w.to_vec())
    });
}

#[test]
fn the_baselines_bases_run_through_every_conv_form_forward_and_backward() {
    // SplineCNN's mean over the neighbours, KPConv's and ConvSP's plain sums,
    // none with CConv's window (docs/baselines.md).
    let spline = ConvConfig {
        window: false,
        normalize: true,
        ..ConvConfig::default()
    };
    let plain = ConvConfig {
        window: false,
        ..ConvConfig::default()
    };
    let b1 = BSpline::<1>::new([4, 4, 4]);
    check_every_form(&b1, &spline, |d, r| taps_of(&b1, d, r));
    let b3 = BSpline::<3>::new([5, 5, 5]);
    check_every_form(&b3, &spline, |d, r| taps_of(&b3, d, r));
    let kp = KernelPoints::<15>::disposition(3);
    check_every_form(&kp, &plain, |d, r| taps_of(&kp, d, r));
    let sp = SphCells::<3>::new(0.33, 0.42, 0.07);
    check_every_form(&sp, &plain, |d, r| taps_of(&sp, d, r));
    // PCNN's, with CConv's window.
    use rand::SeedableRng;
    let mlp = KernelMlp::glorot(&mut rand_pcg::Pcg64::seed_from_u64(4)).basis();
    check_every_form(&mlp, &ConvConfig::default(), |d, r| taps_of(&mlp, d, r));
}

#[test]
fn splinecnn_of_degree_one_is_cconv_with_the_identity_mapping() {
    let cfg = ConvConfig {
        mapping: CoordinateMapping::Identity,
        window: false,
        normalize: true,
        ..ConvConfig::default()
    };
    let cube = TrilinearCube {
        kernel_size: [4, 4, 4],
        mapping: CoordinateMapping::Identity,
        align_corners: true,
        offset: [0.0; 3],
    };
    let spline = BSpline::<1>::new([4, 4, 4]);
    let (inp, out) = (points(200, 7), points(220, 8));
    let (cin, cout) = (8, 16);
    let feats = values(inp.len() * cin, 9);
    let kernel = values(64 * cin * cout, 10);
    let bias = values(cout, 11);
    let run = |g: &ConvGeometry| {
        let mut y = vec![0f32; out.len() * cout];
        conv_forward(
            g,
            &feats,
            ConvWeights::new(&kernel, &bias, cin, cout),
            &mut y,
            Precision::F32,
        );
        y
    };
    let r = Radius::Fixed(0.12);
    let ys = run(&ConvGeometry::build_in(&spline, &inp, &out, r, &cfg));
    let yc = run(&ConvGeometry::build_in(
        &cube,
        &inp,
        &out,
        Radius::Fixed(0.12),
        &cfg,
    ));
    for (k, (a, b)) in ys.iter().zip(&yc).enumerate() {
        assert!(
            (a - b).abs() <= 1e-5 * (1.0 + b.abs()),
            "y[{k}]: {a} vs {b}"
        );
    }
}

/// `basis` under `cfg` through each conv form: the forward against the sum
/// written out with `taps` (a pair's cells and weights), the backward against
/// the forward's adjoint.
fn check_every_form<B: FilterBasis>(
    basis: &B,
    cfg: &ConvConfig,
    taps: impl Fn([f32; 3], f32) -> (Vec<u16>, Vec<f32>),
) {
    let cfg = *cfg;
    let (inp, out) = (points(200, 1), points(250, 2));
    let radius = 0.12;
    let inv_r = 1.0 / radius;
    let built = ConvGeometry::build_in(basis, &inp, &out, Radius::Fixed(radius), &cfg);
    assert_eq!(built.cells, basis.cells());
    assert!(
        built.neighbors.num_pairs() > 1000,
        "the points have neighbours"
    );
    // cout 3 from cin 16 takes the transform-first form (as many outputs as
    // inputs), the others the columns or — forced here — the cell-major form:
    // each must compute the same sum.
    let mut cell_major_ran = (false, false);
    for (cin, cout, cell_major) in [
        (16, 3, false),
        (8, 16, false),
        (16, 16, true),
        (32, 8, true),
    ] {
        let geom = in_form(&built, cell_major);
        let (fwd, bwd) = picks_cell_major(&geom, cin);
        cell_major_ran = (cell_major_ran.0 || fwd, cell_major_ran.1 || bwd);
        let feats = values(inp.len() * cin, 3);
        let kernel = values(basis.cells() * cin * cout, 4);
        let bias = values(cout, 5);
        let mut y = vec![0f32; out.len() * cout];
        conv_forward(
            &geom,
            &feats,
            ConvWeights::new(&kernel, &bias, cin, cout),
            &mut y,
            Precision::F32,
        );
        // y_q = b + Σ_i a(|d|²/R²) Σ_taps w f_i K[cell], written out in f64,
        // and the sum of the terms' sizes, which bounds f32's rounding (ConvSP's
        // SPH weights are large, and their terms cancel).
        let mut want = vec![0f64; out.len() * cout];
        let mut size = vec![0f64; out.len() * cout];
        for q in 0..out.len() {
            for co in 0..cout {
                want[q * cout + co] = bias[co] as f64;
            }
            let window = |d2: f32| {
                if cfg.window {
                    micelle_learn::cconv::geometry::window(d2 * inv_r * inv_r) as f64
                } else {
                    1.0
                }
            };
            let psi: f64 = geom
                .neighbors
                .distances_sq(q)
                .iter()
                .map(|&d2| window(d2))
                .sum();
            let psi = if cfg.normalize && psi != 0.0 {
                psi
            } else {
                1.0
            };
            for (&i, &d2) in geom
                .neighbors
                .neighbors(q)
                .iter()
                .zip(geom.neighbors.distances_sq(q))
            {
                let i = i as usize;
                let d = [0, 1, 2].map(|a| inp[i][a] - out[q][a]);
                let a = window(d2) / psi;
                let (cells, w) = taps(d, inv_r);
                for (c, w) in cells.into_iter().zip(w) {
                    for ci in 0..cin {
                        for co in 0..cout {
                            let term = a
                                * w as f64
                                * feats[i * cin + ci] as f64
                                * kernel[(c as usize * cin + ci) * cout + co] as f64;
                            want[q * cout + co] += term;
                            size[q * cout + co] += term.abs();
                        }
                    }
                }
            }
        }
        for (k, (&got, &want)) in y.iter().zip(&want).enumerate() {
            assert!(
                (got as f64 - want).abs() <= 1e-4 * (1.0 + want.abs()) + 1e-5 * size[k],
                "({cin}, {cout}) y[{k}] = {got}, want {want}"
            );
        }
        // The backward is the forward's adjoint: for upstream G,
        // <G, y − b> = <dK, K> = <df, f> (the conv is linear in each).
        let g = values(out.len() * cout, 6);
        let grads = conv_backward(
            &geom,
            &feats,
            ConvWeights::new(&kernel, &[], cin, cout),
            &g,
            true,
            Precision::F32,
        );
        let dot = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| *x as f64 * *y as f64)
                .sum::<f64>()
        };
        let lhs: f64 = (0..out.len() * cout)
            .map(|k| g[k] as f64 * (y[k] - bias[k % cout]) as f64)
            .sum();
        // And linear in the coefficients: <G, y − b> = <dcoef, coef>.
        let layer = ConvLayer {
            kernel: kernel.clone(),
            bias: bias.clone(),
            size: [1, 1, basis.cells()],
            cin,
            cout,
        };
        // (For the bases that tap every cell of every pair.)
        let mut checks = vec![
            ("kernel", dot(&grads.kernel, &kernel)),
            ("features", dot(&grads.feats, &feats)),
        ];
        if B::TAPS == basis.cells() {
            let mut dcoef = vec![0f32; geom.entry_coef.len()];
            coefficient_gradients(&geom, &feats, &layer, &g, &mut dcoef);
            checks.push(("coefficients", dot(&dcoef, &geom.entry_coef)));
        }
        for (name, rhs) in checks {
            assert!(
                (lhs - rhs).abs() <= 1e-3 * (1.0 + lhs.abs()),
                "({cin}, {cout}) <G, y> = {lhs}, <d{name}, {name}> = {rhs}"
            );
        }
    }
    assert_eq!(
        cell_major_ran,
        (true, true),
        "the cell-major form ran forward and backward"
    );
}
