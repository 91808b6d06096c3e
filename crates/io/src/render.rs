//! Pictures of rollouts: particles as shaded sphere splats coloured by speed, the
//! container's bounding box as a wireframe, seen by a fixed perspective camera that
//! frames the container. A software rasteriser with a depth buffer; frames render
//! in parallel.

use rayon::prelude::*;
use std::path::Path;

/// Options of the renderer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderOptions {
    /// Image width in pixels. Default 480.
    pub width: u32,
    /// Image height in pixels. Default 600.
    pub height: u32,
    /// Radius of a particle splat in metres. Default 0.025 (the particle radius).
    pub particle_radius: f32,
    /// Speed (m/s) mapped to the top of the colour scale; `None` picks the 99th
    /// percentile of the rollout's speeds (at least 1 m/s).
    pub max_speed: Option<f32>,
}

impl Default for RenderOptions {
    fn default() -> Self {
        Self {
            width: 480,
            height: 600,
            particle_radius: crate::PARTICLE_RADIUS,
            max_speed: None,
        }
    }
}

/// An RGB8 image, row-major, top row first.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width · height · 3` bytes.
    pub rgb: Vec<u8>,
}

impl Image {
    /// Writes the image as PNG (atomically).
    pub fn save_png(&self, path: &Path) -> Result<(), crate::IoError> {
        let mut bytes = Vec::new();
        image::codecs::png::PngEncoder::new(&mut bytes)
            .write_image(
                &self.rgb,
                self.width,
                self.height,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| crate::IoError::Encode(e.to_string()).in_file(path))?;
        Ok(crate::record::write_atomic(path, &bytes)?)
    }

    /// The colour of pixel (x, y).
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 3] {
        let i = 3 * (y * self.width + x) as usize;
        [self.rgb[i], self.rgb[i + 1], self.rgb[i + 2]]
    }
}

use image::ImageEncoder;

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: [f32; 3]) -> [f32; 3] {
    let l = dot(a, a).sqrt();
    a.map(|v| v / l)
}

/// A pinhole camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    eye: [f32; 3],
    right: [f32; 3],
    up: [f32; 3],
    forward: [f32; 3],
    /// Focal length in pixels.
    focal: f32,
    cx: f32,
    cy: f32,
}

impl Camera {
    /// A camera in front of the box `lo..hi` (+z side, raised and turned a little
    /// so that the floor and two walls show), at the distance where all eight
    /// corners fit the image with a margin.
    pub fn framing(lo: [f32; 3], hi: [f32; 3], width: u32, height: u32) -> Camera {
        let centre = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
        let view_dir = normalize([0.45, 0.55, 1.0]);
        let fov_y = 40f32.to_radians();
        let focal = 0.5 * height as f32 / (0.5 * fov_y).tan();
        let make = |dist: f32| {
            let eye = [0, 1, 2].map(|a| centre[a] + view_dir[a] * dist);
            let forward = normalize(sub(centre, eye));
            let right = normalize(cross(forward, [0.0, 1.0, 0.0]));
            let up = cross(right, forward);
            Camera {
                eye,
                right,
                up,
                forward,
                focal,
                cx: 0.5 * width as f32,
                cy: 0.5 * height as f32,
            }
        };
        let size = dot(sub(hi, lo), sub(hi, lo)).sqrt().max(1e-3);
        let fits = |cam: &Camera| {
            (0..8).all(|k| {
                let c = [0, 1, 2].map(|a| if k >> a & 1 == 1 { hi[a] } else { lo[a] });
                match cam.project(c) {
                    Some((x, y, _)) => {
                        let m = 0.04 * height as f32;
                        x >= m && x <= width as f32 - m && y >= m && y <= height as f32 - m
                    }
                    None => false,
                }
            })
        };
        // Bisection on the distance: near fails, far fits.
        let (mut near, mut far) = (0.5 * size, 20.0 * size);
        for _ in 0..40 {
            let mid = 0.5 * (near + far);
            if fits(&make(mid)) {
                far = mid;
            } else {
                near = mid;
            }
        }
        make(far)
    }

