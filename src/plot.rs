//! Line plots as PNG (loss curves, SMAPE vs spp), drawn by hand: axes, a light grid at each
//! decade of a log-scale y axis, one coloured polyline per series, and a colour key drawn as
//! short bars in the top-right corner in series order. Labels go into the caller's CSV/README.

use crate::png_out::Rgb8;
use anyhow::Result;
use std::path::Path;

pub const COLORS: [[u8; 3]; 8] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
];

pub struct Series<'a> {
    pub points: &'a [(f64, f64)],
    pub color: [u8; 3],
}

/// Plot series with a log-scale y axis (and log-scale x when `log_x`).
pub fn plot(path: &Path, series: &[Series], log_x: bool) -> Result<()> {
    let (w, h, m) = (640usize, 400usize, 40usize);
    let mut img = Rgb8::new(w, h, [255, 255, 255]);
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.points.iter().copied())
        .filter(|(x, y)| x.is_finite() && *y > 0.0 && y.is_finite())
        .collect();
    let fx = |x: f64| if log_x { x.max(1e-12).log10() } else { x };
    if pts.is_empty() {
        return img.save(path);
    }
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in &pts {
        x0 = x0.min(fx(x));
        x1 = x1.max(fx(x));
        y0 = y0.min(y.log10());
        y1 = y1.max(y.log10());
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    y0 = y0.floor().min(y1 - 0.1);
    y1 = y1.ceil().max(y0 + 0.1);
    let px = |x: f64| m as f64 + (fx(x) - x0) / (x1 - x0) * (w - 2 * m) as f64;
    let py = |y: f64| (h - m) as f64 - (y.log10() - y0) / (y1 - y0) * (h - 2 * m) as f64;
    // Grid at each decade and at 2x, 5x.
    let mut d = y0.floor() as i32;
    while (d as f64) <= y1 {
        for (k, shade) in [(1.0, 200u8), (2.0, 235), (5.0, 235)] {
            let y = k * 10f64.powi(d);
            if y.log10() >= y0 && y.log10() <= y1 {
                let yy = py(y) as usize;
                for x in m..w - m {
                    img.set(x, yy, [shade, shade, shade]);
                }
            }
        }
        d += 1;
    }
    for x in m..w - m {
        img.set(x, h - m, [0, 0, 0]);
    }
    for y in m..h - m + 1 {
        img.set(m, y, [0, 0, 0]);
    }
    for (i, s) in series.iter().enumerate() {
        let valid: Vec<(f64, f64)> = s
            .points
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && *y > 0.0 && y.is_finite())
            .collect();
        for pair in valid.windows(2) {
            line(&mut img, px(pair[0].0), py(pair[0].1), px(pair[1].0), py(pair[1].1), s.color);
        }
        for &(x, y) in &valid {
            for dy in 0..3 {
                for dx in 0..3 {
                    img.set(
                        (px(x) as usize + dx).saturating_sub(1),
                        (py(y) as usize + dy).saturating_sub(1),
                        s.color,
                    );
                }
            }
        }
        for x in 0..20 {
            for t in 0..4 {
                img.set(w - m - 30 + x, m / 2 + i * 8 + t, s.color);
            }
        }
    }
    img.save(path)
}

fn line(img: &mut Rgb8, x0: f64, y0: f64, x1: f64, y1: f64, c: [u8; 3]) {
    let n = ((x1 - x0).abs().max((y1 - y0).abs()) as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        img.set((x0 + (x1 - x0) * t) as usize, (y0 + (y1 - y0) * t) as usize, c);
    }
}
