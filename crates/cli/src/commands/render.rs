//! `micelle render`: a rollout to PNG frames, one PNG, or an animated GIF.

use super::{create_dir, print_json};
use crate::progress;
use anyhow::{Context, Result, bail};
use micelle_io::Rollout;
use micelle_io::render::{self, Image, RenderOptions, Renderer};
use micelle_sim::surface::{SurfaceParams, reconstruct};
use rayon::prelude::*;
use serde_json::json;
use std::path::{Path, PathBuf};

#[derive(clap::Args)]
pub struct Args {
    /// A record file, a folder of record files, a .ply frame or a folder of .ply frames
    input: PathBuf,
    /// FILE.gif (animation), FILE.png (first frame), or a folder for PNG frames
    #[arg(long)]
    out: PathBuf,
    /// Largest --width/--height accepted (pixels; 8192² RGB is 200 MB per frame,
    /// and every frame is held in memory)
    #[arg(long, default_value_t = 8192)]
    max_side: u32,
    /// Also write every rendered frame as PNG into this folder
    #[arg(long)]
    png_dir: Option<PathBuf>,
    /// Replace the results of another run in a PNG folder (refused without)
    #[arg(long)]
    overwrite: bool,
    /// Render every K-th frame
    #[arg(long, default_value_t = 1)]
    every: usize,
    /// Image width (pixels)
    #[arg(long, default_value_t = 480)]
    width: u32,
    /// Image height (pixels)
    #[arg(long, default_value_t = 600)]
    height: u32,
    /// Speed drawn white (m/s); default: the rollout's 99th percentile
    #[arg(long)]
    max_speed: Option<f32>,
    /// Draw the micelles' gravity centres over the fluid (velocity-entropy gridding of
    /// each frame's positions and velocities; paper Figure 4)
    #[arg(long, conflicts_with = "surface")]
    micelles: bool,
    /// Draw the fluid's surface (each frame meshed as `micelle surface` does, with
    /// its defaults) instead of particle splats
    #[arg(long)]
    surface: bool,
    /// Frames per second of the rollout (sets the GIF's timing and the time label)
    #[arg(long, default_value_t = 50.0)]
    fps: f32,
    /// Print one JSON object instead of the summary
    #[arg(long)]
    json: bool,
}

/// What a picture of a frame shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Picture {
    /// The particles as splats coloured by speed.
    Splats,
    /// The splats with the micelles' gravity centres on top (paper Figure 4).
    Micelles,
    /// The fluid's surface mesh, made with these parameters.
    Surface(SurfaceParams),
}

/// Renders the selected frames of `rollout` (in parallel, with a progress bar).
pub fn render_frames(
    rollout: &Rollout,
    frames: &[usize],
    opts: RenderOptions,
    fps: f32,
    quiet: bool,
    picture: Picture,
) -> Result<(Renderer, Vec<Image>)> {
    let (lo, hi) = rollout.bounds();
    let vel: Vec<&[[f32; 3]]> = frames.iter().map(|&i| rollout.vel[i].as_slice()).collect();
    let max_speed = opts
        .max_speed
        .unwrap_or_else(|| render::speed_percentile(&vel, 0.99).max(1.0));
    let renderer = Renderer::new(lo, hi, max_speed, opts);
    let bar = progress::bar(frames.len() as u64, "render", quiet);
    // The exact gridding from the container's cube, where the rollout has walls.
    let walls = rollout.boundary.as_ref().map_or(&[][..], |w| &w.pos[..]);
    let root = micelle_core::gridding::Root::new(Default::default(), walls);
    let images = frames
        .par_iter()
        .map(|&i| {
            let id = rollout.frame_ids[i];
            let (pos, vel) = (&rollout.pos[i], &rollout.vel[i]);
            let label = format!("frame {id}  t {:.2} s  n {}", id as f32 / fps, pos.len());
            let img = match picture {
                Picture::Splats => renderer.render(pos, vel, &label),
                Picture::Micelles => {
                    let m = micelle_core::gridding::grid_by_velocity_entropy(
                        pos,
                        vel,
                        &Default::default(),
                        root,
                    );
                    let label = format!("{label}  micelles {} ({:.1} per)", m.len(), m.mean_size());
                    let mut img = renderer.render(pos, vel, &label);
                    renderer.draw_markers(&mut img, &m.gravity_center, [255, 70, 40], 1.3);
                    img
                }
                Picture::Surface(p) => {
                    let mesh = reconstruct(pos, &p, false)
                        .with_context(|| format!("{}: frame {id}", rollout.source.display()))?;
                    let label = format!("{label}  surface {} triangles", mesh.triangles.len());
                    renderer.render_surface(&mesh, &label)
                }
            };
            bar.inc(1);
            Ok(img)
        })
        .collect::<Result<Vec<Image>>>()?;
    bar.finish_and_clear();
    Ok((renderer, images))
}

