//! Dynamic multi-scale gridding into micelles (Liu et al., AAAI 2023, §3; docs/method.md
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
//!   level (mean > depth); [`ScaleGriddingForm::InsertionOrder`] is the algorithm
//!   as printed, inserting the particles one by one.
//!
//! Storage is flat: the members of micelle h are `order[splits[h]..splits[h+1]]`.

/// Velocity entropy `e = Σ_{i≠j} |v_i - v_j| / (N (N - 1))` of a set of
/// velocities: the mean pairwise L2 distance (docs/method.md §2). 0 for fewer than two.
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

/// Parameters of the exact gridding (docs/method.md §2 defaults).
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

/// How the inference gridding visits the particles (docs/method.md §6).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum ScaleGriddingForm {
    /// Cells split top-down on all their particles at once (deterministic; the
    /// default).
    #[default]
    TopDown,
    /// The paper's Algorithm 1 as printed: particles inserted one by one, a leaf
    /// split when an insertion meets the rule (the result depends on the order).
    InsertionOrder,
}

/// Parameters of the inference gridding from predicted scales (docs/method.md §6).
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
    /// Top-down (default) or insertion order.
    #[serde(default)]
    pub form: ScaleGriddingForm,
    /// A cell asks for a finer level when its members' mean scale exceeds its
    /// depth by more than this margin. 0 is the paper's rule (docs/method.md §6),
    /// under which one particle predicted a level deeper splits a cell.
    #[serde(default)]
    pub mean_margin: f32,
}

impl Default for ScaleGriddingParams {
    fn default() -> Self {
        Self {
            epsilon: 0.8,
            min_pts: 16,
            max_pts: 100,
            max_depth: 10,
            form: ScaleGriddingForm::TopDown,
            mean_margin: 0.0,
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

/// Which cube the octree's root cell is (docs/method.md §2), as a model's
/// setting.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum RootKind {
    /// The cube bounding the container, fixed for the scene (the default): a
    /// particle's micelle depends only on the particles near it.
    #[default]
    Container,
    /// The cube bounding the frame's fluid (the paper's form): every label
    /// depends on the fluid's extent.
    Fluid,
}

/// The octree's root cell for one gridding.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Root {
    /// The cube bounding the particles being gridded.
    Fluid,
    /// A fixed cube (centre, half side). Particles outside it are left out of the
    /// tree: each is a micelle of its own at the deepest level.
    Cube([f32; 3], f32),
}

/// The cube bounding `points` (side = largest extent, centred on the bounding
/// box), slightly enlarged so boundary points are inside; `None` without points.
fn bounding_cube(points: &[[f32; 3]]) -> Option<([f32; 3], f32)> {
    let (lo, hi) = crate::frames::bounding_box(points)?;
    let c = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let half = (0..3).map(|a| 0.5 * (hi[a] - lo[a])).fold(0.0f32, f32::max);
    Some((c, half * (1.0 + 1e-6) + 1e-7))
}

impl Root {
    /// The root `kind` names for a scene whose container has the wall particles
    /// `walls` (without walls, the fluid's cube).
    pub fn new(kind: RootKind, walls: &[[f32; 3]]) -> Root {
        match (kind, bounding_cube(walls)) {
            (RootKind::Container, Some((c, half))) => Root::Cube(c, half),
            _ => Root::Fluid,
        }
    }

