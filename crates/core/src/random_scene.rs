//! Random "6K box" scenes (docs/cconv_spec.md §4.4; the recipe of
//! `shared/reference/dfsph/README.md`): 1–3 fluid bodies of random shape, scale and
//! rotation, each placed at the lowest free position of a random (x, z) column of
//! the container, each with one random velocity; then trimmed to an exact particle
//! count.
//!
//! Everything is drawn from one `Pcg64` seeded with the scene seed, so a seed names
//! a scene on every machine.

use crate::mesh::{self, TriMesh};
use crate::sampling::{self, OrientedPoints};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;
use serde::Serialize;

/// The five fluid shapes of DeepLagrangianFluids (`datasets/models/Fluid*.obj`).
pub const FLUID_SHAPES: [&str; 5] = [
    "Fluid.obj",
    "Fluid_001.obj",
    "Fluid_002.obj",
    "Fluid_003.obj",
    "Fluid_004.obj",
];

/// The ten containers of DeepLagrangianFluids' default data set.
pub const CONTAINERS: [&str; 10] = [
    "Box.obj",
    "Box_001.obj",
    "Box_002.obj",
    "Box_003.obj",
    "Box_004.obj",
    "Box_005.obj",
    "Box_006.obj",
    "Box_007.obj",
    "Box_008.obj",
    "Box_009.obj",
];

/// A random scene could not be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RandomSceneError {
    /// A shape or container name is not a built-in mesh.
    #[error("unknown mesh {0:?} (built in: Box*.obj, Fluid*.obj)")]
    UnknownMesh(String),
    /// No attempt reached the requested particle count.
    #[error(
        "seed {seed}: no scene with at least {particles} particles in {attempts} attempts (bodies too small for this count)"
    )]
    TooFewParticles {
        /// The scene seed.
        seed: u64,
        /// The requested count.
        particles: usize,
        /// Attempts made.
        attempts: usize,
    },
}

/// Parameters of the generator. `Default` is the "6K box" setting
/// (`--default-box --const-fluid-particles 6000`, docs/cconv_spec.md §4.4 and §4.6).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RandomSceneParams {
    /// Exact number of fluid particles; 0 keeps every sampled particle. Default 6000.
    pub particles: usize,
    /// Particle radius r (m). Default 0.025.
    pub radius: f64,
    /// Containers drawn from uniformly. Default `["Box.obj"]` (the 6K-box set).
    pub containers: Vec<String>,
    /// Fluid shapes drawn from uniformly. Default the five [`FLUID_SHAPES`].
    pub shapes: Vec<String>,
    /// Bodies per scene, drawn uniformly from this inclusive range. Default 1..=3.
    pub num_objects: (u32, u32),
    /// Body scale range. Default U(0.5, 1.5).
    pub scale: (f64, f64),
    /// |vx|, |vz| bound of the initial velocity (m/s). Default 2.
    pub speed_xz: f64,
    /// |vy| bound of the initial velocity (m/s). Default 0.5.
    pub speed_y: f64,
    /// Whole-scene attempts before giving up. Default 100.
    pub scene_attempts: usize,
    /// Placement attempts per body (a new shape, scale and rotation each). Default 10.
    pub body_attempts: usize,
    /// Erosions of the free space by a 3×3×3 element, the wall margin (each about
    /// 2r). Default 3.
    pub erosions: usize,
}

impl Default for RandomSceneParams {
    fn default() -> Self {
        Self {
            particles: 6000,
            radius: crate::PARTICLE_RADIUS as f64,
            containers: vec!["Box.obj".into()],
            shapes: FLUID_SHAPES.iter().map(|s| s.to_string()).collect(),
            num_objects: (1, 3),
            scale: (0.5, 1.5),
            speed_xz: 2.0,
            speed_y: 0.5,
            scene_attempts: 100,
            body_attempts: 10,
            erosions: 3,
        }
    }
}

/// One fluid body as placed: `p_world = (scale · p_mesh) R + translation`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Body {
    /// Mesh file name.
    pub shape: String,
    /// Uniform scale of the mesh.
    pub scale: f64,
    /// Rotation matrix R, applied to row vectors (`p R`).
    pub rotation: [[f64; 3]; 3],
    /// Translation after rotation (m).
    pub translation: [f64; 3],
    /// Initial velocity of every particle of the body (m/s).
    pub velocity: [f32; 3],
    /// Particles sampled for the body.
    pub n_sampled: usize,
    /// Particles kept after trimming to the scene's count.
    pub n_particles: usize,
}

