//! Line plots as PNG (loss curves, SMAPE vs spp), drawn by hand: axes with tick labels, a light
//! grid at 1, 2, 5 x 10^k of the log-scale y axis, one coloured polyline per series, a title and
//! a legend, in the 3x5 font of [`crate::font`].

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
    pub label: &'a str,
}

/// Axis and title text of a plot.
pub struct Labels<'a> {
    pub title: &'a str,
    pub x: &'a str,
    pub y: &'a str,
}

fn tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let s = format!("{v:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        s.to_string()
    } else {
        format!("{v:.0e}")
    }
}

/// Plot series with a log-scale y axis (and log-scale x when `log_x`).
pub fn plot(path: &Path, series: &[Series], log_x: bool, labels: &Labels) -> Result<()> {
    use crate::font::{draw, width};
    let (w, h, m) = (720usize, 450usize, 60usize);
    let mut img = Rgb8::new(w, h, [255, 255, 255]);
    draw(&mut img, labels.title, (w - width(labels.title, 2)) / 2, 10, 2, [0, 0, 0]);
    draw(&mut img, labels.x, (w - width(labels.x, 2)) / 2, h - 18, 2, [0, 0, 0]);
    draw(&mut img, labels.y, 4, 10, 2, [0, 0, 0]);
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
                let t = tick(y);
                draw(
                    &mut img,
                    &t,
                    m.saturating_sub(width(&t, 1) + 4),
                    yy.saturating_sub(2),
                    1,
                    [60, 60, 60],
                );
            }
        }
        d += 1;
    }
    for x in m..w - m {
        img.set(x, h - m, [0, 0, 0]);
    }
    // x ticks: the data's x values when few (spp levels), else 5 evenly spaced.
    let mut xs: Vec<f64> = pts.iter().map(|p| p.0).collect();
    xs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    xs.dedup();
    if xs.len() > 8 {
        let (lo, hi) = (xs[0], xs[xs.len() - 1]);
        xs = (0..5).map(|i| lo + (hi - lo) * i as f64 / 4.0).collect();
    }
    for &x in &xs {
        let t = tick(x);
        let xx = px(x) as usize;
        for d in 0..4 {
            img.set(xx, h - m + d, [0, 0, 0]);
        }
        draw(&mut img, &t, xx.saturating_sub(width(&t, 1) / 2), h - m + 7, 1, [60, 60, 60]);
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
        let lx = w - m - 200;
        let ly = m + 6 + i * 14;
        for x in 0..16 {
            for t in 0..3 {
                img.set(lx + x, ly + 3 + t, s.color);
            }
        }
        draw(&mut img, s.label, lx + 22, ly, 2, [0, 0, 0]);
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