/// Writes images as `dir/frame_NNNNNN.png`, named by frame index.
pub fn save_pngs(dir: &Path, ids: &[i64], images: &[Image]) -> Result<Vec<PathBuf>> {
    create_dir(dir)?;
    ids.par_iter()
        .zip(images)
        .map(|(id, img)| {
            let p = dir.join(format!("frame_{:06}.png", id.max(&0)));
            img.save_png(&p)?;
            Ok(p)
        })
        .collect()
}

/// [`save_pngs`] into a folder of their own, written whole
/// (`micelle_sim::output`).
fn save_png_dir(
    dir: &Path,
    overwrite: bool,
    input: &Path,
    ids: &[i64],
    images: &[Image],
) -> Result<()> {
    let out = micelle_sim::output::OutputDir::new(dir, overwrite, &[input])?;
    save_pngs(out.path(), ids, images)?;
    out.finish()?;
    Ok(())
}

pub fn run(a: Args) -> Result<()> {
    if a.every == 0 || a.width < 16 || a.height < 16 || !(a.fps > 0.0 && a.fps.is_finite()) {
        bail!("--every must be at least 1, --width/--height at least 16, --fps positive");
    }
    if a.width > a.max_side || a.height > a.max_side {
        bail!(
            "--width/--height at most {} pixels ({} × {} asked; --max-side raises it): every frame is held in memory",
            a.max_side,
            a.width,
            a.height
        );
    }
    let rollout = Rollout::load(&a.input)?;
    let ext = a
        .out
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let frames: Vec<usize> = match ext.as_deref() {
        Some("png") => vec![0],
        _ => (0..rollout.len()).step_by(a.every).collect(),
    };
    let opts = RenderOptions {
        width: a.width,
        height: a.height,
        max_speed: a.max_speed,
        ..RenderOptions::default()
    };
    let picture = if a.surface {
        Picture::Surface(SurfaceParams::default())
    } else if a.micelles {
        Picture::Micelles
    } else {
        Picture::Splats
    };
    let (renderer, images) = render_frames(&rollout, &frames, opts, a.fps, a.json, picture)?;
    let ids: Vec<i64> = frames.iter().map(|&i| rollout.frame_ids[i]).collect();
    if matches!(ext.as_deref(), Some("gif" | "png"))
        && let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty())
    {
        create_dir(dir)?;
    }
    match ext.as_deref() {
        Some("gif") => {
            let delay = ((100.0 * a.every as f32 / a.fps).round() as u16).max(2);
            render::write_gif(&a.out, &images, delay)?
        }
        Some("png") => images[0].save_png(&a.out)?,
        _ => save_png_dir(&a.out, a.overwrite, &a.input, &ids, &images)?,
    }
    if let Some(dir) = &a.png_dir {
        save_png_dir(dir, a.overwrite, &a.input, &ids, &images)?;
    }
    if a.json {
        print_json(
            &json!({ "frames": images.len(), "out": a.out, "max_speed_mps": renderer.max_speed() }),
        );
    } else {
        println!(
            "rendered {} of {} frames of {} -> {} (white = {:.2} m/s)",
            images.len(),
            rollout.len(),
            a.input.display(),
            a.out.display(),
            renderer.max_speed()
        );
    }
    Ok(())
}