    /// Screen position (x, y) in pixels and depth along the view axis; `None` behind
    /// the camera.
    pub fn project(&self, p: [f32; 3]) -> Option<(f32, f32, f32)> {
        let d = sub(p, self.eye);
        let z = dot(d, self.forward);
        if z <= 1e-4 {
            return None;
        }
        let x = self.cx + self.focal * dot(d, self.right) / z;
        let y = self.cy - self.focal * dot(d, self.up) / z;
        Some((x, y, z))
    }
}

/// The light's direction, from the upper left on the viewer's side (camera space).
fn light() -> [f32; 3] {
    normalize([-0.4, 0.6, 0.7])
}

/// `base` lit from `l` at a surface of unit normal `n` (camera space): ambient,
/// diffuse and a specular highlight.
fn shade(base: [f32; 3], n: [f32; 3], l: [f32; 3]) -> [f32; 3] {
    let diffuse = dot(n, l).max(0.0);
    let half = normalize([l[0], l[1], l[2] + 1.0]);
    let spec = dot(n, half).max(0.0).powi(24);
    base.map(|c| c * (0.35 + 0.65 * diffuse) + 0.35 * spec)
}

/// Water-like colour scale: deep blue at rest, cyan, then white for the fastest.
pub fn speed_colour(t: f32) -> [f32; 3] {
    const STOPS: [(f32, [f32; 3]); 4] = [
        (0.0, [0.05, 0.20, 0.65]),
        (0.35, [0.10, 0.55, 0.90]),
        (0.7, [0.35, 0.90, 0.95]),
        (1.0, [1.0, 1.0, 1.0]),
    ];
    let t = t.clamp(0.0, 1.0);
    for w in STOPS.windows(2) {
        let (t0, c0) = w[0];
        let (t1, c1) = w[1];
        if t <= t1 {
            let s = (t - t0) / (t1 - t0);
            return [0, 1, 2].map(|a| c0[a] + s * (c1[a] - c0[a]));
        }
    }
    STOPS[3].1
}

/// Renders frames of one rollout with one camera and one colour scale.
#[derive(Clone, Debug)]
pub struct Renderer {
    opts: RenderOptions,
    camera: Camera,
    lo: [f32; 3],
    hi: [f32; 3],
    max_speed: f32,
}

impl Renderer {
    /// A renderer framing the box `lo..hi`, colouring `max_speed` as white.
    pub fn new(lo: [f32; 3], hi: [f32; 3], max_speed: f32, opts: RenderOptions) -> Renderer {
        Renderer {
            camera: Camera::framing(lo, hi, opts.width, opts.height),
            opts,
            lo,
            hi,
            max_speed: max_speed.max(1e-6),
        }
    }

    /// The speed drawn white.
    pub fn max_speed(&self) -> f32 {
        self.max_speed
    }

    /// The background, the floor and the container's far edges, with an empty
    /// depth buffer: what every picture is drawn on.
    fn canvas(&self) -> (Vec<f32>, Vec<f32>) {
        let (w, h) = (self.opts.width as usize, self.opts.height as usize);
        let mut rgb = vec![0f32; w * h * 3];
        for y in 0..h {
            // Background: dark blue-grey gradient.
            let t = y as f32 / h as f32;
            let c = [0.10 + 0.06 * t, 0.11 + 0.07 * t, 0.14 + 0.08 * t];
            for x in 0..w {
                rgb[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&c);
            }
        }
        let mut depth = vec![f32::INFINITY; w * h];
        self.draw_box(&mut rgb, &mut depth, true);
        (rgb, depth)
    }

