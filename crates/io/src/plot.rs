//! Line plots as PNG (loss curves, per-frame errors): axes with ticks, labelled
//! with the built-in 5×7 font, so no system font is needed.

use crate::render::{Image, font};

/// One curve of a plot.
#[derive(Clone, Debug)]
pub struct Series {
    /// Legend label.
    pub label: String,
    /// (x, y) points; non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
    /// RGB colour.
    pub colour: [u8; 3],
}

/// Colours for successive series.
pub const PALETTE: [[u8; 3]; 6] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
];

/// A plot with a title and axis labels.
#[derive(Clone, Debug, Default)]
pub struct Plot {
    /// Title (top).
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label.
    pub y_label: String,
    /// Curves.
    pub series: Vec<Series>,
    /// Logarithmic y axis (for losses).
    pub log_y: bool,
}

/// "Nice" tick step for a range split into about `n` intervals.
fn tick_step(range: f64, n: f64) -> f64 {
    let raw = range / n;
    let mag = 10f64.powf(raw.log10().floor());
    let f = raw / mag;
    mag * if f < 1.5 {
        1.0
    } else if f < 3.5 {
        2.0
    } else if f < 7.5 {
        5.0
    } else {
        10.0
    }
}

fn fmt_tick(v: f64, step: f64) -> String {
    if v.abs() >= 1e5 || (v != 0.0 && v.abs() < 1e-3) {
        return format!("{v:.0e}");
    }
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

impl Plot {
    /// Renders the plot into a `width × height` image.
    pub fn render(&self, width: u32, height: u32) -> Image {
        let (w, h) = (width as usize, height as usize);
        let mut rgb = vec![255u8; w * h * 3];
        let (left, right, top, bottom) = (70usize, 20usize, 30usize, 45usize);
        let (pw, ph) = (
            w.saturating_sub(left + right).max(1),
            h.saturating_sub(top + bottom).max(1),
        );
        let ty = |y: f64| if self.log_y { y.max(1e-300).log10() } else { y };
        let pts: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0))
            .map(|(x, y)| (x, ty(y)))
            .collect();
        let (mut x0, mut x1, mut y0, mut y1) = pts.iter().fold(
            (
                f64::INFINITY,
                f64::NEG_INFINITY,
                f64::INFINITY,
                f64::NEG_INFINITY,
            ),
            |a, p| (a.0.min(p.0), a.1.max(p.0), a.2.min(p.1), a.3.max(p.1)),
        );
        if pts.is_empty() {
            (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
        }
        if x1 - x0 < 1e-12 {
            x1 = x0 + 1.0;
        }
        if !self.log_y && y0 > 0.0 && y0 < 0.5 * y1 {
            y0 = 0.0;
        }
        if y1 - y0 < 1e-12 {
            y1 = y0 + 1.0;
        }
        let pad = 0.05 * (y1 - y0);
        let (y0, y1) = (y0 - if y0 == 0.0 { 0.0 } else { pad }, y1 + pad);
        let sx = |x: f64| left as f64 + (x - x0) / (x1 - x0) * pw as f64;
        let sy = |y: f64| (top + ph) as f64 - (y - y0) / (y1 - y0) * ph as f64;
        let put = |x: isize, y: isize, c: [u8; 3], rgb: &mut Vec<u8>| {
            if x >= 0 && y >= 0 && (x as usize) < w && (y as usize) < h {
                let i = 3 * (y as usize * w + x as usize);
                rgb[i..i + 3].copy_from_slice(&c);
            }
        };
        // Grid and ticks.
        let grey = [225, 225, 225];
        let xs = tick_step(x1 - x0, 6.0);
        let mut t = (x0 / xs).ceil() * xs;
        while t <= x1 + 1e-9 * xs {
            let px = sx(t) as isize;
            for y in top..top + ph {
                put(px, y as isize, grey, &mut rgb);
            }
            let label = fmt_tick(t, xs);
            font::draw_text(
                &mut rgb,
                w,
                (px as usize).saturating_sub(3 * label.len()),
                top + ph + 6,
                &label,
                [60, 60, 60],
            );
            t += xs;
        }
        let ys = if self.log_y {
            1.0f64.max(tick_step(y1 - y0, 5.0).round())
        } else {
            tick_step(y1 - y0, 5.0)
        };
        let mut t = (y0 / ys).ceil() * ys;
        while t <= y1 + 1e-9 * ys {
            let py = sy(t) as isize;
            for x in left..left + pw {
                put(x as isize, py, grey, &mut rgb);
            }
            let label = if self.log_y {
                format!("1e{}", t.round() as i64)
            } else {
                fmt_tick(t, ys)
            };
            font::draw_text(
                &mut rgb,
                w,
                left.saturating_sub(6 * label.len() + 4),
                (py as usize).saturating_sub(3),
                &label,
                [60, 60, 60],
            );
            t += ys;
        }
        // Axes.
        for x in left..left + pw {
            put(x as isize, (top + ph) as isize, [0, 0, 0], &mut rgb);
        }
        for y in top..=top + ph {
            put(left as isize, y as isize, [0, 0, 0], &mut rgb);
        }
        // Curves: segments drawn with 2-pixel width.
        for s in &self.series {
            let p: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log_y || *y > 0.0))
                .map(|(x, y)| (sx(x), sy(ty(y))))
                .collect();
            for seg in p.windows(2) {
                let ((ax, ay), (bx, by)) = (seg[0], seg[1]);
                let n = ((bx - ax).abs().max((by - ay).abs()) * 2.0).ceil().max(1.0) as usize;
                for k in 0..=n {
                    let f = k as f64 / n as f64;
                    let (x, y) = ((ax + f * (bx - ax)) as isize, (ay + f * (by - ay)) as isize);
                    put(x, y, s.colour, &mut rgb);
                    put(x, y + 1, s.colour, &mut rgb);
                }
            }
            if p.len() == 1 {
                put(p[0].0 as isize, p[0].1 as isize, s.colour, &mut rgb);
            }
        }
        // Legend, title, labels.
        for (k, s) in self.series.iter().enumerate() {
            let y = top + 6 + 12 * k;
            for x in left + pw - 150..left + pw - 135 {
                put(x as isize, (y + 3) as isize, s.colour, &mut rgb);
                put(x as isize, (y + 4) as isize, s.colour, &mut rgb);
            }
            font::draw_text(&mut rgb, w, left + pw - 130, y, &s.label, [30, 30, 30]);
        }
        font::draw_text(&mut rgb, w, left, 10, &self.title, [0, 0, 0]);
        font::draw_text(
            &mut rgb,
            w,
            left + pw / 2 - 3 * self.x_label.len(),
            h - 16,
            &self.x_label,
            [0, 0, 0],
        );
        font::draw_text(&mut rgb, w, 4, top - 14, &self.y_label, [0, 0, 0]);
        Image { width, height, rgb }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_series_in_their_colours() {
        let plot = Plot {
            title: "loss".into(),
            x_label: "iteration".into(),
            y_label: "mm".into(),
            series: vec![Series {
                label: "a".into(),
                points: (0..50).map(|i| (i as f64, (i * i) as f64)).collect(),
                colour: PALETTE[3],
            }],
            log_y: false,
        };
        let img = plot.render(400, 300);
        let red = img.rgb.chunks_exact(3).filter(|c| *c == PALETTE[3]).count();
        assert!(red > 100, "curve pixels: {red}");
        assert_eq!(tick_step(10.0, 5.0), 2.0);
        assert_eq!(tick_step(0.7, 6.0), 0.1);
    }
}