/// A generated scene: container, its wall particles, and the fluid's initial state.
#[derive(Clone, Debug)]
pub struct RandomScene {
    /// The seed it was made from.
    pub seed: u64,
    /// Container mesh file name.
    pub container_name: String,
    /// Container mesh.
    pub container: TriMesh,
    /// Wall particles (DLF count rule, Poisson disk) with inward normals.
    pub boundary: OrientedPoints,
    /// Fluid positions (m), bodies concatenated in placement order.
    pub pos: Vec<[f32; 3]>,
    /// Fluid velocities (m/s).
    pub vel: Vec<[f32; 3]>,
    /// The bodies that survived trimming.
    pub bodies: Vec<Body>,
    /// What happened, for the scene's info file.
    pub log: Vec<String>,
}

fn builtin(name: &str) -> Result<TriMesh, RandomSceneError> {
    mesh::builtin(name).ok_or_else(|| RandomSceneError::UnknownMesh(name.to_owned()))
}

/// A uniformly distributed random rotation (Arvo 1992, "Fast random rotation
/// matrices"): a random rotation about the pole followed by a random Householder
/// reflection mapping the pole to a random direction, negated to stay proper.
pub fn random_rotation(rng: &mut impl Rng) -> [[f64; 3]; 3] {
    let tau = std::f64::consts::TAU;
    let (x1, x2, x3): (f64, f64, f64) = (rng.random(), rng.random(), rng.random());
    let theta = tau * x1;
    let phi = tau * x2;
    let z = x3;
    let (st, ct) = theta.sin_cos();
    let r = [[ct, st, 0.0], [-st, ct, 0.0], [0.0, 0.0, 1.0]];
    let v = [phi.cos() * z.sqrt(), phi.sin() * z.sqrt(), (1.0 - z).sqrt()];
    // M = (2 v vᵀ - I) R
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let h = |a: usize, b: usize| 2.0 * v[a] * v[b] - if a == b { 1.0 } else { 0.0 };
            m[i][j] = (0..3).map(|k| h(i, k) * r[k][j]).sum();
        }
    }
    m
}

/// Voxelised free space of the container (voxel 2.01 r, docs/cconv_spec.md §4.4).
struct FreeSpace {
    origin: [f64; 3],
    voxel: f64,
    dims: [usize; 3],
    free: Vec<bool>,
}

impl FreeSpace {
    fn index(&self, x: usize, y: usize, z: usize) -> usize {
        x + self.dims[0] * (y + self.dims[1] * z)
    }

    /// Voxel containing `p`, if inside the grid.
    fn voxel_of(&self, p: [f64; 3]) -> Option<[usize; 3]> {
        let mut v = [0usize; 3];
        for a in 0..3 {
            let k = ((p[a] - self.origin[a]) / self.voxel).floor();
            if k < 0.0 || k >= self.dims[a] as f64 {
                return None;
            }
            v[a] = k as usize;
        }
        Some(v)
    }

