//! How well a Micelle net's scale head predicts the next frame's micelles
//! (docs/method.md §5, §6): from every evaluated ground-truth frame, one
//! network step; its predicted scales against the exact labels of the next
//! ground-truth frame (a confusion matrix), and the micelles the predicted
//! scales build against the exact gridding's, over calm and moving frames.

use crate::metrics::kinetic_energy;
use crate::plausibility::CALM_KINETIC_ENERGY;
use micelle_core::GroundTruth;
use micelle_learn::micelle_net::MicelleNet;
use serde::Serialize;

/// Micelle sizes of the predicted and the exact gridding over some frames.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct MicelleSizes {
    /// Frames.
    pub frames: usize,
    /// Mean particles per micelle of the exact gridding.
    pub exact_particles_per_micelle: f64,
    /// Mean particles per micelle of the gridding from predicted scales.
    pub predicted_particles_per_micelle: f64,
}

/// The scale head on a set of scenes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ScaleReport {
    /// `confusion[exact][predicted]`: particles with that exact label and
    /// that predicted scale.
    pub confusion: Vec<Vec<u64>>,
    /// Fraction of particles whose scale is the exact label.
    pub accuracy: f64,
    /// Micelle sizes on calm frames (kinetic energy below 0.1 J/kg).
    pub calm: MicelleSizes,
    /// Micelle sizes on moving frames.
    pub moving: MicelleSizes,
}

/// Accumulated micelle counts of one kind of frame.
#[derive(Default)]
struct Sizes {
    frames: usize,
    particles: usize,
    exact: usize,
    predicted: usize,
}

impl Sizes {
    fn summary(&self) -> MicelleSizes {
        MicelleSizes {
            frames: self.frames,
            exact_particles_per_micelle: self.particles as f64 / self.exact.max(1) as f64,
            predicted_particles_per_micelle: self.particles as f64 / self.predicted.max(1) as f64,
        }
    }
}

/// The [`ScaleReport`] of `net` on every `frame_skip`-th frame of `scenes`.
pub fn scale_report(net: &MicelleNet, scenes: &[GroundTruth], frame_skip: usize) -> ScaleReport {
    let classes = net.scale_head.cout;
    let mut confusion = vec![vec![0u64; classes]; classes];
    let (mut calm, mut moving) = (Sizes::default(), Sizes::default());
    for s in scenes {
        let grid = s.walls.grid(net.radius());
        for f0 in (0..s.pos.len().saturating_sub(1)).step_by(frame_skip.max(1)) {
            let step = net.step(
                &s.pos[f0],
                &s.vel[f0],
                &s.walls.pos,
                &s.walls.normals,
                &grid,
                None,
            );
            let (x1, v1) = (&s.pos[f0 + 1], &s.vel[f0 + 1]);
            let exact = net.micelles(x1, v1, &s.walls.pos, None);
            let predicted = net.micelles(&step.pos, &step.vel, &s.walls.pos, Some(&step.scales));
            for (&e, &p) in exact.label.iter().zip(&step.scales) {
                confusion[(e as usize).min(classes - 1)][(p as usize).min(classes - 1)] += 1;
            }
            let sizes = if kinetic_energy(v1) < CALM_KINETIC_ENERGY {
                &mut calm
            } else {
                &mut moving
            };
            sizes.frames += 1;
            sizes.particles += x1.len();
            sizes.exact += exact.len();
            sizes.predicted += predicted.len();
        }
    }
    let total: u64 = confusion.iter().flatten().sum();
    let right: u64 = (0..classes).map(|k| confusion[k][k]).sum();
    ScaleReport {
        confusion,
        accuracy: right as f64 / total.max(1) as f64,
        calm: calm.summary(),
        moving: moving.summary(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use micelle_core::Walls;

    #[test]
    fn every_particle_of_every_evaluated_frame_is_counted_once() {
        let net = MicelleNet::init(3);
        let block: Vec<[f32; 3]> = (0..300)
            .map(|i| {
                [
                    -0.3 + 0.05 * (i % 10) as f32,
                    0.1 + 0.05 * (i / 100) as f32,
                    -0.3 + 0.05 * ((i / 10) % 10) as f32,
                ]
            })
            .collect();
        let scene = GroundTruth {
            scene_id: "s".into(),
            pos: vec![block.clone(); 5],
            vel: vec![vec![[0.0; 3]; 300]; 5],
            walls: Walls {
                pos: vec![[-1.0, 0.0, -1.0], [1.0, 4.0, 1.0]],
                normals: vec![[0.0, 1.0, 0.0]; 2],
            },
        };
        let r = scale_report(&net, &[scene], 2);
        // f0 = 0 and 2 (4 would have no next frame).
        let total: u64 = r.confusion.iter().flatten().sum();
        assert_eq!(total, 2 * 300);
        assert_eq!((r.calm.frames, r.moving.frames), (2, 0));
        assert!(r.calm.exact_particles_per_micelle > 1.0);
        assert!((0.0..=1.0).contains(&r.accuracy));
    }
}
