//! Dynamic multi-scale gridding into micelles (Liu et al., AAAI 2023, §3; METHOD.md
//! §2 and §6): an octree over the fluid whose leaves — the micelles — are small
//! where the flow is complex and large where it is calm.
//!
//! - [`velocity_entropy`] gridding (training labels): a cell splits while it holds
//!   more than `max_pts` particles, or at least `min_pts` whose velocity entropy
//!   (mean pairwise velocity difference) exceeds δ.
//! - [`Criterion::DensityOnly`]: the ablation of the paper's Table 2 (split on
//!   the particle count alone).
//! - [`grid_by_scales`] (inference, Algorithm 1 top-down): a cell splits when its
//!   particles' predicted scale factors vary (variance > ε) or ask for a finer
//!   level (mean > depth).
//!
//! Storage is flat: the members of micelle h are `order[splits[h]..splits[h+1]]`.

/// Velocity entropy `e = Σ_{i≠j} |v_i - v_j| / (N (N - 1))` of a set of
/// velocities: the mean pairwise L2 distance (METHOD §2). 0 for fewer than two.
pub fn velocity_entropy(vel: &[[f32; 3]], members: &[u32]) -> f32 {
    let n = members.len();
    if n < 2 {
        return 0.0;
    }
    let mut sum = 0.0f64;
    for (a, &i) in members.iter().enumerate() {
        let vi = vel[i as usize];
        for &j in &members[a + 1..] {
            let vj = vel[j as usize];
            let d = [vi[0] - vj[0], vi[1] - vj[1], vi[2] - vj[2]];
            sum += ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) as f64).sqrt();
        }
    }
    // Each unordered pair appears twice in Σ_{i≠j}.
    (2.0 * sum / (n * (n - 1)) as f64) as f32
}

/// What makes a cell split (besides its size).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Criterion {
    /// Split when the velocity entropy exceeds δ (the paper's method).
    VelocityEntropy,
    /// Split on the particle count only (Table 2 ablation).
    DensityOnly,
}

/// Parameters of the exact gridding (METHOD §2 defaults).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GriddingParams {
    /// Entropy threshold δ (m/s). Default 0.5.
    pub delta: f32,
    /// Cells with fewer particles never split. Default 16.
    pub min_pts: usize,
    /// Cells with more particles always split (below max_depth). Default 100.
    pub max_pts: usize,
    /// Deepest level (the root is 0). Default 10.
    pub max_depth: u8,
    /// Split criterion. Default velocity entropy.
    pub criterion: Criterion,
}

impl Default for GriddingParams {
    fn default() -> Self {
        Self {
            delta: 0.5,
            min_pts: 16,
            max_pts: 100,
            max_depth: 10,
            criterion: Criterion::VelocityEntropy,
        }
    }
}

/// Parameters of the inference gridding from predicted scales (METHOD §6).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScaleGriddingParams {
    /// Variance threshold ε of the scale factors. Default 0.8.
    pub epsilon: f32,
    /// Default 16.
    pub min_pts: usize,
    /// Default 100.
    pub max_pts: usize,
    /// Default 10.
    pub max_depth: u8,
}

impl Default for ScaleGriddingParams {
    fn default() -> Self {
        Self {
            epsilon: 0.8,
            min_pts: 16,
            max_pts: 100,
            max_depth: 10,
        }
    }
}

/// A micelle: a leaf of the octree.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Micelle<'a> {
    /// Indices of its particles.
    pub members: &'a [u32],
    /// Depth of its cell (root = 0): the scale label of its particles.
    pub depth: u8,
    /// Centre of its cubic cell (m).
    pub cell_center: [f32; 3],
    /// Half the side of its cell (m).
    pub cell_half: f32,
    /// Gravity centre: mean position of its members (m).
    pub gravity_center: [f32; 3],
}

/// All micelles of one frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Micelles {
    /// Particle indices grouped by micelle.
    pub order: Vec<u32>,
    /// CSR offsets into `order` (len = micelles + 1).
    pub splits: Vec<u32>,
    /// Depth of each micelle.
    pub depth: Vec<u8>,
    /// Cell centre of each micelle.
    pub cell_center: Vec<[f32; 3]>,
    /// Cell half size of each micelle.
    pub cell_half: Vec<f32>,
    /// Gravity centre of each micelle.
    pub gravity_center: Vec<[f32; 3]>,
    /// Scale label of each particle (= its micelle's depth).
    pub label: Vec<u8>,
    /// Micelle of each particle.
    pub micelle_of: Vec<u32>,
}

impl Micelles {
    /// Number of micelles.
    pub fn len(&self) -> usize {
        self.depth.len()
    }

    /// True when there is no micelle (no particles).
    pub fn is_empty(&self) -> bool {
        self.depth.is_empty()
    }

