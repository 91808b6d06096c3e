//! The filter basis of the CConv network's convolutions: CConv's trilinear cube,
//! or a Table 1 baseline's in its place — DeepLagrangianFluids' way of running
//! SplineCNN, KPConv, SPNets' ConvSP and PCNN: the network, its loss and its
//! training unchanged, the convolutions replaced (docs/baselines.md).

use crate::cconv::geometry::{ConvConfig, ConvGeometry, DLF_EXTENT, Radius};
use crate::cconv::{BSpline, FilterBasis, KernelPoints, SphCells};
use crate::pcnn::{KernelMlp, PCNN_CELLS};
use micelle_core::neighbors::PointGrid;

/// KPConv's kernel points per layer (its default).
pub const KPCONV_POINTS: usize = 15;

/// ConvSP's cells per axis (docs/baselines.md's choice).
pub const CONVSP_CELLS: usize = 3;

/// A particle's volume (m³): DeepLagrangianFluids' spacing 2r = 0.05 m, cubed.
pub const PARTICLE_VOLUME: f32 = 0.05 * 0.05 * 0.05;

/// Which basis the network's convolutions use; stored in a model file's
/// `cconv` metadata (absent: CConv's).
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum NetBasis {
    /// CConv's trilinear cube (the network's `ConvConfig`).
    #[default]
    Cube,
    /// SplineCNN's open B-spline of `degree` (1 or 3) on `cells`³ cells, the
    /// mean over the neighbours.
    Spline {
        /// 1 or 3.
        degree: usize,
        /// Cells per axis.
        cells: usize,
    },
    /// KPConv's rigid kernel points (/ R): one disposition for the fluid convs
    /// (which share one geometry, as CConv's do) and one for the wall conv,
    /// seeded and stored; a plain sum.
    KernelPoints {
        /// The seed the two dispositions came from (`seed`, `seed + 1`).
        seed: u64,
        /// The fluid convs' points (boxed, as the wall conv's: the other
        /// variants are a few bytes).
        fluid: Box<[[f32; 3]; KPCONV_POINTS]>,
        /// The wall conv's points.
        wall: Box<[[f32; 3]; KPCONV_POINTS]>,
    },
    /// ConvSP's SPH cells: spacing, support and the particles' volume in
    /// metres; a plain sum.
    SphCells {
        /// Spacing of the cell centres (m).
        dilation: f32,
        /// The poly6 kernel's support H (m).
        support: f32,
        /// A particle's volume (m³).
        volume: f32,
    },
    /// PCNN's learnable basis (crate::pcnn): one kernel MLP for the fluid
    /// convs (which share one geometry) and one for the wall conv, with
    /// CConv's window. Their weights are the model's tensors
    /// `kernel_mlp_fluid.{0,1}` and `kernel_mlp_wall.{0,1}`, not metadata.
    Mlp {
        /// The fluid convs' hidden layers (boxed, as the wall conv's: the
        /// other variants are a few bytes).
        #[serde(skip)]
        fluid: Box<KernelMlp>,
        /// The wall conv's.
        #[serde(skip)]
        wall: Box<KernelMlp>,
    },
}

impl NetBasis {
    /// The basis `train --arch NAME` names, with docs/baselines.md's choices:
    /// `cconv`, `splinecnn` (degree 1, 4³ cells), `splinecnn3` (degree 3,
    /// 4³), `kpconv` (15 points seeded by `seed`), `convsp` (3³ cells 0.05 m
    /// apart, H = 0.0625 m, particles of [`PARTICLE_VOLUME`]), `pcnn` (kernel
    /// MLPs 3 → 32 → 32, Glorot-uniform from `seed` and `seed + 1`).
    pub fn of_arch(name: &str, seed: u64) -> Option<NetBasis> {
        use rand::SeedableRng;
        let mlp = |s: u64| Box::new(KernelMlp::glorot(&mut rand_pcg::Pcg64::seed_from_u64(s)));
        Some(match name {
            "cconv" => NetBasis::Cube,
            "splinecnn" => NetBasis::Spline {
                degree: 1,
                cells: 4,
            },
            "splinecnn3" => NetBasis::Spline {
                degree: 3,
                cells: 4,
            },
            "kpconv" => NetBasis::KernelPoints {
                seed,
                fluid: Box::new(KernelPoints::<KPCONV_POINTS>::disposition(seed).points),
                wall: Box::new(
                    KernelPoints::<KPCONV_POINTS>::disposition(seed.wrapping_add(1)).points,
                ),
            },
            "convsp" => NetBasis::SphCells {
                dilation: 0.05,
                support: 0.0625,
                volume: PARTICLE_VOLUME,
            },
            "pcnn" => NetBasis::Mlp {
                fluid: mlp(seed),
                wall: mlp(seed.wrapping_add(1)),
            },
            _ => return None,
        })
    }