    /// The container's near edges over what was drawn, then the picture as
    /// RGB8 with `label` in the top-left corner (and the speed scale if
    /// `colour_bar`).
    fn finish(
        &self,
        mut rgb: Vec<f32>,
        mut depth: Vec<f32>,
        label: &str,
        colour_bar: bool,
    ) -> Image {
        self.draw_box(&mut rgb, &mut depth, false);
        let mut out: Vec<u8> = rgb
            .iter()
            .map(|&c| (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8)
            .collect();
        if colour_bar {
            self.draw_colour_bar(&mut out);
        }
        font::draw_text(
            &mut out,
            self.opts.width as usize,
            8,
            8,
            label,
            [235, 235, 235],
        );
        Image {
            width: self.opts.width,
            height: self.opts.height,
            rgb: out,
        }
    }

    /// Renders one frame; `label` is written in the top-left corner.
    pub fn render(&self, pos: &[[f32; 3]], vel: &[[f32; 3]], label: &str) -> Image {
        let (w, h) = (self.opts.width as usize, self.opts.height as usize);
        let (mut rgb, mut depth) = self.canvas();
        let l = light();
        let r = self.opts.particle_radius;
        for (p, v) in pos.iter().zip(vel) {
            if !p.iter().all(|c| c.is_finite()) {
                continue;
            }
            let Some((sx, sy, z)) = self.camera.project(*p) else {
                continue;
            };
            let rad = (self.camera.focal * r / z).max(0.7);
            let speed = dot(*v, *v).sqrt();
            let base = speed_colour(if speed.is_finite() {
                speed / self.max_speed
            } else {
                1.0
            });
            let x0 = (sx - rad).floor().max(0.0) as usize;
            let x1 = ((sx + rad).ceil() as isize).min(w as isize - 1);
            let y0 = (sy - rad).floor().max(0.0) as usize;
            let y1 = ((sy + rad).ceil() as isize).min(h as isize - 1);
            if x1 < 0 || y1 < 0 {
                continue;
            }
            for py in y0..=y1 as usize {
                for px in x0..=x1 as usize {
                    let dx = (px as f32 + 0.5 - sx) / rad;
                    let dy = (py as f32 + 0.5 - sy) / rad;
                    let d2 = dx * dx + dy * dy;
                    if d2 > 1.0 {
                        continue;
                    }
                    let nz = (1.0 - d2).sqrt();
                    let zd = z - r * nz;
                    let i = py * w + px;
                    if zd >= depth[i] {
                        continue;
                    }
                    depth[i] = zd;
                    // Sphere normal in camera space (x right, y up, z toward viewer).
                    let shaded = shade(base, [dx, -dy, nz], l);
                    rgb[3 * i..3 * i + 3].copy_from_slice(&shaded);
                }
            }
        }
        self.finish(rgb, depth, label, true)
    }

    /// Renders a fluid surface mesh, water-blue, shaded by its vertex normals
    /// (area-weighted ones when the mesh has none), with a depth buffer.
    pub fn render_surface(&self, mesh: &crate::export::surface::SurfaceMesh, label: &str) -> Image {
        let (w, h) = (self.opts.width as usize, self.opts.height as usize);
        let (mut rgb, mut depth) = self.canvas();
        let computed;
        let normals = if mesh.normals.len() == mesh.vertices.len() {
            &mesh.normals
        } else {
            computed = mesh.area_weighted_normals();
            &computed
        };
        // Normals into camera space (x right, y up, z toward the viewer).
        let cam = |n: [f32; 3]| {
            let c = &self.camera;
            [dot(n, c.right), dot(n, c.up), -dot(n, c.forward)]
        };
        let screen: Vec<Option<(f32, f32, f32)>> = mesh
            .vertices
            .iter()
            .map(|&v| self.camera.project(v))
            .collect();
        let base = speed_colour(0.3);
        let l = light();
        for t in &mesh.triangles {
            let [a, b, c] = t.map(|i| i as usize);
            let (Some(pa), Some(pb), Some(pc)) = (screen[a], screen[b], screen[c]) else {
                continue;
            };
            let area = (pb.0 - pa.0) * (pc.1 - pa.1) - (pb.1 - pa.1) * (pc.0 - pa.0);
            if area.abs() < 1e-12 {
                continue;
            }
            let x0 = pa.0.min(pb.0).min(pc.0).floor().max(0.0) as usize;
            let x1 = (pa.0.max(pb.0).max(pc.0).ceil() as isize).min(w as isize - 1);
            let y0 = pa.1.min(pb.1).min(pc.1).floor().max(0.0) as usize;
            let y1 = (pa.1.max(pb.1).max(pc.1).ceil() as isize).min(h as isize - 1);
            if x1 < 0 || y1 < 0 {
                continue;
            }
            let (na, nb, nc) = (cam(normals[a]), cam(normals[b]), cam(normals[c]));
            for py in y0..=y1 as usize {
                for px in x0..=x1 as usize {
                    let (x, y) = (px as f32 + 0.5, py as f32 + 0.5);
                    // Barycentric weights of the pixel centre.
                    let wa = ((pb.0 - x) * (pc.1 - y) - (pb.1 - y) * (pc.0 - x)) / area;
                    let wb = ((pc.0 - x) * (pa.1 - y) - (pc.1 - y) * (pa.0 - x)) / area;
                    let wc = 1.0 - wa - wb;
                    if wa < 0.0 || wb < 0.0 || wc < 0.0 {
                        continue;
                    }
                    let z = wa * pa.2 + wb * pb.2 + wc * pc.2;
                    let i = py * w + px;
                    if z >= depth[i] {
                        continue;
                    }
                    depth[i] = z;
                    let n = normalize([0, 1, 2].map(|k| wa * na[k] + wb * nb[k] + wc * nc[k]));
                    // Seen from behind (a back face or a normal turned away): flip.
                    let n = if n[2] < 0.0 { n.map(|v| -v) } else { n };
                    rgb[3 * i..3 * i + 3].copy_from_slice(&shade(base, n, l));
                }
            }
        }
        self.finish(rgb, depth, label, false)
    }

    /// Draws `points` over an image as discs of `radius_px` pixels in `colour` with a
    /// dark rim, always on top (for marking e.g. micelle gravity centres).
    pub fn draw_markers(
        &self,
        img: &mut Image,
        points: &[[f32; 3]],
        colour: [u8; 3],
        radius_px: f32,
    ) {
        let (w, h) = (img.width as isize, img.height as isize);
        for p in points {
            let Some((sx, sy, _)) = self.camera.project(*p) else {
                continue;
            };
            let r = radius_px.max(0.5);
            let (x0, x1) = (
                (sx - r - 1.0).floor() as isize,
                (sx + r + 1.0).ceil() as isize,
            );
            let (y0, y1) = (
                (sy - r - 1.0).floor() as isize,
                (sy + r + 1.0).ceil() as isize,
            );
            for py in y0.max(0)..=y1.min(h - 1) {
                for px in x0.max(0)..=x1.min(w - 1) {
                    let d =
                        ((px as f32 + 0.5 - sx).powi(2) + (py as f32 + 0.5 - sy).powi(2)).sqrt();
                    let c = if d <= r {
                        colour
                    } else if d <= r + 1.0 {
                        [20, 20, 20]
                    } else {
                        continue;
                    };
                    let i = 3 * (py as usize * w as usize + px as usize);
                    img.rgb[i..i + 3].copy_from_slice(&c);
                }
            }
        }
    }

    /// The container: its floor shaded and its 12 edges as depth-cued lines. The
    /// first pass (`behind`) draws before the particles; the second redraws the
    /// edge pixels that lie in front of a particle.
    fn draw_box(&self, rgb: &mut [f32], depth: &mut [f32], behind: bool) {
        let (w, h) = (self.opts.width as usize, self.opts.height as usize);
        let corner = |k: usize| {
            [0, 1, 2].map(|a| {
                if k >> a & 1 == 1 {
                    self.hi[a]
                } else {
                    self.lo[a]
                }
            })
        };
        let depths: Vec<f32> = (0..8)
            .filter_map(|k| self.camera.project(corner(k)).map(|p| p.2))
            .collect();
        let zmin = depths.iter().copied().fold(f32::INFINITY, f32::min);
        let zmax = depths
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max)
            .max(zmin + 1e-3);
        if behind {
            self.fill_floor(rgb, [corner(0), corner(1), corner(5), corner(4)]);
        }
        for a in 0..8usize {
            for bit in 0..3 {
                let b = a | (1 << bit);
                if b == a {
                    continue;
                }
                let (pa, pb) = (corner(a), corner(b));
                let (Some(sa), Some(sb)) = (self.camera.project(pa), self.camera.project(pb))
                else {
                    continue;
                };
                let steps = ((sa.0 - sb.0).abs().max((sa.1 - sb.1).abs()) * 2.0)
                    .ceil()
                    .max(1.0) as usize;
                for s in 0..=steps {
                    let t = s as f32 / steps as f32;
                    let p = [0, 1, 2].map(|k| pa[k] + t * (pb[k] - pa[k]));
                    let Some((x, y, z)) = self.camera.project(p) else {
                        continue;
                    };
                    let (xi, yi) = (x as isize, y as isize);
                    if xi < 0 || yi < 0 || xi >= w as isize || yi >= h as isize {
                        continue;
                    }
                    let i = yi as usize * w + xi as usize;
                    if !(behind || depth[i].is_finite() && z < depth[i]) {
                        continue;
                    }
                    let fog = (z - zmin) / (zmax - zmin);
                    let c = 0.92 - 0.55 * fog;
                    rgb[3 * i..3 * i + 3].copy_from_slice(&[c, c + 0.01, c + 0.03]);
                }
            }
        }
    }