    /// Micelle `h`.
    pub fn get(&self, h: usize) -> Micelle<'_> {
        Micelle {
            members: &self.order[self.splits[h] as usize..self.splits[h + 1] as usize],
            depth: self.depth[h],
            cell_center: self.cell_center[h],
            cell_half: self.cell_half[h],
            gravity_center: self.gravity_center[h],
        }
    }

    /// Mean particles per micelle.
    pub fn mean_size(&self) -> f64 {
        self.order.len() as f64 / self.len().max(1) as f64
    }

    /// Micelles per depth (index = depth).
    pub fn depth_histogram(&self) -> Vec<usize> {
        let mut h = vec![
            0;
            self.depth
                .iter()
                .copied()
                .max()
                .map_or(0, |d| d as usize + 1)
        ];
        for &d in &self.depth {
            h[d as usize] += 1;
        }
        h
    }
}

/// The root cell: the cube bounding all positions (side = largest extent,
/// centred on the bounding box), slightly enlarged so boundary points are inside.
fn root_cell(pos: &[[f32; 3]]) -> ([f32; 3], f32) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in pos {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if pos.is_empty() {
        return ([0.0; 3], 0.0);
    }
    let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let half = (0..3).map(|a| 0.5 * (hi[a] - lo[a])).fold(0.0f32, f32::max);
    (c, half * (1.0 + 1e-6) + 1e-7)
}

/// Top-down octree construction with a split rule `split(members, depth)`.
fn build(pos: &[[f32; 3]], split: impl Fn(&[u32], u8) -> bool) -> Micelles {
    let n = pos.len();
    let mut m = Micelles {
        splits: vec![0],
        label: vec![0; n],
        micelle_of: vec![0; n],
        ..Micelles::default()
    };
    if n == 0 {
        return m;
    }
    let (c, half) = root_cell(pos);
    let mut stack: Vec<(Vec<u32>, [f32; 3], f32, u8)> = vec![((0..n as u32).collect(), c, half, 0)];
    while let Some((members, center, half, depth)) = stack.pop() {
        if !split(&members, depth) {
            let h = m.depth.len() as u32;
            let mut g = [0f64; 3];
            for &i in &members {
                for a in 0..3 {
                    g[a] += pos[i as usize][a] as f64;
                }
                m.label[i as usize] = depth;
                m.micelle_of[i as usize] = h;
            }
            let k = members.len() as f64;
            m.gravity_center.push(g.map(|v| (v / k) as f32));
            m.order.extend_from_slice(&members);
            m.splits.push(m.order.len() as u32);
            m.depth.push(depth);
            m.cell_center.push(center);
            m.cell_half.push(half);
            continue;
        }
        let mut children: [Vec<u32>; 8] = Default::default();
        for &i in &members {
            let p = pos[i as usize];
            let o = (p[0] >= center[0]) as usize
                | ((p[1] >= center[1]) as usize) << 1
                | ((p[2] >= center[2]) as usize) << 2;
            children[o].push(i);
        }
        let q = 0.5 * half;
        // Pushed in reverse so that octant 0 is processed (and numbered) first.
        for o in (0..8).rev() {
            let ch = std::mem::take(&mut children[o]);
            if ch.is_empty() {
                continue;
            }
            let cc = [0, 1, 2].map(|a| center[a] + if o >> a & 1 == 1 { q } else { -q });
            stack.push((ch, cc, q, depth + 1));
        }
    }
    m
}

/// The part of a split decision both griddings share: never at `max_depth` or
/// below `min_pts` particles, always above `max_pts`; `None` leaves it to the
/// criterion.
fn count_rule(n: usize, depth: u8, min_pts: usize, max_pts: usize, max_depth: u8) -> Option<bool> {
    if depth >= max_depth || n < min_pts {
        Some(false)
    } else if n > max_pts {
        Some(true)
    } else {
        None
    }
}

/// Exact gridding of one frame by velocity entropy (or density only), METHOD §2.
pub fn grid_by_velocity_entropy(
    pos: &[[f32; 3]],
    vel: &[[f32; 3]],
    p: &GriddingParams,
) -> Micelles {
    assert_eq!(
        pos.len(),
        vel.len(),
        "positions and velocities differ in length"
    );
    build(pos, |members, depth| {
        count_rule(members.len(), depth, p.min_pts, p.max_pts, p.max_depth).unwrap_or_else(|| {
            p.criterion == Criterion::VelocityEntropy && velocity_entropy(vel, members) > p.delta
        })
    })
}

