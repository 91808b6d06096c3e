//! Measures of a rollout against a reference and of a frame on its own: the
//! nearest-particle distance (the whole-sequence error of evaluation and
//! `compare`), the centre of mass and the kinetic energy per unit mass.

use micelle_core::neighbors::nearest_distances;
use micelle_io::Rollout;
use std::collections::HashMap;

/// Mean distance from each reference particle to the nearest candidate one (m).
/// A non-finite distance (NaN or infinite positions) makes the mean non-finite:
/// bad input shows, it is not averaged away.
pub fn mean_nearest_distance(reference: &[[f32; 3]], candidate: &[[f32; 3]]) -> f64 {
    let d = nearest_distances(candidate, reference, 0.05);
    d.iter().map(|&x| x as f64).sum::<f64>() / d.len().max(1) as f64
}

/// Mean distance between the particles of the same index in `a` and `b` (m): how
/// far each particle moved, where both hold the same particles in the same order
/// (two rollouts from one start without emitters, or two frames of one). `None`
/// when the counts differ.
pub fn mean_displacement(a: &[[f32; 3]], b: &[[f32; 3]]) -> Option<f64> {
    if a.len() != b.len() {
        return None;
    }
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| {
            let d = [0, 1, 2].map(|k| (p[k] - q[k]) as f64);
            (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
        })
        .sum();
    Some(sum / a.len().max(1) as f64)
}

/// Mean position of the particles (m).
pub fn centre_of_mass(p: &[[f32; 3]]) -> [f64; 3] {
    let mut c = [0.0; 3];
    for q in p {
        for a in 0..3 {
            c[a] += q[a] as f64;
        }
    }
    c.map(|x| x / p.len().max(1) as f64)
}

/// Kinetic energy per unit mass of the velocities `v`, `mean |v|² / 2` (J/kg;
/// 0 for none).
pub fn kinetic_energy<'a>(v: impl IntoIterator<Item = &'a [f32; 3]>) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for v in v {
        sum += (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]) as f64;
        n += 1;
    }
    0.5 * sum / n.max(1) as f64
}

/// One frame both rollouts have, compared.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FrameComparison {
    /// Frame index.
    pub frame: i64,
    /// Mean reference-to-nearest-candidate distance (mm).
    pub mean_mm: f64,
    /// Mean distance between particles of the same index (mm; `None` when the
    /// counts differ): [`mean_displacement`].
    pub matched_mm: Option<f64>,
    /// |COM(reference) - COM(candidate)| (mm).
    pub com_mm: f64,
    /// Kinetic energy per unit mass of reference and candidate (J/kg).
    pub ke: [f64; 2],
}

/// Compares the frames both rollouts have (before `max_frame`, if given).
pub fn compare(a: &Rollout, b: &Rollout, max_frame: Option<i64>) -> Vec<FrameComparison> {
    let index: HashMap<i64, usize> = b
        .frame_ids
        .iter()
        .enumerate()
        .map(|(k, &f)| (f, k))
        .collect();
    let mut rows = Vec::new();
    for (ka, &f) in a.frame_ids.iter().enumerate() {
        if max_frame.is_some_and(|m| f >= m) {
            continue;
        }
        let Some(&kb) = index.get(&f) else { continue };
        let mean = mean_nearest_distance(&a.pos[ka], &b.pos[kb]);
        let (ca, cb) = (centre_of_mass(&a.pos[ka]), centre_of_mass(&b.pos[kb]));
        let com =
            ((ca[0] - cb[0]).powi(2) + (ca[1] - cb[1]).powi(2) + (ca[2] - cb[2]).powi(2)).sqrt();
        rows.push(FrameComparison {
            frame: f,
            mean_mm: 1e3 * mean,
            matched_mm: mean_displacement(&a.pos[ka], &b.pos[kb]).map(|d| 1e3 * d),
            com_mm: 1e3 * com,
            ke: [kinetic_energy(&a.vel[ka]), kinetic_energy(&b.vel[kb])],
        });
    }
    rows
}

/// Kinetic-energy summary of both rollouts: the peak (frame, J/kg) and the mean
/// over the frames from `from` on (NaN when there are none).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct EnergySummary {
    /// Frame and value of the largest kinetic energy, reference then candidate.
    pub peak: [(i64, f64); 2],
    /// Mean kinetic energy from the given frame on, reference then candidate.
    pub mean_from: [f64; 2],
}

/// The [`EnergySummary`] of compared `rows`.
pub fn energy_summary(rows: &[FrameComparison], from: i64) -> EnergySummary {
    EnergySummary {
        peak: std::array::from_fn(|k| {
            rows.iter()
                .map(|r| (r.frame, r.ke[k]))
                .fold((0, f64::NEG_INFINITY), |a, b| if b.1 > a.1 { b } else { a })
        }),
        mean_from: std::array::from_fn(|k| {
            let late: Vec<f64> = rows
                .iter()
                .filter(|r| r.frame >= from)
                .map(|r| r.ke[k])
                .collect();
            late.iter().sum::<f64>() / late.len() as f64
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_displacement_pairs_particles_by_index_and_refuses_other_counts() {
        let a = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        // Swapped particles: no nearest distance, but each moved 1 m.
        let b = [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]];
        assert_eq!(mean_displacement(&a, &b), Some(1.0));
        assert_eq!(mean_nearest_distance(&a, &b), 0.0);
        let c = [[0.0, 3.0, 4.0], [1.0, 0.0, 0.0]];
        assert_eq!(mean_displacement(&a, &c), Some(2.5));
        assert_eq!(mean_displacement(&a, &c[..1]), None);
    }

    #[test]
    fn energy_summary_finds_the_peaks_and_the_late_means() {
        let rows: Vec<FrameComparison> =
            [(0, 1.0, 2.0), (1, 4.0, 3.0), (2, 2.0, 5.0), (3, 1.0, 1.0)]
                .into_iter()
                .map(|(frame, a, b)| FrameComparison {
                    frame,
                    mean_mm: 0.0,
                    matched_mm: None,
                    com_mm: 0.0,
                    ke: [a, b],
                })
                .collect();
        let e = energy_summary(&rows, 2);
        assert_eq!(e.peak, [(1, 4.0), (2, 5.0)]);
        assert_eq!(e.mean_from, [1.5, 3.0]);
        assert!(energy_summary(&rows, 9).mean_from[0].is_nan());
    }
}