    /// Shades the floor quad (convex once projected) a little lighter than the
    /// background, so that the fluid reads as resting on something.
    fn fill_floor(&self, rgb: &mut [f32], quad: [[f32; 3]; 4]) {
        let (w, h) = (self.opts.width as usize, self.opts.height as usize);
        let Some(q) = quad
            .iter()
            .map(|p| self.camera.project(*p).map(|s| (s.0, s.1)))
            .collect::<Option<Vec<_>>>()
        else {
            return;
        };
        let edge = |a: (f32, f32), b: (f32, f32), x: f32, y: f32| {
            (b.0 - a.0) * (y - a.1) - (b.1 - a.1) * (x - a.0)
        };
        let (ymin, ymax) = q
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.1), hi.max(p.1))
            });
        for y in (ymin.max(0.0) as usize)..=(ymax.min(h as f32 - 1.0) as usize) {
            for x in 0..w {
                let (px, py) = (x as f32 + 0.5, y as f32 + 0.5);
                let s: Vec<f32> = (0..4).map(|k| edge(q[k], q[(k + 1) % 4], px, py)).collect();
                if s.iter().all(|&v| v >= 0.0) || s.iter().all(|&v| v <= 0.0) {
                    let i = 3 * (y * w + x);
                    for a in 0..3 {
                        rgb[i + a] += 0.05;
                    }
                }
            }
        }
    }

    /// A vertical colour bar at the right edge with its end values.
    fn draw_colour_bar(&self, rgb: &mut [u8]) {
        let (w, h) = (self.opts.width as usize, self.opts.height as usize);
        if w < 120 || h < 120 {
            return;
        }
        let (x0, x1) = (w - 22, w - 12);
        let (y0, y1) = (h / 4, 3 * h / 4);
        for y in y0..y1 {
            let t = 1.0 - (y - y0) as f32 / (y1 - y0) as f32;
            let c = speed_colour(t).map(|v| (v * 255.0) as u8);
            for x in x0..x1 {
                rgb[3 * (y * w + x)..3 * (y * w + x) + 3].copy_from_slice(&c);
            }
        }
        let top = format!("{:.1}", self.max_speed);
        font::draw_text(
            rgb,
            w,
            x1.saturating_sub(6 * top.len()),
            y0 - 12,
            &top,
            [220, 220, 220],
        );
        font::draw_text(rgb, w, x0, y1 + 4, "0", [220, 220, 220]);
        font::draw_text(
            rgb,
            w,
            x1.saturating_sub(18),
            y1 + 16,
            "m/s",
            [220, 220, 220],
        );
    }
}

