//! Particle sampling of meshes: static wall particles on a surface (docs/cconv_spec.md §4.5)
//! and fluid particles filling a closed volume (docs/cconv_spec.md §1.6, §4.4).

use crate::mesh::{TriMesh, cross, dot, norm, sub};
use crate::neighbors::{SearchParams, search_within};
use rand::Rng;
use std::cmp::Ordering;
use std::collections::BinaryHeap;

/// Static particles with unit normals, e.g. the container walls.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OrientedPoints {
    /// Positions (m).
    pub pos: Vec<[f32; 3]>,
    /// Unit normals; for a container they point into the fluid domain.
    pub normals: Vec<[f32; 3]>,
}

impl OrientedPoints {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Appends another set.
    pub fn extend(&mut self, other: &OrientedPoints) {
        self.pos.extend_from_slice(&other.pos);
        self.normals.extend_from_slice(&other.normals);
    }
}

/// DeepLagrangianFluids' wall particle count, `int(1.9 · area / (π r²))`
/// (docs/cconv_spec.md §4.5): 38,706 for Box.obj at r = 0.025 m.
pub fn dlf_surface_count(area: f64, radius: f64) -> usize {
    (1.9 * area / (std::f64::consts::PI * radius * radius)).floor() as usize
}

/// The wall particles of `mesh` as DeepLagrangianFluids samples them: the
/// [`dlf_surface_count`] for `radius`, Poisson-disk spaced, normals into the
/// container (docs/cconv_spec.md §4.5).
pub fn dlf_wall_particles(mesh: &TriMesh, radius: f64, rng: &mut impl Rng) -> OrientedPoints {
    let count = dlf_surface_count(mesh.surface_area(), radius);
    sample_surface_poisson(mesh, count, PoissonDiskParams::default(), rng)
}

/// Parameters of Poisson-disk surface sampling by weighted sample elimination
/// (Yuksel 2015, the method behind Open3D's `sample_points_poisson_disk`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PoissonDiskParams {
    /// Candidates drawn uniformly per output point before elimination. Default 5, as
    /// Open3D's `init_factor`.
    pub init_factor: usize,
    /// Exponent α of the weight `(1 - d / 2r_max)^α`. Default 8 (Yuksel).
    pub alpha: f64,
    /// Weight-limiting β. Default 0.65 (Yuksel).
    pub beta: f64,
    /// Weight-limiting γ. Default 1.5 (Yuksel).
    pub gamma: f64,
}

impl Default for PoissonDiskParams {
    fn default() -> Self {
        Self {
            init_factor: 5,
            alpha: 8.0,
            beta: 0.65,
            gamma: 1.5,
        }
    }
}

/// Samples `count` points on the surface of `mesh` with blue-noise spacing, each with
/// the unit normal of its triangle negated — for the outward-wound container meshes
/// of DeepLagrangianFluids that normal points into the container (docs/cconv_spec.md §4.5).
/// Degenerate (zero-area) triangles are never sampled.
pub fn sample_surface_poisson(
    mesh: &TriMesh,
    count: usize,
    params: PoissonDiskParams,
    rng: &mut impl Rng,
) -> OrientedPoints {
    let area = mesh.surface_area();
    if count == 0 || area <= 0.0 {
        return OrientedPoints::default();
    }
    let candidates = sample_surface_uniform(mesh, count * params.init_factor.max(1), rng);
    if params.init_factor <= 1 {
        return candidates;
    }
    let m = candidates.len();
    // Yuksel 2015, §3 (2D sampling domain): the largest Poisson radius for `count`
    // points on area A, and the neighbourhood 2·r_max over which weights act.
    let r_max = (area / (2.0 * 3f64.sqrt() * count as f64)).sqrt();
    let r_min = r_max * params.beta * (1.0 - (count as f64 / m as f64).powf(params.gamma));
    let d_max = 2.0 * r_max;
    let list = search_within(&candidates.pos, SearchParams::new(d_max as f32));
    let weight = |d2: f32| {
        let d = (d2 as f64).sqrt().max(2.0 * r_min);
        (1.0 - d / d_max).max(0.0).powf(params.alpha)
    };
    let mut w: Vec<f64> = (0..m)
        .map(|i| list.distances_sq(i).iter().map(|&d2| weight(d2)).sum())
        .collect();

    #[derive(PartialEq)]
    struct Entry(f64, u32);
    impl Eq for Entry {}
    impl PartialOrd for Entry {
        fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
            Some(self.cmp(other))
        }
    }
    impl Ord for Entry {
        fn cmp(&self, other: &Self) -> Ordering {
            self.0.total_cmp(&other.0).then(other.1.cmp(&self.1))
        }
    }
    // A max-heap with lazy deletion: weights only decrease, so an entry whose
    // weight no longer matches the point's current weight is stale and skipped.
    let mut heap: BinaryHeap<Entry> = (0..m).map(|i| Entry(w[i], i as u32)).collect();
    let mut alive = vec![true; m];
    let mut remaining = m;
    while remaining > count {
        let Some(Entry(wi, i)) = heap.pop() else {
            break;
        };
        let i = i as usize;
        if !alive[i] || wi != w[i] {
            continue;
        }
        alive[i] = false;
        remaining -= 1;
        for (&j, &d2) in list.neighbors(i).iter().zip(list.distances_sq(i)) {
            let j = j as usize;
            if alive[j] {
                w[j] -= weight(d2);
                heap.push(Entry(w[j], j as u32));
            }
        }
    }
    let mut out = OrientedPoints::default();
    for i in (0..m).filter(|&i| alive[i]) {
        out.pos.push(candidates.pos[i]);
        out.normals.push(candidates.normals[i]);
    }
    out
}