    /// Why a basis read from a file cannot run, or `None`: a spline of a degree
    /// other than 1 or 3 or with too few cells, ConvSP cells of a spacing,
    /// support or volume that is not positive.
    pub fn problem(&self) -> Option<String> {
        match *self {
            NetBasis::Spline { degree, cells }
                if !(degree == 1 || degree == 3) || cells <= degree =>
            {
                Some(format!(
                    "a spline of degree {degree} on {cells} cells per axis (degree 1 or 3, more cells than the degree)"
                ))
            }
            NetBasis::SphCells {
                dilation,
                support,
                volume,
            } if !(dilation > 0.0 && support > 0.0 && volume > 0.0) => Some(format!(
                "ConvSP cells {dilation} m apart, support {support} m, volume {volume} m³ (all positive)"
            )),
            _ => None,
        }
    }

    /// Its `--arch` name.
    pub fn name(&self) -> &'static str {
        match self {
            NetBasis::Cube => "cconv",
            NetBasis::Spline { degree: 3, .. } => "splinecnn3",
            NetBasis::Spline { .. } => "splinecnn",
            NetBasis::KernelPoints { .. } => "kpconv",
            NetBasis::SphCells { .. } => "convsp",
            NetBasis::Mlp { .. } => "pcnn",
        }
    }

    /// The kernel tensor's cell axes [D, H, W] (a basis without a lattice
    /// lists its cells along W).
    pub fn kernel_size(&self, cube: [usize; 3]) -> [usize; 3] {
        match *self {
            NetBasis::Cube => cube,
            NetBasis::Spline { cells, .. } => [cells; 3],
            NetBasis::KernelPoints { .. } => [1, 1, KPCONV_POINTS],
            NetBasis::SphCells { .. } => [1, 1, CONVSP_CELLS.pow(3)],
            NetBasis::Mlp { .. } => [1, 1, PCNN_CELLS],
        }
    }

    /// The network's convolution settings in this basis: SplineCNN's mean
    /// without a window, KPConv's and ConvSP's plain sums, PCNN's windowed
    /// sum (CConv's).
    pub fn config(&self, cube: ConvConfig) -> ConvConfig {
        match self {
            NetBasis::Cube | NetBasis::Mlp { .. } => cube,
            NetBasis::Spline { .. } => ConvConfig {
                window: false,
                normalize: true,
                ..cube
            },
            NetBasis::KernelPoints { .. } | NetBasis::SphCells { .. } => ConvConfig {
                window: false,
                normalize: false,
                ..cube
            },
        }
    }

    /// The filter extent 2R (m): CConv's, except ConvSP's, whose search must
    /// reach its farthest cell's support, H + dilation·√3.
    pub fn extent(&self) -> f32 {
        match *self {
            NetBasis::SphCells {
                dilation, support, ..
            } => 2.0 * (support + dilation * 3f32.sqrt()),
            _ => DLF_EXTENT,
        }
    }

    /// The geometry of `inp → out` within radius `r` for the fluid convs or
    /// (`wall`) the wall conv, searched in `grid` over `inp` when given.
    pub fn geometry(
        &self,
        wall: bool,
        grid: Option<&PointGrid>,
        inp: &[[f32; 3]],
        out: &[[f32; 3]],
        r: f32,
        cfg: &ConvConfig,
    ) -> ConvGeometry {
        match self {
            NetBasis::Cube => in_basis(&cfg.trilinear(), grid, inp, out, r, cfg),
            NetBasis::Spline { degree: 3, cells } => {
                in_basis(&BSpline::<3>::new([*cells; 3]), grid, inp, out, r, cfg)
            }
            NetBasis::Spline { cells, .. } => {
                in_basis(&BSpline::<1>::new([*cells; 3]), grid, inp, out, r, cfg)
            }
            NetBasis::KernelPoints { fluid, wall: w, .. } => {
                let kp = KernelPoints::<KPCONV_POINTS> {
                    points: if wall { **w } else { **fluid },
                    sigma: crate::cconv::kernel_points::KPCONV_SIGMA,
                };
                in_basis(&kp, grid, inp, out, r, cfg)
            }
            NetBasis::SphCells {
                dilation,
                support,
                volume,
            } => {
                let cells =
                    SphCells::<CONVSP_CELLS>::new(dilation / r, support / r, volume / (r * r * r));
                in_basis(&cells, grid, inp, out, r, cfg)
            }
            NetBasis::Mlp { fluid, wall: w } => in_basis(
                &if wall { w } else { fluid }.basis(),
                grid,
                inp,
                out,
                r,
                cfg,
            ),
        }
    }
}