/// The speed at the given percentile (0..=1) over all frames, for the colour scale.
pub fn speed_percentile(frames: &[&[[f32; 3]]], q: f32) -> f32 {
    let mut s: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.iter().map(|v| dot(*v, *v).sqrt()))
        .filter(|v| v.is_finite())
        .collect();
    if s.is_empty() {
        return 0.0;
    }
    let k = ((s.len() - 1) as f32 * q.clamp(0.0, 1.0)) as usize;
    let (_, v, _) = s.select_nth_unstable_by(k, f32::total_cmp);
    *v
}

/// Writes `frames` as an animated GIF (looping, `delay_cs` hundredths of a second
/// per frame), atomically. Colour quantisation runs in parallel.
pub fn write_gif(path: &Path, frames: &[Image], delay_cs: u16) -> Result<(), crate::IoError> {
    let encode = |e: String| crate::IoError::Encode(e).in_file(path);
    let Some(first) = frames.first() else {
        return Err(encode("no frames to write".into()));
    };
    let (w, h) = (first.width as u16, first.height as u16);
    let quantised: Vec<gif::Frame<'static>> = frames
        .par_iter()
        .map(|f| {
            let mut frame = gif::Frame::from_rgb_speed(w, h, &f.rgb, 10);
            frame.delay = delay_cs;
            frame
        })
        .collect();
    let mut bytes = Vec::new();
    {
        let mut enc =
            gif::Encoder::new(&mut bytes, w, h, &[]).map_err(|e| encode(e.to_string()))?;
        enc.set_repeat(gif::Repeat::Infinite)
            .map_err(|e| encode(e.to_string()))?;
        for f in &quantised {
            enc.write_frame(f).map_err(|e| encode(e.to_string()))?;
        }
    }
    Ok(crate::record::write_atomic(path, &bytes)?)
}