/// Samples `count` points uniformly by area, normals as in [`sample_surface_poisson`].
pub fn sample_surface_uniform(mesh: &TriMesh, count: usize, rng: &mut impl Rng) -> OrientedPoints {
    let mut cdf = Vec::with_capacity(mesh.triangles.len());
    let mut acc = 0.0;
    for t in 0..mesh.triangles.len() {
        acc += mesh.triangle_area(t);
        cdf.push(acc);
    }
    let mut out = OrientedPoints::default();
    if acc <= 0.0 {
        return out;
    }
    out.pos.reserve(count);
    out.normals.reserve(count);
    for _ in 0..count {
        let u = rng.random::<f64>() * acc;
        let t = cdf.partition_point(|&c| c <= u).min(cdf.len() - 1);
        let [a, b, c] = mesh.corners(t);
        // Uniform barycentric sample (Osada et al. 2002): √u1 picks the distance
        // from vertex a, u2 the position along the opposite edge.
        let s = rng.random::<f64>().sqrt();
        let u2 = rng.random::<f64>();
        let p = [0, 1, 2].map(|k| (1.0 - s) * a[k] + s * (1.0 - u2) * b[k] + s * u2 * c[k]);
        let n = mesh.area_normal(t);
        let len = norm(n);
        out.pos.push(p.map(|v| v as f32));
        out.normals.push(n.map(|v| (-v / len) as f32));
    }
    out
}

/// Fills a closed mesh with particles on a regular lattice of spacing 2r, the way
/// SPlisHSPlasH's VolumeSampling (mode 0) does: lattice points at
/// `bounds.min + r + k·2r` per axis, kept when strictly inside the mesh. Order: x
/// fastest, then y, then z ("lattice order"). At scale 1 this gives the counts of
/// `shared/reference/geometry/README.md` to within 0.5 %.
pub fn sample_volume_lattice(mesh: &TriMesh, radius: f64) -> Vec<[f32; 3]> {
    let (lo, _) = mesh.bounds();
    let spacing = 2.0 * radius;
    let origin = lo.map(|v| v + radius);
    let n = lattice_dims(mesh, radius);
    let inside = lattice_inside(mesh, origin, spacing, n);
    let mut out = Vec::new();
    for (i, _) in inside.iter().enumerate().filter(|(_, v)| **v) {
        let k = [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])];
        out.push([0, 1, 2].map(|a| (origin[a] + k[a] as f64 * spacing) as f32));
    }
    out
}

/// The lattice points per axis that [`sample_volume_lattice`] tests for `mesh`.
pub fn lattice_dims(mesh: &TriMesh, radius: f64) -> [usize; 3] {
    let (lo, hi) = mesh.bounds();
    let spacing = 2.0 * radius;
    [0, 1, 2].map(|a| ((hi[a] - lo[a]) / spacing + 1e-6).floor() as usize + 1)
}

/// The most lattice points a fluid body may be sampled from by default: 200
/// million (a 6K-box body tests about 12,000). Past the limit
/// ([`max_lattice_points`]) a scene is refused before memory is taken.
pub const MAX_LATTICE_POINTS: usize = 200_000_000;