fn in_basis<B: FilterBasis>(
    basis: &B,
    grid: Option<&PointGrid>,
    inp: &[[f32; 3]],
    out: &[[f32; 3]],
    r: f32,
    cfg: &ConvConfig,
) -> ConvGeometry {
    match grid {
        Some(g) => ConvGeometry::from_grid_in(basis, g, inp, out, Radius::Fixed(r), cfg),
        None => ConvGeometry::build_in(basis, inp, out, Radius::Fixed(r), cfg),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::Trainable;
    use crate::{CConvNet, tensors};

    type Points = Vec<[f32; 3]>;

    /// A small block of fluid in a floor of wall particles (and their normals).
    fn scene() -> (Points, Points, Points) {
        let mut fluid = Vec::new();
        for i in 0..6 {
            for j in 0..6 {
                for k in 0..6 {
                    fluid.push([0.05 * i as f32, 0.06 + 0.05 * j as f32, 0.05 * k as f32]);
                }
            }
        }
        let mut floor = Vec::new();
        for i in -3..10 {
            for k in -3..10 {
                floor.push([0.05 * i as f32, 0.0, 0.05 * k as f32]);
            }
        }
        (fluid, floor, vec![[0.0, 1.0, 0.0]; 169])
    }

    #[test]
    fn every_baseline_network_steps_and_its_file_keeps_its_basis() {
        let dir = tempfile::tempdir().unwrap();
        let (pos, walls, normals) = scene();
        let vel = vec![[0.0; 3]; pos.len()];
        for name in [
            "cconv",
            "splinecnn",
            "splinecnn3",
            "kpconv",
            "convsp",
            "pcnn",
        ] {
            let basis = NetBasis::of_arch(name, 5).unwrap();
            assert_eq!(basis.name(), name);
            let net = CConvNet::init_in(basis.clone(), 3);
            let cells: usize = basis.kernel_size([4, 4, 4]).iter().product();
            assert_eq!(net.convs[0].kernel.len(), cells * 96 * 64, "{name}");
            let path = dir.path().join(format!("{name}.safetensors"));
            tensors::write_f32(&path, &net.named_params(), net.metadata()).unwrap();
            let back =
                CConvNet::from_tensors(&tensors::TensorFile::read(&path).unwrap(), "").unwrap();
            assert_eq!(back, net, "{name}");
            let grid = net.wall_grid(&walls);
            let out = net.step(&pos, &vel, &walls, &normals, &grid);
            assert!(out.pos.iter().flatten().all(|c| c.is_finite()), "{name}");
            // The fluid falls by about g dt² in one step (the correction is small
            // at initialisation).
            let dy = out.pos[0][1] - pos[0][1];
            assert!((-0.01..0.0).contains(&dy), "{name}: {dy}");
        }
        // A basis that cannot run is refused on loading, naming what is wrong.
        let mut bad = CConvNet::init_in(NetBasis::of_arch("splinecnn", 0).unwrap(), 1);
        bad.basis = NetBasis::Spline {
            degree: 2,
            cells: 4,
        };
        let path = dir.path().join("bad.safetensors");
        tensors::write_f32(&path, &bad.named_params(), bad.metadata()).unwrap();
        let e = CConvNet::from_tensors(&tensors::TensorFile::read(&path).unwrap(), "")
            .unwrap_err()
            .to_string();
        assert!(e.contains("a spline of degree 2"), "{e}");
        // A CConv file has no basis in its metadata, as before.
        let cconv = CConvNet::init(1);
        assert!(!cconv.metadata()["cconv"].contains("basis"));
    }

    #[test]
    fn pcnns_network_gradient_reaches_its_kernel_mlps() {
        // L = Σ G · x_out; dL/dθ of both kernel MLPs (through the five convs'
        // coefficients) against central differences of whole steps.
        let (pos, walls, normals) = scene();
        let vel: Vec<[f32; 3]> = (0..pos.len())
            .map(|i| {
                [
                    0.3 * (i as f32 * 0.7).sin(),
                    -0.5,
                    0.2 * (i as f32 * 1.3).cos(),
                ]
            })
            .collect();
        let g_out: Vec<[f32; 3]> = (0..pos.len())
            .map(|i| [(i as f32 * 0.37).sin(), (i as f32 * 0.91).cos(), 0.5])
            .collect();
        let net = CConvNet::init_in(NetBasis::of_arch("pcnn", 3).unwrap(), 3);
        let grid = net.wall_grid(&walls);
        let loss = |n: &CConvNet| -> f64 {
            let o = n.step(&pos, &vel, &walls, &normals, &grid);
            o.pos
                .iter()
                .flatten()
                .zip(g_out.iter().flatten())
                .map(|(x, g)| *x as f64 * *g as f64)
                .sum()
        };
        let o = net.step(&pos, &vel, &walls, &normals, &grid);
        let mut grad = net.zeros_like();
        net.step_backward(&o.trace, &walls, &normals, &g_out, &mut grad, false);
        let mut analytic = Vec::new();
        let mut g = grad.clone();
        for (name, l) in g
            .layers_mut()
            .into_iter()
            .filter(|(n, _)| n.starts_with("kernel_mlp"))
        {
            for (suffix, _, v) in l.into_tensors() {
                analytic.extend(
                    v.iter()
                        .enumerate()
                        .map(|(j, x)| (format!("{name}.{suffix}"), j, *x as f64)),
                );
            }
        }
        assert_eq!(analytic.len(), 2 * (3 * 32 + 32 + 32 * 32 + 32));
        let biggest = analytic.iter().fold(0f64, |m, a| m.max(a.2.abs()));
        assert!(biggest > 0.0, "the kernel MLPs get a gradient");
        for (name, j, a) in analytic.iter().step_by(7) {
            let at = |delta: f32| loss(&net.nudged(name, *j, delta));
            let fd = [1e-2f32, 1e-3].map(|eps| (at(eps) - at(-eps)) / (2.0 * eps as f64));
            assert!(
                fd.iter()
                    .any(|f| (f - a).abs() <= 0.05 * a.abs() + 0.01 * biggest),
                "{name}[{j}]: finite differences {fd:?}, backward {a}"
            );
        }
    }

    #[test]
    fn convsp_searches_as_far_as_its_farthest_cell_reaches() {
        let b = NetBasis::of_arch("convsp", 0).unwrap();
        approx::assert_abs_diff_eq!(
            b.extent(),
            2.0 * (0.0625 + 0.05 * 3f32.sqrt()),
            epsilon = 1e-7
        );
        let kp = NetBasis::of_arch("kpconv", 9).unwrap();
        let NetBasis::KernelPoints { fluid, wall, .. } = kp else {
            panic!("kpconv has kernel points")
        };
        assert_ne!(fluid, wall);
        assert_eq!(*fluid, KernelPoints::<KPCONV_POINTS>::disposition(9).points);
    }
}