pub(crate) mod font {
    //! A 5×7 pixel font for labels: digits, a few letters and signs.

    const GLYPHS: &[(char, [u8; 7])] = &[
        ('0', [0x0e, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0e]),
        ('1', [0x04, 0x0c, 0x04, 0x04, 0x04, 0x04, 0x0e]),
        ('2', [0x0e, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1f]),
        ('3', [0x1f, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0e]),
        ('4', [0x02, 0x06, 0x0a, 0x12, 0x1f, 0x02, 0x02]),
        ('5', [0x1f, 0x10, 0x1e, 0x01, 0x01, 0x11, 0x0e]),
        ('6', [0x06, 0x08, 0x10, 0x1e, 0x11, 0x11, 0x0e]),
        ('7', [0x1f, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08]),
        ('8', [0x0e, 0x11, 0x11, 0x0e, 0x11, 0x11, 0x0e]),
        ('9', [0x0e, 0x11, 0x11, 0x0f, 0x01, 0x02, 0x0c]),
        ('.', [0, 0, 0, 0, 0, 0x0c, 0x0c]),
        (':', [0, 0x0c, 0x0c, 0, 0x0c, 0x0c, 0]),
        ('=', [0, 0, 0x1f, 0, 0x1f, 0, 0]),
        ('-', [0, 0, 0, 0x1f, 0, 0, 0]),
        ('/', [0x01, 0x01, 0x02, 0x04, 0x08, 0x10, 0x10]),
        ('_', [0, 0, 0, 0, 0, 0, 0x1f]),
        ('(', [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02]),
        (')', [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08]),
        (',', [0, 0, 0, 0, 0x0c, 0x04, 0x08]),
        ('+', [0, 0x04, 0x04, 0x1f, 0x04, 0x04, 0]),
        ('%', [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03]),
        ('a', [0, 0, 0x0e, 0x01, 0x0f, 0x11, 0x0f]),
        ('b', [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x1e]),
        ('g', [0, 0x0f, 0x11, 0x11, 0x0f, 0x01, 0x0e]),
        ('k', [0x10, 0x10, 0x12, 0x14, 0x18, 0x14, 0x12]),
        ('q', [0, 0, 0x0d, 0x13, 0x0f, 0x01, 0x01]),
        ('w', [0, 0, 0x11, 0x11, 0x15, 0x15, 0x0a]),
        ('y', [0, 0, 0x11, 0x11, 0x0f, 0x01, 0x0e]),
        ('z', [0, 0, 0x1f, 0x02, 0x04, 0x08, 0x1f]),
        ('j', [0x02, 0, 0x06, 0x02, 0x02, 0x12, 0x0c]),
        ('c', [0, 0, 0x0e, 0x10, 0x10, 0x11, 0x0e]),
        ('d', [0x01, 0x01, 0x0d, 0x13, 0x11, 0x11, 0x0f]),
        ('e', [0, 0, 0x0e, 0x11, 0x1f, 0x10, 0x0e]),
        ('f', [0x06, 0x09, 0x08, 0x1c, 0x08, 0x08, 0x08]),
        ('h', [0x10, 0x10, 0x16, 0x19, 0x11, 0x11, 0x11]),
        ('i', [0x04, 0, 0x0c, 0x04, 0x04, 0x04, 0x0e]),
        ('l', [0x0c, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0e]),
        ('m', [0, 0, 0x1a, 0x15, 0x15, 0x11, 0x11]),
        ('n', [0, 0, 0x16, 0x19, 0x11, 0x11, 0x11]),
        ('o', [0, 0, 0x0e, 0x11, 0x11, 0x11, 0x0e]),
        ('p', [0, 0, 0x1e, 0x11, 0x1e, 0x10, 0x10]),
        ('r', [0, 0, 0x16, 0x19, 0x10, 0x10, 0x10]),
        ('s', [0, 0, 0x0e, 0x10, 0x0e, 0x01, 0x1e]),
        ('t', [0x08, 0x08, 0x1c, 0x08, 0x08, 0x09, 0x06]),
        ('u', [0, 0, 0x11, 0x11, 0x11, 0x13, 0x0d]),
        ('v', [0, 0, 0x11, 0x11, 0x11, 0x0a, 0x04]),
        ('x', [0, 0, 0x11, 0x0a, 0x04, 0x0a, 0x11]),
    ];