static LATTICE_LIMIT: std::sync::atomic::AtomicUsize =
    std::sync::atomic::AtomicUsize::new(MAX_LATTICE_POINTS);

/// The process's lattice limit: [`MAX_LATTICE_POINTS`] unless
/// [`set_max_lattice_points`] (the CLI's `--max-lattice-points`) changed it.
pub fn max_lattice_points() -> usize {
    LATTICE_LIMIT.load(std::sync::atomic::Ordering::Relaxed)
}

/// Sets the process's lattice limit.
pub fn set_max_lattice_points(limit: usize) {
    LATTICE_LIMIT.store(limit, std::sync::atomic::Ordering::Relaxed);
}

/// Which points of the lattice `origin + k·spacing` (k < n per axis, x fastest) lie
/// strictly inside the closed mesh.
///
/// Inside is decided by the parity of crossings of a ray along +x; the rays are
/// offset by ~1e-9 m in y and z so that none passes exactly through a mesh edge or
/// vertex (lattice-aligned meshes would otherwise be ambiguous).
pub fn lattice_inside(mesh: &TriMesh, origin: [f64; 3], spacing: f64, n: [usize; 3]) -> Vec<bool> {
    const DY: f64 = 0.987_654_3e-9;
    const DZ: f64 = 1.234_567_8e-9;
    // Per triangle: its corners and y/z bounds, for quick rejection.
    let tris: Vec<([[f64; 3]; 3], [f64; 4])> = (0..mesh.triangles.len())
        .map(|t| {
            let c = mesh.corners(t);
            let b = [
                c[0][1].min(c[1][1]).min(c[2][1]),
                c[0][1].max(c[1][1]).max(c[2][1]),
                c[0][2].min(c[1][2]).min(c[2][2]),
                c[0][2].max(c[1][2]).max(c[2][2]),
            ];
            (c, b)
        })
        .collect();
    let mut out = vec![false; n[0] * n[1] * n[2]];
    let mut hits: Vec<f64> = Vec::new();
    for kz in 0..n[2] {
        let z = origin[2] + kz as f64 * spacing + DZ;
        for ky in 0..n[1] {
            let y = origin[1] + ky as f64 * spacing + DY;
            hits.clear();
            for (c, b) in &tris {
                if y < b[0] || y > b[1] || z < b[2] || z > b[3] {
                    continue;
                }
                if let Some(x) = ray_x_hit(c, y, z) {
                    hits.push(x);
                }
            }
            if hits.is_empty() {
                continue;
            }
            hits.sort_unstable_by(f64::total_cmp);
            let row = n[0] * (ky + n[1] * kz);
            for kx in 0..n[0] {
                let x = origin[0] + kx as f64 * spacing;
                out[row + kx] = hits.partition_point(|&h| h < x) % 2 == 1;
            }
        }
    }
    out
}

/// x coordinate where the line {(t, y, z)} meets triangle `c`, if it does.
fn ray_x_hit(c: &[[f64; 3]; 3], y: f64, z: f64) -> Option<f64> {
    // Barycentric coordinates of (y, z) in the triangle projected onto the yz plane.
    let e = |a: [f64; 3], b: [f64; 3]| (b[1] - a[1]) * (z - a[2]) - (b[2] - a[2]) * (y - a[1]);
    let w0 = e(c[1], c[2]);
    let w1 = e(c[2], c[0]);
    let w2 = e(c[0], c[1]);
    let inside = (w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0) || (w0 <= 0.0 && w1 <= 0.0 && w2 <= 0.0);
    let sum = w0 + w1 + w2;
    if !inside || sum == 0.0 {
        return None;
    }
    Some((w0 * c[0][0] + w1 * c[1][0] + w2 * c[2][0]) / sum)
}

/// Blue-noise quality of a point set: the smallest and the mean nearest-neighbour
/// distance (m). Points closer than `search_radius` are considered; a point with no
/// neighbour in range counts as `search_radius`.
pub fn nearest_neighbor_stats(points: &[[f32; 3]], search_radius: f32) -> (f64, f64) {
    let list = search_within(points, SearchParams::new(search_radius));
    let mut min = f64::INFINITY;
    let mut sum = 0.0;
    for q in 0..list.num_queries() {
        let d = list
            .distances_sq(q)
            .iter()
            .fold(search_radius as f64 * search_radius as f64, |m, &d2| {
                m.min(d2 as f64)
            })
            .sqrt();
        min = min.min(d);
        sum += d;
    }
    (min, sum / list.num_queries().max(1) as f64)
}