    fn new(container: &TriMesh, boundary: &[[f32; 3]], radius: f64, erosions: usize) -> FreeSpace {
        let voxel = 2.01 * radius;
        let (lo, hi) = container.bounds();
        let origin = lo.map(|v| v - voxel);
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / voxel).ceil() as usize + 3);
        let centres = origin.map(|v| v + 0.5 * voxel);
        let mut fs = FreeSpace {
            origin,
            voxel,
            dims,
            free: sampling::lattice_inside(container, centres, voxel, dims),
        };
        // Voxels touched by a wall particle's ±r box are taken.
        for p in boundary {
            fs.mark_taken([p[0] as f64, p[1] as f64, p[2] as f64], radius);
        }
        for _ in 0..erosions {
            fs.erode();
        }
        fs
    }

    fn mark_taken(&mut self, p: [f64; 3], r: f64) {
        for corner in 0..8 {
            let c = [0, 1, 2].map(|a| p[a] + if corner >> a & 1 == 1 { r } else { -r });
            if let Some([x, y, z]) = self.voxel_of(c) {
                let i = self.index(x, y, z);
                self.free[i] = false;
            }
        }
    }

    /// One erosion by the 3×3×3 structuring element: a voxel stays free only if all
    /// 26 neighbours are free (outside the grid counts as taken).
    fn erode(&mut self) {
        let [nx, ny, nz] = self.dims;
        let mut out = vec![false; self.free.len()];
        for z in 1..nz.saturating_sub(1) {
            for y in 1..ny.saturating_sub(1) {
                for x in 1..nx.saturating_sub(1) {
                    let all = (0..27).all(|k| {
                        self.free[self.index(x + k % 3 - 1, y + (k / 3) % 3 - 1, z + k / 9 - 1)]
                    });
                    out[self.index(x, y, z)] = all;
                }
            }
        }
        self.free = out;
    }

    /// `up[i]`: free voxels in a row from voxel i upward (+y), i included.
    fn up_runs(&self) -> Vec<u16> {
        let [nx, ny, nz] = self.dims;
        let mut up = vec![0u16; self.free.len()];
        for z in 0..nz {
            for x in 0..nx {
                let mut run = 0u16;
                for y in (0..ny).rev() {
                    let i = self.index(x, y, z);
                    run = if self.free[i] { run + 1 } else { 0 };
                    up[i] = run;
                }
            }
        }
        up
    }
}

/// A body's voxel mask as vertical runs `(x, z, y0, len)` relative to its own grid.
struct Mask {
    dims: [usize; 3],
    runs: Vec<(usize, usize, usize, usize)>,
    lo: [f64; 3],
}

impl Mask {
    fn new(points: &[[f64; 3]], r: f64, voxel: f64) -> Mask {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] - r);
                hi[a] = hi[a].max(p[a] + r);
            }
        }
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / voxel).floor() as usize + 1);
        let mut occ = vec![false; dims[0] * dims[1] * dims[2]];
        for p in points {
            for corner in 0..8 {
                let k = [0, 1, 2].map(|a| {
                    let c = p[a] + if corner >> a & 1 == 1 { r } else { -r };
                    (((c - lo[a]) / voxel).floor() as usize).min(dims[a] - 1)
                });
                occ[k[0] + dims[0] * (k[1] + dims[1] * k[2])] = true;
            }
        }
        let mut runs = Vec::new();
        for z in 0..dims[2] {
            for x in 0..dims[0] {
                let mut y = 0;
                while y < dims[1] {
                    if occ[x + dims[0] * (y + dims[1] * z)] {
                        let y0 = y;
                        while y < dims[1] && occ[x + dims[0] * (y + dims[1] * z)] {
                            y += 1;
                        }
                        runs.push((x, z, y0, y - y0));
                    } else {
                        y += 1;
                    }
                }
            }
        }
        // Long runs first: they reject most misplacements at the first check.
        runs.sort_by_key(|r| std::cmp::Reverse(r.3));
        Mask { dims, runs, lo }
    }

    /// For each (x, z) offset, the lowest y offset at which the mask fits.
    fn lowest_placements(&self, fs: &FreeSpace, up: &[u16]) -> Vec<[usize; 3]> {
        let mut out = Vec::new();
        let [nx, ny, nz] = fs.dims;
        if self.dims[0] > nx || self.dims[1] > ny || self.dims[2] > nz {
            return out;
        }
        for oz in 0..=nz - self.dims[2] {
            for ox in 0..=nx - self.dims[0] {
                for oy in 0..=ny - self.dims[1] {
                    let fits = self.runs.iter().all(|&(x, z, y0, len)| {
                        up[fs.index(ox + x, oy + y0, oz + z)] as usize >= len
                    });
                    if fits {
                        out.push([ox, oy, oz]);
                        break;
                    }
                }
            }
        }
        out
    }
}

