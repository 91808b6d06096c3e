//! The Micelle network (METHOD.md §4), forward pass: particle-level obstacle conv,
//! M-CConv layers on the micelles of the step, a position head and a scale head.
//!
//! ```text
//! h0 = [CConv_obs(n_B) | MConv0([1, v*]) | Dense0([1, v*])]      (96)
//! h1 = MCConv1(relu h0)                                           (64)
//! h2 = MCConv2(relu h1) + h1                                      (64)
//! Δx = MCConv3(relu h2) / 128,   scale logits = Dense(relu h2)    (3, C)
//! ```
//!
//! Micelles come from the velocity-entropy gridding on the first frame and from the
//! scale factors predicted at the previous step afterwards (METHOD §6); with NN-RK2
//! (§7) one network step gives two frames. Training of this network is not
//! implemented yet: [`MicelleNet::init`] gives random weights, which `micelle
//! bench` uses to time the architecture.

use crate::cconv::geometry::{ConvConfig, ConvGeometry, DLF_EXTENT, Radius, radius_of_extent};
use crate::cconv::op::conv_forward;
use crate::mcconv::{MCConv, MCConvGeometry, micelle_features};
use crate::net::{ConvLayer, DenseLayer};
use crate::net::{concat_layer0, relu};
use micelle_core::gridding::{
    GriddingParams, Micelles, ScaleGriddingParams, grid_by_scales, grid_by_velocity_entropy,
};
use micelle_core::neighbors::PointGrid;
use std::time::Instant;

/// The Micelle network's parameters and settings.
#[derive(Clone, Debug, PartialEq)]
pub struct MicelleNet {
    /// Walls → fluid conv, particle level (3 → 32).
    pub conv0_obstacle: ConvLayer,
    /// Micelle conv of layer 0 on [1, v*] (4 → 32; its dense stream is `dense0`).
    pub conv0_fluid: ConvLayer,
    /// Dense branch of layer 0 (4 → 32).
    pub dense0: DenseLayer,
    /// M-CConv 1 (96 → 64), 2 (64 → 64), 3 (64 → 3).
    pub layers: [MCConv; 3],
    /// Scale head (64 → max_depth + 1), **(choice)** a dense layer.
    pub scale_head: DenseLayer,
    /// Gravity (m/s²).
    pub gravity: [f32; 3],
    /// Time step (s).
    pub dt: f32,
    /// Gridding of the first frame (and of training labels).
    pub gridding: GriddingParams,
    /// Gridding from predicted scales.
    pub scale_gridding: ScaleGriddingParams,
}

/// Where a step's time goes (s).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct MicelleStageSeconds {
    /// Gridding into micelles.
    pub gridding: f64,
    /// Wall search, conv and interpolation geometry.
    pub geometry: f64,
    /// Convolutions and dense layers.
    pub network: f64,
}

/// Output of one Micelle-net step.
#[derive(Clone, Debug, Default)]
pub struct MicelleStep {
    /// x^{n+1}.
    pub pos: Vec<[f32; 3]>,
    /// v^{n+1}.
    pub vel: Vec<[f32; 3]>,
    /// Predicted scale factor of each particle (argmax of the scale logits).
    pub scales: Vec<u8>,
    /// The micelles used.
    pub micelles: Micelles,
    /// Stage timings.
    pub seconds: MicelleStageSeconds,
}

impl MicelleNet {
    /// Random weights (CCONV_SPEC §1.4's initialisation).
    pub fn init(seed: u64) -> MicelleNet {
        use rand::SeedableRng;
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let (c0o, c0f) = (
            ConvLayer::random(3, 32, &mut rng),
            ConvLayer::random(4, 32, &mut rng),
        );
        let (k1, k2, k3) = (
            ConvLayer::random(96, 64, &mut rng),
            ConvLayer::random(64, 64, &mut rng),
            ConvLayer::random(64, 3, &mut rng),
        );
        let mut dense = |cin: usize, cout: usize| DenseLayer::glorot(cin, cout, &mut rng);
        let gridding = GriddingParams::default();
        MicelleNet {
            conv0_obstacle: c0o,
            conv0_fluid: c0f,
            dense0: dense(4, 32),
            layers: [
                MCConv {
                    conv: k1,
                    dense: dense(96, 64),
                },
                MCConv {
                    conv: k2,
                    dense: dense(64, 64),
                },
                MCConv {
                    conv: k3,
                    dense: dense(64, 3),
                },
            ],
            scale_head: dense(64, gridding.max_depth as usize + 1),
            gravity: [0.0, -9.81, 0.0],
            dt: 0.02,
            gridding,
            scale_gridding: ScaleGriddingParams::default(),
        }
    }