/// Signed volume of a closed mesh (m³; positive for outward winding).
pub fn signed_volume(mesh: &TriMesh) -> f64 {
    (0..mesh.triangles.len())
        .map(|t| {
            let [a, b, c] = mesh.corners(t);
            dot(a, cross(sub(b, a), sub(c, a))) / 6.0
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::builtin;
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    #[test]
    fn box_obj_gets_38706_wall_particles_with_inward_normals() {
        let mesh = builtin("Box.obj").unwrap();
        let n = dlf_surface_count(mesh.surface_area(), 0.025);
        assert_eq!(n, 38706);
        let mut rng = Pcg64::seed_from_u64(7);
        let pts = sample_surface_poisson(&mesh, n, PoissonDiskParams::default(), &mut rng);
        assert_eq!(pts.len(), n);
        for (p, nrm) in pts.pos.iter().zip(&pts.normals) {
            let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
            assert!((len - 1.0).abs() < 1e-6);
            // On the surface of the box, normal toward the centre (0, 2, 0).
            let to_centre = [-p[0], 2.0 - p[1], -p[2]];
            assert!(nrm[0] * to_centre[0] + nrm[1] * to_centre[1] + nrm[2] * to_centre[2] > 0.0);
            let on_face = (p[0].abs() - 1.0).abs() < 1e-6
                || (p[2].abs() - 1.0).abs() < 1e-6
                || p[1].abs() < 1e-6
                || (p[1] - 4.0).abs() < 1e-6;
            assert!(on_face, "{p:?}");
        }
        // Hexagonal packing at this density has spacing 1.38 r, so no set of this
        // size reaches 1.5 r; elimination gives a mean nearest distance near 1.1 r and
        // keeps every pair apart by well over half that (uniform random: 0.6 r mean).
        let r = 0.025;
        let (min, mean) = nearest_neighbor_stats(&pts.pos, 0.1);
        eprintln!(
            "Box.obj Poisson-disk: min nearest {:.3} r, mean nearest {:.3} r",
            min / r,
            mean / r
        );
        assert!(min > 0.6 * r, "min nearest distance {min}");
        assert!(mean > 1.05 * r, "mean nearest distance {mean}");
        let uniform = sample_surface_uniform(&mesh, n, &mut rng);
        let (umin, umean) = nearest_neighbor_stats(&uniform.pos, 0.1);
        eprintln!(
            "Box.obj uniform: min nearest {:.3} r, mean nearest {:.3} r",
            umin / r,
            umean / r
        );
        assert!(umean < 0.8 * mean && umin < 0.1 * r);
    }

    #[test]
    fn lattice_counts_match_splishsplash_volume_sampling() {
        // Counts at scale 1 listed in shared/reference/geometry/README.md.
        let expected = [
            ("Fluid.obj", 8000),
            ("Fluid_001.obj", 4050),
            ("Fluid_002.obj", 3024),
            ("Fluid_003.obj", 2088),
            ("Fluid_004.obj", 6320),
        ];
        for (name, count) in expected {
            let mesh = builtin(name).unwrap();
            let pts = sample_volume_lattice(&mesh, 0.025);
            let rel = (pts.len() as f64 - count as f64).abs() / count as f64;
            assert!(
                rel < 0.01,
                "{name}: {} particles, SPlisHSPlasH gives {count}",
                pts.len()
            );
        }
    }

    #[test]
    fn lattice_points_are_inside_and_spaced_2r() {
        let mesh = builtin("Fluid.obj").unwrap();
        let pts = sample_volume_lattice(&mesh, 0.025);
        assert_eq!(pts.len(), 8000);
        assert!(pts.iter().all(|p| p.iter().all(|v| v.abs() < 0.5)));
        let (min, mean) = nearest_neighbor_stats(&pts, 0.2);
        approx::assert_relative_eq!(min, 0.05, max_relative = 1e-5);
        approx::assert_relative_eq!(mean, 0.05, max_relative = 1e-5);
    }

    #[test]
    fn signed_volume_of_the_box() {
        approx::assert_relative_eq!(
            signed_volume(&builtin("Box.obj").unwrap()),
            16.0,
            epsilon = 1e-9
        );
    }
}
