//! A classical, non-learned reference filter: the cross-bilateral filter guided by the
//! auxiliary features (albedo, normal, depth), as in many pre-learning MC denoisers. A learned
//! model worse than this is visibly not worth its cost.

use crate::data::transform::normalized_depth;
use crate::io::channels::Buffer;
use crate::io::frame::Frame;

/// Filter parameters: spatial sigma (pixels), feature sigmas, window radius.
#[derive(Debug, Clone, Copy)]
pub struct CrossBilateral {
    pub radius: usize,
    pub sigma_space: f32,
    pub sigma_albedo: f32,
    pub sigma_normal: f32,
    pub sigma_depth: f32,
}

impl Default for CrossBilateral {
    fn default() -> Self {
        CrossBilateral {
            radius: 5,
            sigma_space: 3.0,
            sigma_albedo: 0.1,
            sigma_normal: 0.3,
            sigma_depth: 0.05,
        }
    }
}

impl CrossBilateral {
    /// Filter the colour of `f` (`[3, H, W]` linear). Missing features are ignored.
    pub fn apply(&self, f: &Frame) -> Vec<f32> {
        let (w, h) = (f.width, f.height);
        let hw = w * h;
        let c = f.color();
        let albedo = f.get(Buffer::Albedo);
        let normal = f.get(Buffer::Normal);
        let depth = f.get(Buffer::Depth).map(normalized_depth);
        let r = self.radius as i64;
        let (is, ia, in_, id) = (
            1.0 / (2.0 * self.sigma_space.powi(2)),
            1.0 / (2.0 * self.sigma_albedo.powi(2)),
            1.0 / (2.0 * self.sigma_normal.powi(2)),
            1.0 / (2.0 * self.sigma_depth.powi(2)),
        );
        let dist3 = |p: &[f32], i: usize, j: usize| (0..3).map(|k| (p[k * hw + i] - p[k * hw + j]).powi(2)).sum::<f32>();
        let mut out = vec![0f32; 3 * hw];
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let i = (y * w as i64 + x) as usize;
                let (mut acc, mut wsum) = ([0f32; 3], 0f32);
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (sx, sy) = (x + dx, y + dy);
                        if sx < 0 || sy < 0 || sx >= w as i64 || sy >= h as i64 {
                            continue;
                        }
                        let j = (sy * w as i64 + sx) as usize;
                        let mut e = (dx * dx + dy * dy) as f32 * is;
                        if let Some(a) = albedo {
                            e += dist3(a, i, j) * ia;
                        }
                        if let Some(n) = normal {
                            e += dist3(n, i, j) * in_;
                        }
                        if let Some(d) = &depth {
                            e += (d[i] - d[j]).powi(2) * id;
                        }
                        let wt = (-e).exp();
                        for k in 0..3 {
                            acc[k] += wt * c[k * hw + j];
                        }
                        wsum += wt;
                    }
                }
                for k in 0..3 {
                    out[k * hw + i] = acc[k] / wsum;
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn constant_image_is_unchanged_and_edges_are_kept() {
        let mut f = Frame::new(6, 4);
        f.buffers.insert(Buffer::Color, vec![2.0; 72]);
        let out = CrossBilateral::default().apply(&f);
        assert!(out.iter().all(|v| (v - 2.0).abs() < 1e-5));
        // Two albedo regions: the filter must not blur colour across the albedo edge.
        let mut g = Frame::new(8, 1);
        let color: Vec<f32> = (0..24).map(|i| if i % 8 < 4 { 1.0 } else { 5.0 }).collect();
        let albedo: Vec<f32> = (0..24).map(|i| if i % 8 < 4 { 0.1 } else { 0.9 }).collect();
        g.buffers.insert(Buffer::Color, color);
        g.buffers.insert(Buffer::Albedo, albedo);
        let out = CrossBilateral::default().apply(&g);
        assert!((out[3] - 1.0).abs() < 1e-3 && (out[4] - 5.0).abs() < 1e-3, "{out:?}");
    }
}