/// Inference gridding from predicted scale factors (METHOD §6, top-down form of
/// the paper's Algorithm 1).
pub fn grid_by_scales(pos: &[[f32; 3]], scales: &[u8], p: &ScaleGriddingParams) -> Micelles {
    assert_eq!(pos.len(), scales.len(), "one scale factor per particle");
    build(pos, |members, depth| {
        if let Some(split) = count_rule(members.len(), depth, p.min_pts, p.max_pts, p.max_depth) {
            return split;
        }
        let n = members.len();
        let mean = members
            .iter()
            .map(|&i| scales[i as usize] as f64)
            .sum::<f64>()
            / n as f64;
        let var = members
            .iter()
            .map(|&i| (scales[i as usize] as f64 - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        var > p.epsilon as f64 || mean > depth as f64
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn cloud() -> impl Strategy<Value = (Vec<[f32; 3]>, Vec<[f32; 3]>)> {
        (1usize..700).prop_flat_map(|n| {
            (
                prop::collection::vec(
                    (-1.0f32..1.0, 0.0f32..1.0, -1.0f32..1.0).prop_map(|(a, b, c)| [a, b * b, c]),
                    n,
                ),
                prop::collection::vec(
                    (-2.0f32..2.0, -2.0f32..2.0, -1.0f32..1.0).prop_map(|(a, b, c)| [a, b, c]),
                    n,
                ),
            )
        })
    }

    fn check_invariants(
        m: &Micelles,
        pos: &[[f32; 3]],
        max_pts: usize,
        max_depth: u8,
    ) -> Result<(), TestCaseError> {
        let n = pos.len();
        let mut seen = vec![0u32; n];
        for h in 0..m.len() {
            let mc = m.get(h);
            prop_assert!(!mc.members.is_empty());
            prop_assert!(
                mc.members.len() <= max_pts || mc.depth == max_depth,
                "leaf of {} at depth {}",
                mc.members.len(),
                mc.depth
            );
            let mut g = [0f64; 3];
            for &i in mc.members {
                seen[i as usize] += 1;
                prop_assert_eq!(m.label[i as usize], mc.depth);
                prop_assert_eq!(m.micelle_of[i as usize] as usize, h);
                for a in 0..3 {
                    prop_assert!(
                        (pos[i as usize][a] - mc.cell_center[a]).abs()
                            <= mc.cell_half * 1.0001 + 1e-6
                    );
                    g[a] += pos[i as usize][a] as f64;
                }
            }
            for a in 0..3 {
                prop_assert!(
                    (g[a] / mc.members.len() as f64 - mc.gravity_center[a] as f64).abs() < 1e-5
                );
            }
        }
        prop_assert!(
            seen.iter().all(|&c| c == 1),
            "every particle in exactly one micelle"
        );
        Ok(())
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn velocity_entropy_gridding_partitions_the_particles((pos, vel) in cloud(), delta in 0.1f32..2.0, max_pts in 20usize..120) {
            let p = GriddingParams { delta, max_pts, ..GriddingParams::default() };
            let m = grid_by_velocity_entropy(&pos, &vel, &p);
            check_invariants(&m, &pos, max_pts, p.max_depth)?;
            let d = grid_by_velocity_entropy(&pos, &vel, &GriddingParams { criterion: Criterion::DensityOnly, ..p });
            check_invariants(&d, &pos, max_pts, p.max_depth)?;
            // The entropy test only adds splits.
            prop_assert!(m.len() >= d.len());
        }

        #[test]
        fn scale_gridding_with_exact_labels_rebuilds_the_exact_tree((pos, vel) in cloud()) {
            let p = GriddingParams::default();
            let exact = grid_by_velocity_entropy(&pos, &vel, &p);
            let s = ScaleGriddingParams { epsilon: 0.8, min_pts: p.min_pts, max_pts: p.max_pts, max_depth: p.max_depth };
            let again = grid_by_scales(&pos, &exact.label, &s);
            check_invariants(&again, &pos, s.max_pts, s.max_depth)?;
            prop_assert_eq!(again, exact);
        }
    }

    #[test]
    fn entropy_is_the_mean_pairwise_distance() {
        let v = [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 0.0]];
        // pairs: 5, 0, 5 → Σ_{i≠j} = 20, N(N-1) = 6
        approx::assert_relative_eq!(
            velocity_entropy(&v, &[0, 1, 2]),
            20.0 / 6.0,
            max_relative = 1e-6
        );
        assert_eq!(velocity_entropy(&v, &[1]), 0.0);
    }

    #[test]
    fn calm_fluid_gets_big_micelles_and_a_splash_small_ones() {
        // Two blocks of 512 particles: one at rest, one with random velocities.
        let mut pos = Vec::new();
        let mut vel = Vec::new();
        for i in 0..512 {
            let (x, y, z) = ((i % 8) as f32, ((i / 8) % 8) as f32, (i / 64) as f32);
            pos.push([-0.9 + 0.05 * x, 0.05 * y, 0.05 * z]);
            vel.push([0.0; 3]);
            pos.push([0.5 + 0.05 * x, 0.05 * y, 0.05 * z]);
            let t = i as f32 * 1.7;
            vel.push([3.0 * t.sin(), 3.0 * (1.3 * t).cos(), 3.0 * (0.7 * t).sin()]);
        }
        let m = grid_by_velocity_entropy(&pos, &vel, &GriddingParams::default());
        let calm: Vec<u8> = (0..pos.len()).step_by(2).map(|i| m.label[i]).collect();
        let wild: Vec<u8> = (1..pos.len()).step_by(2).map(|i| m.label[i]).collect();
        let mean = |v: &[u8]| v.iter().map(|&d| d as f64).sum::<f64>() / v.len() as f64;
        assert!(
            mean(&wild) > mean(&calm) + 0.5,
            "calm {} splash {}",
            mean(&calm),
            mean(&wild)
        );
        assert!(m.depth_histogram().iter().sum::<usize>() == m.len());
    }
}