    /// Draws `text` with its top-left corner at (x, y); unknown characters are
    /// left blank, pixels outside the image are skipped.
    pub fn draw_text(
        rgb: &mut [u8],
        width: usize,
        x: usize,
        y: usize,
        text: &str,
        colour: [u8; 3],
    ) {
        let height = rgb.len() / (3 * width);
        for (k, ch) in text.chars().enumerate() {
            let Some((_, rows)) = GLYPHS.iter().find(|(c, _)| *c == ch.to_ascii_lowercase()) else {
                continue;
            };
            for (ry, bits) in rows.iter().enumerate() {
                for rx in 0..5 {
                    if bits >> (4 - rx) & 1 == 1 {
                        let (px, py) = (x + 6 * k + rx, y + ry);
                        if px < width && py < height {
                            rgb[3 * (py * width + px)..3 * (py * width + px) + 3]
                                .copy_from_slice(&colour);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_frames_every_corner() {
        let (lo, hi) = ([-1.0, 0.0, -1.0], [1.0, 4.0, 1.0]);
        let cam = Camera::framing(lo, hi, 480, 600);
        for k in 0..8 {
            let c = [0, 1, 2].map(|a| if k >> a & 1 == 1 { hi[a] } else { lo[a] });
            let (x, y, _) = cam.project(c).unwrap();
            assert!((0.0..480.0).contains(&x) && (0.0..600.0).contains(&y));
        }
        // The box centre projects near the image centre.
        let (x, y, _) = cam.project([0.0, 2.0, 0.0]).unwrap();
        assert!((x - 240.0).abs() < 1.0 && (y - 300.0).abs() < 1.0);
    }

    #[test]
    fn particles_are_coloured_by_speed_and_occlude_the_far_wall() {
        let r = Renderer::new(
            [-1.0, 0.0, -1.0],
            [1.0, 4.0, 1.0],
            2.0,
            RenderOptions::default(),
        );
        let empty = r.render(&[], &[], "");
        // A slow particle and a fast one at the box centre (same screen spot) — the
        // nearer one (larger z, toward the camera) wins the depth test.
        let slow = r.render(&[[0.0, 2.0, 0.0]], &[[0.0; 3]], "");
        let fast = r.render(
            &[[0.0, 2.0, 0.0], [0.0, 2.0, 0.3]],
            &[[0.0; 3], [0.0, 5.0, 0.0]],
            "",
        );
        let (x, y, _) = r.camera.project([0.0, 2.0, 0.0]).unwrap();
        let (x, y) = (x as u32, y as u32);
        assert_ne!(empty.pixel(x, y), slow.pixel(x, y));
        let s = slow.pixel(x, y);
        assert!(s[2] > s[0], "slow particles are blue: {s:?}");
        let (fx, fy, _) = r.camera.project([0.0, 2.0, 0.3]).unwrap();
        let f = fast.pixel(fx as u32, fy as u32);
        assert!(f[0] > 150 && f[1] > 150, "fast particles are white: {f:?}");
    }

    #[test]
    fn percentile_and_colour_scale() {
        let v: Vec<[f32; 3]> = (0..101).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert_eq!(speed_percentile(&[&v], 0.99), 99.0);
        assert_eq!(speed_colour(2.0), [1.0, 1.0, 1.0]);
        assert!(speed_colour(0.0)[2] > 0.5);
    }
}
