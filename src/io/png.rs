//! PNG output (previews, strips, plots). The only module that imports `png`.

use anyhow::{Context, Result};
use std::path::Path;

/// An 8-bit RGB raster.
#[derive(Debug, Clone)]
pub struct Rgb8 {
    pub width: usize,
    pub height: usize,
    pub data: Vec<u8>,
}

impl Rgb8 {
    pub fn new(width: usize, height: usize, fill: [u8; 3]) -> Rgb8 {
        Rgb8 {
            width,
            height,
            data: fill.repeat(width * height),
        }
    }

    /// Tonemap a linear `[3, H, W]` plane with [`crate::metrics::tonemap`].
    pub fn from_linear(plane: &[f32], width: usize, height: usize) -> Rgb8 {
        let hw = width * height;
        let mut data = Vec::with_capacity(3 * hw);
        for i in 0..hw {
            for c in 0..3 {
                data.push((crate::metrics::tonemap(plane[c * hw + i]).clamp(0.0, 1.0) * 255.0 + 0.5) as u8);
            }
        }
        Rgb8 { width, height, data }
    }

    pub fn set(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = 3 * (y * self.width + x);
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Paste `other` with its top-left corner at (x0, y0).
    pub fn blit(&mut self, other: &Rgb8, x0: usize, y0: usize) {
        for y in 0..other.height {
            for x in 0..other.width {
                let i = 3 * (y * other.width + x);
                self.set(x0 + x, y0 + y, [other.data[i], other.data[i + 1], other.data[i + 2]]);
            }
        }
    }

    /// Nearest-neighbour enlargement by an integer factor (for small images).
    pub fn upscale(&self, k: usize) -> Rgb8 {
        let mut out = Rgb8::new(self.width * k, self.height * k, [0, 0, 0]);
        for y in 0..out.height {
            for x in 0..out.width {
                let i = 3 * ((y / k) * self.width + x / k);
                out.set(x, y, [self.data[i], self.data[i + 1], self.data[i + 2]]);
            }
        }
        out
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        if let Some(dir) = path.parent() {
            if !dir.as_os_str().is_empty() {
                std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            }
        }
        let tmp = path.with_extension("png.tmp");
        {
            let file = std::fs::File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
            let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.width as u32, self.height as u32);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            let mut w = enc.write_header().with_context(|| format!("writing {}", tmp.display()))?;
            w.write_image_data(&self.data)
                .with_context(|| format!("writing {}", tmp.display()))?;
        }
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}