/// Makes the scene of `seed` (see the module docs for the recipe).
pub fn generate(seed: u64, params: &RandomSceneParams) -> Result<RandomScene, RandomSceneError> {
    let mut rng = Pcg64::seed_from_u64(seed);
    let r = params.radius;
    let mut log = Vec::new();
    let container_name = params.containers[rng.random_range(0..params.containers.len())].clone();
    let container = builtin(&container_name)?;
    let boundary = sampling::dlf_wall_particles(&container, r, &mut rng);
    let shapes: Vec<(String, TriMesh)> = params
        .shapes
        .iter()
        .map(|s| builtin(s).map(|m| (s.clone(), m)))
        .collect::<Result<_, _>>()?;
    let base_free = FreeSpace::new(&container, &boundary.pos, r, params.erosions);

    for attempt in 0..params.scene_attempts {
        let mut free = FreeSpace {
            free: base_free.free.clone(),
            ..base_free
        };
        let n_obj = rng.random_range(params.num_objects.0..=params.num_objects.1);
        let mut bodies: Vec<(Body, Vec<[f32; 3]>)> = Vec::new();
        for obj in 0..n_obj {
            for attempt_body in 0..params.body_attempts {
                let (shape, mesh) = &shapes[rng.random_range(0..shapes.len())];
                let scale = rng.random_range(params.scale.0..params.scale.1);
                let scaled = mesh.map_vertices(|v| v.map(|c| c * scale));
                let rot = random_rotation(&mut rng);
                let pts: Vec<[f64; 3]> = sampling::sample_volume_lattice(&scaled, r)
                    .iter()
                    .map(|p| {
                        let p = p.map(|c| c as f64);
                        [0, 1, 2].map(|j| (0..3).map(|i| p[i] * rot[i][j]).sum())
                    })
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                let mask = Mask::new(&pts, r, free.voxel);
                let candidates = mask.lowest_placements(&free, &free.up_runs());
                if candidates.is_empty() {
                    log.push(format!("attempt {attempt} obj {obj} try {attempt_body}: no room for {shape} scale {scale:.3}"));
                    continue;
                }
                let o = candidates[rng.random_range(0..candidates.len())];
                let t = [0, 1, 2].map(|a| free.origin[a] + o[a] as f64 * free.voxel - mask.lo[a]);
                let placed: Vec<[f32; 3]> = pts
                    .iter()
                    .map(|p| [0, 1, 2].map(|a| (p[a] + t[a]) as f32))
                    .collect();
                for p in &placed {
                    free.mark_taken(p.map(|c| c as f64), r);
                }
                let velocity = [
                    rng.random_range(-params.speed_xz..params.speed_xz) as f32,
                    rng.random_range(-params.speed_y..params.speed_y) as f32,
                    rng.random_range(-params.speed_xz..params.speed_xz) as f32,
                ];
                log.push(format!("attempt {attempt} obj {obj} try {attempt_body}: placed {shape} scale {scale:.3} ({} particles)", placed.len()));
                bodies.push((
                    Body {
                        shape: shape.clone(),
                        scale,
                        rotation: rot,
                        translation: t,
                        velocity,
                        n_sampled: placed.len(),
                        n_particles: placed.len(),
                    },
                    placed,
                ));
                break;
            }
        }
        let total: usize = bodies.iter().map(|b| b.1.len()).sum();
        if total == 0 || total < params.particles {
            log.push(format!(
                "attempt {attempt}: {total} particles < {}; redraw",
                params.particles
            ));
            continue;
        }
        if params.particles > 0 {
            trim(&mut bodies, params.particles, &mut log);
        }
        let mut scene = RandomScene {
            seed,
            container_name,
            container,
            boundary,
            pos: Vec::new(),
            vel: Vec::new(),
            bodies: Vec::new(),
            log,
        };
        for (mut body, pts) in bodies {
            body.n_particles = pts.len();
            scene
                .vel
                .extend(std::iter::repeat_n(body.velocity, pts.len()));
            scene.pos.extend(pts);
            scene.bodies.push(body);
        }
        return Ok(scene);
    }
    Err(RandomSceneError::TooFewParticles {
        seed,
        particles: params.particles,
        attempts: params.scene_attempts,
    })
}