    /// The root cell for `pos` and the particles inside it.
    fn cell(&self, pos: &[[f32; 3]]) -> ([f32; 3], f32, Vec<u32>) {
        let all = || (0..pos.len() as u32).collect();
        match *self {
            Root::Fluid => {
                let (c, half) = bounding_cube(pos).unwrap_or(([0.0; 3], 0.0));
                (c, half, all())
            }
            Root::Cube(c, half) => {
                let inside = |p: &[f32; 3]| (0..3).all(|a| (p[a] - c[a]).abs() <= half);
                (
                    c,
                    half,
                    (0..pos.len() as u32)
                        .filter(|&i| inside(&pos[i as usize]))
                        .collect(),
                )
            }
        }
    }
}

/// The leaves for the particles outside the root cube: one micelle each at
/// `max_depth`, in index order, after the tree's.
fn push_outsiders(m: &mut Micelles, pos: &[[f32; 3]], inside: &[u32], half: f32, max_depth: u8) {
    if inside.len() == pos.len() {
        return;
    }
    let mut is_inside = vec![false; pos.len()];
    for &i in inside {
        is_inside[i as usize] = true;
    }
    let leaf_half = half / (1u64 << max_depth.min(62)) as f32;
    for i in (0..pos.len() as u32).filter(|&i| !is_inside[i as usize]) {
        m.push_leaf(pos, &[i], pos[i as usize], leaf_half, max_depth);
    }
}

/// Top-down octree construction from `root` with a split rule
/// `split(members, depth)`.
fn build(
    pos: &[[f32; 3]],
    root: Root,
    max_depth: u8,
    split: impl Fn(&[u32], u8) -> bool,
) -> Micelles {
    let n = pos.len();
    let mut m = Micelles::with_particles(n);
    if n == 0 {
        return m;
    }
    let (c, half, inside) = root.cell(pos);
    let outsiders = (inside.len() < n).then(|| inside.clone());
    let mut stack: Vec<(Vec<u32>, [f32; 3], f32, u8)> = Vec::new();
    if !inside.is_empty() {
        stack.push((inside, c, half, 0));
    }
    while let Some((members, center, half, depth)) = stack.pop() {
        if !split(&members, depth) {
            m.push_leaf(pos, &members, center, half, depth);
            continue;
        }
        let q = 0.5 * half;
        let children = split_into_octants(pos, &members, center);
        // Pushed in reverse so that octant 0 is processed (and numbered) first.
        for (o, ch) in children.into_iter().enumerate().rev() {
            if !ch.is_empty() {
                stack.push((ch, octant_center(center, q, o), q, depth + 1));
            }
        }
    }
    if let Some(inside) = outsiders {
        push_outsiders(&mut m, pos, &inside, half, max_depth);
    }
    m
}

/// Octant `o` of `point` relative to `center`: bit a set when coordinate a ≥ centre.
fn octant(point: [f32; 3], center: [f32; 3]) -> usize {
    (point[0] >= center[0]) as usize
        | ((point[1] >= center[1]) as usize) << 1
        | ((point[2] >= center[2]) as usize) << 2
}

/// Centre of octant `o` of a cell at `center` whose children have half size `q`.
fn octant_center(center: [f32; 3], q: f32, o: usize) -> [f32; 3] {
    [0, 1, 2].map(|a| center[a] + if o >> a & 1 == 1 { q } else { -q })
}

/// `members` by octant, each in its original order.
fn split_into_octants(pos: &[[f32; 3]], members: &[u32], center: [f32; 3]) -> [Vec<u32>; 8] {
    let mut children: [Vec<u32>; 8] = Default::default();
    for &i in members {
        children[octant(pos[i as usize], center)].push(i);
    }
    children
}

impl Micelles {
    /// No micelles yet, for `n` particles to be assigned.
    fn with_particles(n: usize) -> Micelles {
        Micelles {
            splits: vec![0],
            label: vec![0; n],
            micelle_of: vec![0; n],
            ..Micelles::default()
        }
    }

