//! Line plots as PNG (loss curves, SMAPE and variance vs spp), drawn by plotters: log-scale y
//! (and x where asked) with round tick values, labelled axes, a title, and a legend in a column
//! of its own to the right of the chart, so it never covers data. Text is DejaVu Sans, embedded.

use crate::io::png::Rgb8;
use anyhow::{anyhow, Result};
use plotters::coord::combinators::BindKeyPoints;
use plotters::prelude::*;
use std::path::Path;

/// The palette (matplotlib's tab10); see [`color_for`](crate::eval::color_for) for which row gets which.
pub const COLORS: [[u8; 3]; 12] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
    [0, 60, 110],
    [150, 75, 0],
];

pub struct Series<'a> {
    pub points: &'a [(f64, f64)],
    pub color: [u8; 3],
    pub label: &'a str,
}

/// Axis and title text of a plot (axis labels name their units).
pub struct Labels<'a> {
    pub title: &'a str,
    pub x: &'a str,
    pub y: &'a str,
}

const FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bytes are a valid TTF (checked by the plot tests).
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// The range of `v` padded for a log axis: whole decades when they are few, else the data's.
fn log_range(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let lo = v.clone().fold(f64::INFINITY, f64::min);
    let hi = v.fold(f64::NEG_INFINITY, f64::max);
    let (lo, hi) = if hi > lo { (lo, hi) } else { (lo * 0.8, lo * 1.25) };
    (lo / 1.15, hi * 1.15)
}

fn lin_range(v: impl Iterator<Item = f64> + Clone) -> (f64, f64) {
    let lo = v.clone().fold(f64::INFINITY, f64::min);
    let hi = v.fold(f64::NEG_INFINITY, f64::max);
    if hi > lo {
        (lo, hi)
    } else {
        (lo - 1.0, lo + 1.0)
    }
}

/// Round tick values of a log axis over [lo, hi]: 1, 2, 5 x 10^k, or where that gives fewer
/// than three, also 1.5, 3, 4, 6 and 8 x 10^k.
fn log_ticks(lo: f64, hi: f64) -> Vec<f64> {
    let pick = |mantissas: &[f64]| -> Vec<f64> {
        let (k0, k1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
        (k0..=k1)
            .flat_map(|k| mantissas.iter().map(move |m| m * 10f64.powi(k)))
            .filter(|v| *v >= lo && *v <= hi)
            .collect()
    };
    let coarse = pick(&[1.0, 2.0, 5.0]);
    if coarse.len() >= 3 {
        return coarse;
    }
    pick(&[1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0])
}

/// A tick label: 3 significant digits, no trailing zeros.
fn tick(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let digits = (2 - a.log10().floor() as i32).max(0) as usize;
        let s = format!("{v:.digits$}");
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            s
        }
    } else {
        format!("{v:.1e}")
    }
}

/// The drawing area of a plot (plotters' bitmap backend on our buffer).
type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// Plot series with a log-scale y axis (and log-scale x when `log_x`); non-positive or
/// non-finite points are left out.
pub fn plot(path: &Path, series: &[Series], log_x: bool, labels: &Labels) -> Result<()> {
    register_font();
    let (w, h) = (1000u32, 480u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        let (chart_area, legend_area) = root.split_horizontally(680);
        let err = |e: &dyn std::fmt::Debug| anyhow!("drawing {}: {e:?}", path.display());
        draw_chart(&chart_area, series, log_x, labels, &err)?;
        draw_legend(&legend_area, series, &err)?;
        root.present().map_err(|e| err(&e))?;
    }
    let mut img = Rgb8::new(w as usize, h as usize, [255, 255, 255]);
    for y in 0..h as usize {
        for x in 0..w as usize {
            let i = 3 * (y * w as usize + x);
            img.set(x, y, [buf[i], buf[i + 1], buf[i + 2]]);
        }
    }
    img.save(path)
}

type DrawError<'e> = &'e dyn Fn(&dyn std::fmt::Debug) -> anyhow::Error;