/// Trims to exactly `target` particles: while there is a surplus, the smallest body
/// goes if it holds no more than the surplus, otherwise its last `surplus`
/// particles (lattice order) are cut.
fn trim(bodies: &mut Vec<(Body, Vec<[f32; 3]>)>, target: usize, log: &mut Vec<String>) {
    loop {
        let total: usize = bodies.iter().map(|b| b.1.len()).sum();
        if total <= target {
            return;
        }
        let surplus = total - target;
        let (k, n) = bodies
            .iter()
            .enumerate()
            .map(|(k, b)| (k, b.1.len()))
            .min_by_key(|&(_, n)| n)
            .expect("a surplus implies a body");
        if n <= surplus {
            log.push(format!("drop body {k} ({n} particles)"));
            bodies.remove(k);
        } else {
            log.push(format!("trim {surplus} particles from body {k}"));
            bodies[k].1.truncate(n - surplus);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neighbors::{SearchParams, search};

    fn det(m: &[[f64; 3]; 3]) -> f64 {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    }

    #[test]
    fn rotations_are_proper_and_unbiased() {
        let mut rng = Pcg64::seed_from_u64(3);
        let mut mean_col = [0.0; 3];
        let n = 4000;
        for _ in 0..n {
            let m = random_rotation(&mut rng);
            approx::assert_relative_eq!(det(&m), 1.0, epsilon = 1e-12);
            for i in 0..3 {
                for j in 0..3 {
                    let d: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
                    approx::assert_relative_eq!(d, if i == j { 1.0 } else { 0.0 }, epsilon = 1e-12);
                }
            }
            for a in 0..3 {
                mean_col[a] += m[a][1] / n as f64;
            }
        }
        // The image of the y axis is uniform on the sphere: its mean is ~0.
        assert!(mean_col.iter().all(|v| v.abs() < 0.05), "{mean_col:?}");
    }

    #[test]
    fn six_k_scenes_are_exact_inside_and_non_overlapping() {
        let params = RandomSceneParams::default();
        for seed in [1u64, 2, 3] {
            let s = generate(seed, &params).unwrap();
            assert_eq!(s.pos.len(), 6000, "seed {seed}");
            assert_eq!(s.vel.len(), 6000);
            assert_eq!(s.boundary.len(), 38706);
            assert_eq!(s.bodies.iter().map(|b| b.n_particles).sum::<usize>(), 6000);
            assert!((1..=3).contains(&s.bodies.len()));
            // Wall margin: three erosions of 2.01 r voxels keep fluid ≥ ~0.1 m inside.
            for p in &s.pos {
                assert!(
                    p[0].abs() < 0.95 && p[2].abs() < 0.95 && p[1] > 0.05 && p[1] < 3.95,
                    "seed {seed}: {p:?}"
                );
            }
            // No two particles closer than ~2r·0.99 (bodies do not overlap).
            let close = search(&s.pos, &s.pos, SearchParams::new(0.045));
            assert_eq!(close.num_pairs(), 0, "seed {seed}: overlapping particles");
            for b in &s.bodies {
                assert!(
                    b.velocity[0].abs() <= 2.0
                        && b.velocity[1].abs() <= 0.5
                        && b.velocity[2].abs() <= 2.0
                );
                assert!((0.5..1.5).contains(&b.scale));
            }
        }
    }

    #[test]
    fn a_seed_names_a_scene() {
        let params = RandomSceneParams::default();
        let a = generate(11, &params).unwrap();
        let b = generate(11, &params).unwrap();
        assert_eq!(a.pos, b.pos);
        assert_eq!(a.bodies, b.bodies);
        let c = generate(12, &params).unwrap();
        assert_ne!(a.pos, c.pos);
    }

    #[test]
    fn bodies_rest_on_the_lowest_free_height() {
        // One cube at scale 1 (8000 particles, 1 m wide) with all particles kept: the
        // lowest placement puts its bottom at the floor margin, whatever the rotation.
        let params = RandomSceneParams {
            particles: 0,
            shapes: vec!["Fluid_002.obj".into()],
            num_objects: (1, 1),
            ..RandomSceneParams::default()
        };
        let s = generate(5, &params).unwrap();
        let min_y = s.pos.iter().map(|p| p[1]).fold(f32::INFINITY, f32::min);
        assert!(
            min_y > 0.1 && min_y < 0.25,
            "lowest particle at y = {min_y}"
        );
    }

    #[test]
    fn impossible_counts_are_reported() {
        let params = RandomSceneParams {
            particles: 10_000_000,
            scene_attempts: 2,
            ..RandomSceneParams::default()
        };
        let e = generate(1, &params).unwrap_err().to_string();
        assert!(
            e.contains("no scene with at least 10000000 particles in 2 attempts"),
            "{e}"
        );
    }
}
