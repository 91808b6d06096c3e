//! The particle data every solver, network and file shares: the container's wall
//! particles as the networks see them, and a ground-truth sequence of frames
//! (what evaluation compares against and what training samples from).

use crate::neighbors::PointGrid;

/// The axis-aligned bounding box (lo, hi) of the finite points among `points`;
/// `None` when there are none.
pub fn bounding_box<'a>(
    points: impl IntoIterator<Item = &'a [f32; 3]>,
) -> Option<([f32; 3], [f32; 3])> {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points
        .into_iter()
        .filter(|p| p.iter().all(|c| c.is_finite()))
    {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo[0] <= hi[0]).then_some((lo, hi))
}

/// Wall particles with their normals (pointing into the container): the
/// networks' obstacle input, and a record file's `box` / `box_normals`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Walls {
    /// Wall particle positions (m).
    pub pos: Vec<[f32; 3]>,
    /// Their unit normals.
    pub normals: Vec<[f32; 3]>,
}

impl Walls {
    /// Number of wall particles.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// A grid over the positions for radius searches up to `radius`.
    pub fn grid(&self, radius: f32) -> PointGrid {
        PointGrid::new(&self.pos, radius)
    }

    /// The positions' axis-aligned bounding box shrunk by `margin` on every side.
    pub fn inner_bounds(&self, margin: f32) -> ([f32; 3], [f32; 3]) {
        let (lo, hi) =
            bounding_box(&self.pos).unwrap_or(([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]));
        (lo.map(|l| l + margin), hi.map(|h| h - margin))
    }
}

/// Ground truth of one scene (or of one record file of it): frames in order,
/// the same particles in every frame, and the walls.
#[derive(Clone, Debug, Default)]
pub struct GroundTruth {
    /// Scene name (a record file's name for per-file sequences).
    pub scene_id: String,
    /// Positions per frame (m).
    pub pos: Vec<Vec<[f32; 3]>>,
    /// Velocities per frame (m/s).
    pub vel: Vec<Vec<[f32; 3]>>,
    /// The container's wall particles.
    pub walls: Walls,
}

impl GroundTruth {
    /// Number of frames.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Windows (t, t+s, …, t+k·s) of `k` frames after t inside the sequence for
    /// stride s (training samples: k = 2, or 4 for a bundled net).
    pub fn windows(&self, stride: usize, k: usize) -> usize {
        self.pos.len().saturating_sub(k * stride.max(1))
    }
}

/// `p` rotated about the y axis by the angle of cosine `c` and sine `s`.
pub fn rotate_y(p: &[[f32; 3]], c: f32, s: f32) -> Vec<[f32; 3]> {
    p.iter()
        .map(|p| [c * p[0] - s * p[2], p[1], s * p[0] + c * p[2]])
        .collect()
}