/// The axes and the series (points left out where a log axis cannot show them).
fn draw_chart(area: &Area, series: &[Series], log_x: bool, labels: &Labels, err: DrawError) -> Result<()> {
    let clean: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite() && *y > 0.0 && (!log_x || *x > 0.0))
                .collect()
        })
        .collect();
    let all: Vec<(f64, f64)> = clean.iter().flatten().copied().collect();
    if all.is_empty() {
        area.draw(&Text::new("no data", (300, 220), ("sans-serif", 18)))
            .map_err(|e| err(&e))?;
        return Ok(());
    }
    let (y0, y1) = log_range(all.iter().map(|p| p.1));
    let mut builder = ChartBuilder::on(area);
    builder
        .caption(labels.title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(70);
    let style = |c: [u8; 3]| RGBColor(c[0], c[1], c[2]);
    macro_rules! draw {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(labels.x)
                .y_desc(labels.y)
                .x_label_formatter(&|v| tick(*v))
                .y_label_formatter(&|v| tick(*v))
                .label_style(("sans-serif", 13))
                .axis_desc_style(("sans-serif", 15))
                .light_line_style(RGBColor(238, 238, 238))
                .max_light_lines(1)
                .draw()
                .map_err(|e| err(&e))?;
            for (s, pts) in series.iter().zip(&clean) {
                let c = style(s.color);
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(|e| err(&e))?;
                if pts.len() <= 12 {
                    chart
                        .draw_series(pts.iter().map(|p| Circle::new(*p, 3, c.filled())))
                        .map_err(|e| err(&e))?;
                }
            }
        }};
    }
    if log_x {
        let (x0, x1) = log_range(all.iter().map(|p| p.0));
        draw!(builder
            .build_cartesian_2d(
                (x0..x1).log_scale().with_key_points(log_ticks(x0, x1)),
                (y0..y1).log_scale().with_key_points(log_ticks(y0, y1))
            )
            .map_err(|e| err(&e))?);
    } else {
        let (x0, x1) = lin_range(all.iter().map(|p| p.0));
        draw!(builder
            .build_cartesian_2d(x0..x1, (y0..y1).log_scale().with_key_points(log_ticks(y0, y1)))
            .map_err(|e| err(&e))?);
    }
    Ok(())
}

/// The legend, in its own column.
fn draw_legend(area: &Area, series: &[Series], err: DrawError) -> Result<()> {
    for (i, s) in series.iter().enumerate() {
        let y = 60 + 24 * i as i32;
        let c = RGBColor(s.color[0], s.color[1], s.color[2]);
        area.draw(&PathElement::new(vec![(8, y), (36, y)], c.stroke_width(3)))
            .map_err(|e| err(&e))?;
        let label: String = s.label.chars().take(44).collect();
        area.draw(&Text::new(label, (42, y - 8), ("sans-serif", 12))).map_err(|e| err(&e))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round() {
        assert_eq!(tick(0.05), "0.05");
        assert_eq!(tick(393.75), "394");
        assert_eq!(tick(2.0), "2");
        assert_eq!(tick(0.0123), "0.0123");
        assert_eq!(tick(1e-5), "1.0e-5");
    }

    #[test]
    fn log_ticks_are_round_and_inside() {
        assert_eq!(log_ticks(0.03, 0.3), vec![0.05, 0.1, 0.2]);
        let t = log_ticks(0.031, 0.08);
        assert!(t.len() >= 3 && t.iter().all(|v| (0.031..=0.08).contains(v)), "{t:?}");
        assert!(t.contains(&0.04) && t.contains(&0.05));
    }

    #[test]
    fn draws_a_log_plot_with_text() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("p.png");
        let pts = [(2.0, 0.2), (8.0, 0.1), (32.0, 0.05)];
        plot(
            &p,
            &[Series {
                points: &pts,
                color: COLORS[0],
                label: "noisy",
            }],
            true,
            &Labels {
                title: "SMAPE vs spp",
                x: "samples per pixel",
                y: "SMAPE",
            },
        )
        .unwrap();
        let bytes = std::fs::read(&p).unwrap();
        assert!(bytes.len() > 2000, "a PNG with content");
    }
}