    /// One step from (x, v); `scales` are the previous step's predictions (None on
    /// the first frame: exact velocity-entropy gridding).
    pub fn step(
        &self,
        pos: &[[f32; 3]],
        vel: &[[f32; 3]],
        box_pos: &[[f32; 3]],
        box_normals: &[[f32; 3]],
        walls: &PointGrid,
        scales: Option<&[u8]>,
    ) -> MicelleStep {
        let n = pos.len();
        let (dt, g) = (self.dt, self.gravity);
        let (xs, vs) = crate::net::explicit_step(pos, vel, dt, g);
        let t0 = Instant::now();
        let micelles = match scales {
            Some(s) => grid_by_scales(&xs, s, &self.scale_gridding),
            None => grid_by_velocity_entropy(&xs, &vs, &self.gridding),
        };
        let t1 = Instant::now();
        let cfg = ConvConfig::default();
        let mg = MCConvGeometry::build(&xs, &micelles, &cfg);
        let wall_geom = ConvGeometry::from_grid(
            walls,
            box_pos,
            &xs,
            Radius::Fixed(radius_of_extent(DLF_EXTENT)),
            &cfg,
        );
        let t2 = Instant::now();
        let f: Vec<f32> = vs.iter().flat_map(|v| [1.0, v[0], v[1], v[2]]).collect();
        let normals: Vec<f32> = box_normals.iter().flatten().copied().collect();
        let mut c_obs = vec![0f32; n * 32];
        conv_forward(
            &wall_geom,
            &normals,
            3,
            &self.conv0_obstacle.kernel,
            &self.conv0_obstacle.bias,
            32,
            &mut c_obs,
        );
        let (c_fl, _) = micelle_features(&self.conv0_fluid, &mg, &f);
        let mut d_fl = vec![0f32; n * 32];
        self.dense0.forward(&f, &mut d_fl);
        let h0 = concat_layer0(&c_obs, &c_fl, &d_fl);
        let (h1, _) = self.layers[0].forward(&mg, &relu(&h0));
        let (mut h2, _) = self.layers[1].forward(&mg, &relu(&h1));
        for (a, b) in h2.iter_mut().zip(&h1) {
            *a += b;
        }
        let a2 = relu(&h2);
        let (h3, _) = self.layers[2].forward(&mg, &a2);
        let classes = self.scale_head.cout;
        let mut logits = vec![0f32; n * classes];
        self.scale_head.forward(&a2, &mut logits);
        let scales: Vec<u8> = logits
            .chunks_exact(classes)
            .map(|l| {
                l.iter()
                    .enumerate()
                    .fold((0usize, f32::NEG_INFINITY), |b, (k, &v)| {
                        if v > b.1 { (k, v) } else { b }
                    })
                    .0 as u8
            })
            .collect();
        let new_pos: Vec<[f32; 3]> = xs
            .iter()
            .zip(h3.chunks_exact(3))
            .map(|(p, d)| {
                [
                    p[0] + d[0] / 128.0,
                    p[1] + d[1] / 128.0,
                    p[2] + d[2] / 128.0,
                ]
            })
            .collect();
        let new_vel: Vec<[f32; 3]> = new_pos
            .iter()
            .zip(pos)
            .map(|(a, b)| std::array::from_fn(|k| (a[k] - b[k]) / dt))
            .collect();
        let t3 = Instant::now();
        MicelleStep {
            pos: new_pos,
            vel: new_vel,
            scales,
            micelles,
            seconds: MicelleStageSeconds {
                gridding: (t1 - t0).as_secs_f64(),
                geometry: (t2 - t1).as_secs_f64(),
                network: (t3 - t2).as_secs_f64(),
            },
        }
    }
}

/// NN-RK2 (METHOD §7): from frames n and n+1, the frame n+2 without a network
/// call, `x^{n+2} = 2 x^{n+1} - x^n`, `v^{n+2} = v^{n+1}`.
pub fn nn_rk2(
    prev: &[[f32; 3]],
    pos: &[[f32; 3]],
    vel: &[[f32; 3]],
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    (
        pos.iter()
            .zip(prev)
            .map(|(x1, x0)| std::array::from_fn(|k| 2.0 * x1[k] - x0[k]))
            .collect(),
        vel.to_vec(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn forward_is_finite_and_uses_predicted_scales_after_the_first_frame() {
        let net = MicelleNet::init(1);
        let pos: Vec<[f32; 3]> = (0..2000)
            .map(|i| {
                let (x, z, y) = (i % 16, (i / 16) % 16, i / 256);
                [
                    -0.4 + 0.05 * x as f32,
                    0.1 + 0.05 * y as f32,
                    -0.4 + 0.05 * z as f32,
                ]
            })
            .collect();
        let vel: Vec<[f32; 3]> = pos.iter().map(|p| [p[1], 0.0, -p[0]]).collect();
        let walls: Vec<[f32; 3]> = (0..400)
            .map(|i| {
                [
                    -1.0 + 0.1 * (i % 20) as f32,
                    0.0,
                    -1.0 + 0.1 * (i / 20) as f32,
                ]
            })
            .collect();
        let normals = vec![[0.0, 1.0, 0.0]; walls.len()];
        let grid = PointGrid::new(&walls, 0.1125);
        let s1 = net.step(&pos, &vel, &walls, &normals, &grid, None);
        assert!(s1.pos.iter().flatten().all(|c| c.is_finite()));
        assert!(s1.micelles.len() > 10 && s1.micelles.len() < pos.len());
        assert!(s1.scales.iter().all(|&s| s <= net.gridding.max_depth));
        let s2 = net.step(&s1.pos, &s1.vel, &walls, &normals, &grid, Some(&s1.scales));
        assert_eq!(s2.pos.len(), pos.len());
        let (x3, v3) = nn_rk2(&s1.pos, &s2.pos, &s2.vel);
        for i in 0..pos.len() {
            for k in 0..3 {
                approx::assert_abs_diff_eq!(
                    x3[i][k] - s2.pos[i][k],
                    s2.pos[i][k] - s1.pos[i][k],
                    epsilon = 1e-5
                );
            }
        }
        assert_eq!(v3, s2.vel);
    }
}