    /// Appends a leaf cell with its members as the next micelle.
    fn push_leaf(
        &mut self,
        pos: &[[f32; 3]],
        members: &[u32],
        center: [f32; 3],
        half: f32,
        depth: u8,
    ) {
        let h = self.depth.len() as u32;
        let mut g = [0f64; 3];
        for &i in members {
            for a in 0..3 {
                g[a] += pos[i as usize][a] as f64;
            }
            self.label[i as usize] = depth;
            self.micelle_of[i as usize] = h;
        }
        let k = members.len() as f64;
        self.gravity_center.push(g.map(|v| (v / k) as f32));
        self.order.extend_from_slice(members);
        self.splits.push(self.order.len() as u32);
        self.depth.push(depth);
        self.cell_center.push(center);
        self.cell_half.push(half);
    }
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

/// Exact gridding of one frame by velocity entropy (or density only) from
/// `root`, docs/method.md §2.
pub fn grid_by_velocity_entropy(
    pos: &[[f32; 3]],
    vel: &[[f32; 3]],
    p: &GriddingParams,
    root: Root,
) -> Micelles {
    assert_eq!(
        pos.len(),
        vel.len(),
        "positions and velocities differ in length"
    );
    build(pos, root, p.max_depth, |members, depth| {
        count_rule(members.len(), depth, p.min_pts, p.max_pts, p.max_depth).unwrap_or_else(|| {
            p.criterion == Criterion::VelocityEntropy && velocity_entropy(vel, members) > p.delta
        })
    })
}

/// The scale rule of Algorithm 1: split when the members' predicted scales vary
/// by more than ε or their mean lies deeper than the cell by more than `margin`.
fn scales_want_split(scales: &[u8], members: &[u32], depth: u8, epsilon: f32, margin: f32) -> bool {
    let n = members.len() as f64;
    let mean = members
        .iter()
        .map(|&i| scales[i as usize] as f64)
        .sum::<f64>()
        / n;
    let var = members
        .iter()
        .map(|&i| (scales[i as usize] as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    var > epsilon as f64 || mean > depth as f64 + margin as f64
}

/// Inference gridding from predicted scale factors (docs/method.md §6, the paper's
/// Algorithm 1) from `root`, in the form `p.form` names.
pub fn grid_by_scales(
    pos: &[[f32; 3]],
    scales: &[u8],
    p: &ScaleGriddingParams,
    root: Root,
) -> Micelles {
    assert_eq!(pos.len(), scales.len(), "one scale factor per particle");
    match p.form {
        ScaleGriddingForm::TopDown => build(pos, root, p.max_depth, |members, depth| {
            count_rule(members.len(), depth, p.min_pts, p.max_pts, p.max_depth).unwrap_or_else(
                || scales_want_split(scales, members, depth, p.epsilon, p.mean_margin),
            )
        }),
        ScaleGriddingForm::InsertionOrder => grid_by_insertion(pos, scales, p, root),
    }
}

/// Algorithm 1 as printed: each particle in turn goes to the leaf containing it;
/// a leaf that already holds fewer than `min_pts` (or sits at `max_depth`) takes
/// it; one holding more than `max_pts` splits first and the particle goes to its
/// octant; otherwise the leaf takes it and splits if the scale rule says so.
fn grid_by_insertion(
    pos: &[[f32; 3]],
    scales: &[u8],
    p: &ScaleGriddingParams,
    root: Root,
) -> Micelles {
    struct Node {
        center: [f32; 3],
        half: f32,
        depth: u8,
        members: Vec<u32>,
        /// Index of the first of the 8 children (in octant order), once split.
        children: Option<usize>,
    }
    fn subdivide(nodes: &mut Vec<Node>, pos: &[[f32; 3]], k: usize) {
        let (center, q, depth) = (nodes[k].center, 0.5 * nodes[k].half, nodes[k].depth + 1);
        let members = std::mem::take(&mut nodes[k].members);
        let first = nodes.len();
        for (o, m) in split_into_octants(pos, &members, center)
            .into_iter()
            .enumerate()
        {
            nodes.push(Node {
                center: octant_center(center, q, o),
                half: q,
                depth,
                members: m,
                children: None,
            });
        }
        nodes[k].children = Some(first);
    }
    let n = pos.len();
    let mut m = Micelles::with_particles(n);
    if n == 0 {
        return m;
    }
    let (center, half, inside) = root.cell(pos);
    let mut nodes = vec![Node {
        center,
        half,
        depth: 0,
        members: Vec::new(),
        children: None,
    }];
    for &i in &inside {
        let x = pos[i as usize];
        let mut k = 0;
        while let Some(first) = nodes[k].children {
            k = first + octant(x, nodes[k].center);
        }
        let (size, depth) = (nodes[k].members.len(), nodes[k].depth);
        match count_rule(size, depth, p.min_pts, p.max_pts, p.max_depth) {
            Some(false) => nodes[k].members.push(i),
            Some(true) => {
                subdivide(&mut nodes, pos, k);
                let child = nodes[k].children.expect("just split") + octant(x, nodes[k].center);
                nodes[child].members.push(i);
            }
            None => {
                nodes[k].members.push(i);
                if scales_want_split(scales, &nodes[k].members, depth, p.epsilon, p.mean_margin) {
                    subdivide(&mut nodes, pos, k);
                }
            }
        }
    }
    // Leaves depth first, octant 0 first: the numbering of the top-down form.
    let mut stack = vec![0usize];
    while let Some(k) = stack.pop() {
        match nodes[k].children {
            Some(first) => stack.extend((first..first + 8).rev()),
            None if !nodes[k].members.is_empty() => {
                let nd = &nodes[k];
                m.push_leaf(pos, &nd.members, nd.center, nd.half, nd.depth);
            }
            None => {}
        }
    }
    push_outsiders(&mut m, pos, &inside, half, p.max_depth);
    m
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

    /// The fluid's cube, a container cube holding the whole cloud, and one that
    /// leaves part of it outside.
    fn roots() -> impl Strategy<Value = Root> {
        prop_oneof![
            Just(Root::Fluid),
            Just(Root::new(
                RootKind::Container,
                &[[-1.0, 0.0, -1.0], [1.0, 1.0, 1.0]]
            )),
            Just(Root::Cube([0.2, 0.5, 0.0], 0.6)),
        ]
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
        fn velocity_entropy_gridding_partitions_the_particles((pos, vel) in cloud(), delta in 0.1f32..2.0, max_pts in 20usize..120, root in roots()) {
            let p = GriddingParams { delta, max_pts, ..GriddingParams::default() };
            let m = grid_by_velocity_entropy(&pos, &vel, &p, root);
            check_invariants(&m, &pos, max_pts, p.max_depth)?;
            let d = grid_by_velocity_entropy(&pos, &vel, &GriddingParams { criterion: Criterion::DensityOnly, ..p }, root);
            check_invariants(&d, &pos, max_pts, p.max_depth)?;
            // The entropy test only adds splits.
            prop_assert!(m.len() >= d.len());
        }

        #[test]
        fn scale_gridding_with_exact_labels_rebuilds_the_exact_tree((pos, vel) in cloud(), root in roots()) {
            let p = GriddingParams::default();
            let exact = grid_by_velocity_entropy(&pos, &vel, &p, root);
            let s = ScaleGriddingParams { epsilon: 0.8, min_pts: p.min_pts, max_pts: p.max_pts, max_depth: p.max_depth, ..ScaleGriddingParams::default() };
            let again = grid_by_scales(&pos, &exact.label, &s, root);
            check_invariants(&again, &pos, s.max_pts, s.max_depth)?;
            prop_assert_eq!(again, exact);
        }

        /// With the container's cube as root, moving one particle anywhere leaves
        /// every micelle of the root octants that held it neither before nor after
        /// untouched, for the exact and the predicted gridding (docs/method.md §2).
        /// With the fluid's cube as root this fails: the root moves with the particle.
        #[test]
        fn a_moved_particle_changes_only_the_octants_on_its_paths((pos, vel) in cloud(), to in (-1.0f32..1.0, 0.0f32..1.0, -1.0f32..1.0), j in 0usize..700) {
            prop_assume!(pos.len() > 200);
            let j = j % pos.len();
            let root = Root::new(RootKind::Container, &[[-1.0, 0.0, -1.0], [1.0, 1.0, 1.0]]);
            let Root::Cube(c, _) = root else { unreachable!() };
            let mut moved = pos.clone();
            moved[j] = [to.0, to.1, to.2];
            let touched = [octant(pos[j], c), octant(moved[j], c)];
            let off_path = |m: &Micelles, p: &[[f32; 3]]| {
                let keep: Vec<usize> = (0..m.len()).filter(|&h| !touched.contains(&octant(m.get(h).cell_center, c))).collect();
                micelle_sets_of(m, p, &keep)
            };
            let p = GriddingParams::default();
            let (a, b) = (grid_by_velocity_entropy(&pos, &vel, &p, root), grid_by_velocity_entropy(&moved, &vel, &p, root));
            prop_assert_eq!(off_path(&a, &pos), off_path(&b, &moved));
            let s = ScaleGriddingParams::default();
            let scales: Vec<u8> = (0..pos.len()).map(|i| (i % 5) as u8).collect();
            let (a, b) = (grid_by_scales(&pos, &scales, &s, root), grid_by_scales(&moved, &scales, &s, root));
            prop_assert_eq!(off_path(&a, &pos), off_path(&b, &moved));
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn insertion_order_gridding_partitions_the_particles((pos, _) in cloud(), seed in 0u32..1000) {
            let scales: Vec<u8> = (0..pos.len() as u32)
                .map(|i| (i.wrapping_mul(2654435761).wrapping_add(seed) >> 24) as u8 % 6)
                .collect();
            let p = ScaleGriddingParams { form: ScaleGriddingForm::InsertionOrder, ..ScaleGriddingParams::default() };
            let m = grid_by_scales(&pos, &scales, &p, Root::Fluid);
            // An insertion splits a leaf only when a particle arrives, so a leaf may
            // end just over max_pts: no size bound here.
            check_invariants(&m, &pos, usize::MAX, p.max_depth)?;
        }
    }

    /// The micelles as (depth, sorted member positions) sets, independent of
    /// numbering and of the order of the particles.
    fn micelle_sets(m: &Micelles, pos: &[[f32; 3]]) -> Vec<(u8, Vec<[u32; 3]>)> {
        micelle_sets_of(m, pos, &(0..m.len()).collect::<Vec<_>>())
    }

    /// [`micelle_sets`] of the micelles `which`.
    fn micelle_sets_of(
        m: &Micelles,
        pos: &[[f32; 3]],
        which: &[usize],
    ) -> Vec<(u8, Vec<[u32; 3]>)> {
        let mut out: Vec<(u8, Vec<[u32; 3]>)> = which
            .iter()
            .map(|&h| {
                let mc = m.get(h);
                let mut ps: Vec<[u32; 3]> = mc
                    .members
                    .iter()
                    .map(|&i| pos[i as usize].map(f32::to_bits))
                    .collect();
                ps.sort();
                (mc.depth, ps)
            })
            .collect();
        out.sort();
        out
    }

    #[test]
    fn the_two_forms_agree_on_lattices_with_uniform_scales() {
        // 8³ lattice points: cells of 512, 64, 8 particles at depths 0, 1, 2.
        let lattice: Vec<[f32; 3]> = (0..512)
            .map(|i| {
                [
                    (i % 8) as f32 * 0.05,
                    (i / 8 % 8) as f32 * 0.05,
                    (i / 64) as f32 * 0.05,
                ]
            })
            .collect();
        for scale in 0..4u8 {
            for shuffle in [0u64, 1, 7] {
                let mut pos = lattice.clone();
                let mut state = shuffle.wrapping_mul(6364136223846793005).wrapping_add(1);
                for i in (1..pos.len()).rev() {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    pos.swap(i, (state >> 33) as usize % (i + 1));
                }
                let scales = vec![scale; pos.len()];
                let top = ScaleGriddingParams::default();
                let ins = ScaleGriddingParams {
                    form: ScaleGriddingForm::InsertionOrder,
                    ..top
                };
                let (a, b) = (
                    grid_by_scales(&pos, &scales, &top, Root::Fluid),
                    grid_by_scales(&pos, &scales, &ins, Root::Fluid),
                );
                assert_eq!(
                    micelle_sets(&a, &pos),
                    micelle_sets(&b, &pos),
                    "scale {scale}, shuffle {shuffle}"
                );
                // Scale 0 or 1: the count rule splits the root only (8 of 64);
                // 2 and 3: the depth-1 cells split too (64 of 8).
                assert_eq!(a.len(), if scale < 2 { 8 } else { 64 });
            }
        }
    }

    #[test]
    fn the_mean_margin_keeps_a_cell_that_a_few_deeper_scales_would_split() {
        // 4³ lattice points: the root (depth 0) holds 64, its octants 8 each, so the
        // count rule alone never splits (16 ≤ 64 ≤ 100) and the scales decide.
        let pos: Vec<[f32; 3]> = (0..64)
            .map(|i| {
                [
                    (i % 4) as f32 * 0.05,
                    (i / 4 % 4) as f32 * 0.05,
                    (i / 16) as f32 * 0.05,
                ]
            })
            .collect();
        let paper = ScaleGriddingParams::default();
        let margin = ScaleGriddingParams {
            mean_margin: 0.5,
            ..paper
        };
        let count = |scales: &[u8], p: &ScaleGriddingParams| {
            grid_by_scales(&pos, scales, p, Root::Fluid).len()
        };
        // Five of 64 particles ask for depth 1: the paper's rule splits the root.
        let few: Vec<u8> = (0..64).map(|i| u8::from(i < 5)).collect();
        assert_eq!(count(&few, &paper), 8);
        assert_eq!(count(&few, &margin), 1);
        // Most ask for depth 1: both split.
        let most: Vec<u8> = (0..64).map(|i| u8::from(i >= 5)).collect();
        assert_eq!(count(&most, &paper), 8);
        assert_eq!(count(&most, &margin), 8);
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
        let m = grid_by_velocity_entropy(&pos, &vel, &GriddingParams::default(), Root::Fluid);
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

    #[test]
    fn particles_outside_the_container_cube_are_micelles_of_their_own() {
        let pos = vec![
            [0.0, 0.5, 0.0],
            [0.1, 0.5, 0.0],
            [0.0, 9.0, 0.0],
            [-7.0, 0.5, 0.0],
        ];
        let vel = vec![[0.0; 3]; 4];
        let p = GriddingParams::default();
        let root = Root::new(RootKind::Container, &[[-1.0, 0.0, -1.0], [1.0, 1.0, 1.0]]);
        let m = grid_by_velocity_entropy(&pos, &vel, &p, root);
        assert_eq!(m.len(), 3);
        assert_eq!(m.micelle_of[0], m.micelle_of[1]);
        assert_eq!(m.label[0], 0);
        assert_eq!(&m.label[2..], &[p.max_depth, p.max_depth]);
        assert_eq!(m.get(1).gravity_center, pos[2]);
        assert_eq!(m.get(2).members, &[3]);
        // The fluid's root grows with the escapee; the container's does not.
        let fluid = grid_by_velocity_entropy(&pos, &vel, &p, Root::Fluid);
        assert!(fluid.cell_half[0] > 4.0 && m.cell_half[0] < 1.1);
        // Without walls there is no container: the fluid's cube.
        assert_eq!(Root::new(RootKind::Container, &[]), Root::Fluid);
    }
}
