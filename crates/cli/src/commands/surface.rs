//! `micelle surface`: a rollout's fluid surface as one triangle mesh per frame
//! (splashsurf_lib), OBJ or PLY, with a ParaView `.series`; resumable.

use super::print_json;
use crate::progress::{self, Bar};
use anyhow::{Context, Result, bail};
use micelle_io::Rollout;
use micelle_sim::surface::{MeshFormat, SurfaceParams, surface_frames};
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct Args {
    /// A record file, a folder of record files, a .ply frame or a folder of .ply frames
    input: PathBuf,
    /// Output folder (meshes `<scene>_<frame>.<ext>`, `<scene>.<ext>.series`)
    #[arg(long)]
    out: PathBuf,
    /// Frames to mesh, by frame id: `A..B` (B excluded), `A..` or one id `A`
    #[arg(long)]
    frames: Option<String>,
    /// Mesh file format: obj or ply
    #[arg(long, default_value = "obj")]
    format: String,
    /// Particle radius r (m)
    #[arg(long, default_value_t = SurfaceParams::default().particle_radius)]
    radius: f32,
    /// Smoothing length in multiples of r (the kernel's support is twice it)
    #[arg(long, default_value_t = SurfaceParams::default().smoothing_length)]
    smoothing_length: f32,
    /// Marching-cubes cell edge in multiples of r
    #[arg(long, default_value_t = SurfaceParams::default().cube_size)]
    cube_size: f32,
    /// Iso value of the colour field (fraction of the rest density)
    #[arg(long, default_value_t = SurfaceParams::default().iso)]
    iso: f32,
    /// Write per-vertex normals (area-weighted)
    #[arg(long)]
    normals: bool,
    /// Frames per second of the rollout (the series' times)
    #[arg(long, default_value_t = micelle_core::FRAME_RATE)]
    fps: f64,
    /// Scene name of the mesh files (default: the scene the input names, e.g. sim_0003)
    #[arg(long)]
    scene_id: Option<String>,
    /// Make every mesh again, also in a folder made with other settings
    #[arg(long)]
    overwrite: bool,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// Parses `A..B`, `A..` or `A` into a frame-id predicate's bounds.
fn frame_range(s: &str) -> Result<(i64, i64)> {
    let num = |t: &str| -> Result<i64> {
        t.trim()
            .parse::<i64>()
            .with_context(|| format!("--frames {s:?}: {t:?} is not a frame number"))
    };
    Ok(match s.split_once("..") {
        Some((a, "")) => (num(a)?, i64::MAX),
        Some((a, b)) => (num(a)?, num(b)?),
        None => {
            let a = num(s)?;
            (a, a + 1)
        }
    })
}

pub fn run(a: Args) -> Result<()> {
    let format = MeshFormat::parse(&a.format)
        .with_context(|| format!("unknown mesh format {:?} (expected obj or ply)", a.format))?;
    if !(a.fps.is_finite() && a.fps > 0.0) {
        bail!("--fps must be positive and finite");
    }
    let params = SurfaceParams {
        particle_radius: a.radius,
        smoothing_length: a.smoothing_length,
        cube_size: a.cube_size,
        iso: a.iso,
        normals: a.normals,
    };
    params.check()?;
    let mut rollout = Rollout::load(&a.input)?;
    if let Some(spec) = &a.frames {
        let (lo, hi) = frame_range(spec)?;
        let keep: Vec<usize> = (0..rollout.len())
            .filter(|&k| (lo..hi).contains(&rollout.frame_ids[k]))
            .collect();
        if keep.is_empty() {
            bail!(
                "{}: no frame in --frames {spec} (frames {}..={})",
                a.input.display(),
                rollout.frame_ids.first().copied().unwrap_or(0),
                rollout.frame_ids.last().copied().unwrap_or(0)
            );
        }
        rollout = rollout.select(&keep);
    }
    let scene = a
        .scene_id
        .clone()
        .unwrap_or_else(|| micelle_io::rollout::scene_name(&a.input));
    let bar = Bar(progress::bar(rollout.len() as u64, "surface", a.json));
    let summary = surface_frames(
        &rollout,
        &scene,
        &a.out,
        format,
        &params,
        a.fps,
        a.overwrite,
        &bar,
    )?;
    bar.0.finish_and_clear();
    if a.json {
        print_json(&summary);
        return Ok(());
    }
    let made: Vec<_> = summary.frames.iter().filter(|f| !f.reused).collect();
    let reused = summary.frames.len() - made.len();
    println!(
        "{} mesh{} of {} ({} made, {} kept from an earlier run) in {} ({:.1} s)",
        summary.frames.len(),
        if summary.frames.len() == 1 { "" } else { "es" },
        a.input.display(),
        made.len(),
        reused,
        a.out.display(),
        summary.seconds
    );
    // Every frame's line for a few frames; the totals for a sequence.
    for f in made.iter().filter(|_| made.len() <= 20) {
        println!(
            "  frame {:>5}: {:>6} particles -> {:>7} triangles, {} ({} open / {} non-manifold edges), volume {:.4} m³ ({:.1} % of N (2r)³), {:.0} ms",
            f.frame,
            f.particles,
            f.triangles,
            if f.boundary_edges + f.non_manifold_edges == 0 {
                "closed"
            } else {
                "not closed"
            },
            f.boundary_edges,
            f.non_manifold_edges,
            f.volume_m3,
            100.0 * f.volume_m3 / f.particle_volume_m3,
            1e3 * f.seconds
        );
    }
    if made.len() > 20 {
        let closed = made
            .iter()
            .filter(|f| f.boundary_edges + f.non_manifold_edges == 0)
            .count();
        let ms = 1e3 * made.iter().map(|f| f.seconds).sum::<f64>() / made.len() as f64;
        println!(
            "  {closed} of {} meshes closed; {ms:.0} ms per frame (frames side by side)",
            made.len()
        );
    }
    println!("  series: {}", summary.series.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::frame_range;

    #[test]
    fn frame_ranges_parse() {
        assert_eq!(frame_range("3..7").unwrap(), (3, 7));
        assert_eq!(frame_range("10..").unwrap(), (10, i64::MAX));
        assert_eq!(frame_range("5").unwrap(), (5, 6));
        assert!(frame_range("a..3").is_err());
    }
}
