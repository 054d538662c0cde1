//! One render's pixel buffers in memory, loaded and sanitised (the OIDN training-code
//! convention: NaN/Inf -> 0 and counted, negative radiance -> 0, albedo clamped to \[0,1\]; and
//! depth brought to the built-in renderer's convention, a positive distance with 0 where no
//! surface was hit).
//!
//! Planes are channel-major `[C, H, W]`, row-major within a channel, so they become tensors
//! without reshuffling.

use crate::io::channels::{aliases, render_layer, Buffer};
use crate::io::exr::{read_exr, write_exr_at, ExrChannels};
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Pixel buffers of one image. `color` is always present; the others when the file has them.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    /// Buffer -> `[C, H, W]` plane.
    pub buffers: BTreeMap<Buffer, Vec<f32>>,
    /// Position of the EXR data window's top-left pixel (kept through denoising).
    pub origin: (i32, i32),
}

/// What sanitising changed on load, for warnings.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoadReport {
    pub non_finite: usize,
    pub negative_clamped: usize,
    /// Radiance above [`MAX_RADIANCE`] clamped to it.
    pub huge_clamped: usize,
    pub albedo_clamped: usize,
    /// Normals looked \[0,1\]-encoded (no negative value, mean near 0.5) and were decoded to \[-1,1\].
    pub normal_decoded: bool,
    pub normal_out_of_range: usize,
    /// Depth values at or above [`DEPTH_NO_SURFACE`] (a renderer's background marker) set to 0.
    pub depth_background: usize,
    /// The depth had negative values and no positive one (camera-space z of a camera looking
    /// down -z) and was negated.
    pub depth_negated: bool,
    /// Negative depth values beside positive ones, clamped to 0.
    pub depth_negative_clamped: usize,
    /// The buffers were read from this render layer of a Blender multilayer file.
    pub render_layer: Option<String>,
}

impl LoadReport {
    pub fn warnings(&self, path: &Path) -> Vec<String> {
        let mut w = Vec::new();
        if self.non_finite > 0 {
            w.push(format!("{}: {} NaN/Inf values replaced by 0", path.display(), self.non_finite));
        }
        if self.negative_clamped > 0 {
            w.push(format!(
                "{}: {} negative radiance values clamped to 0",
                path.display(),
                self.negative_clamped
            ));
        }
        if self.huge_clamped > 0 {
            w.push(format!(
                "{}: {} radiance values above {MAX_RADIANCE:e} clamped to it",
                path.display(),
                self.huge_clamped
            ));
        }
        if self.albedo_clamped > 0 {
            w.push(format!(
                "{}: {} albedo values clamped to [0,1]",
                path.display(),
                self.albedo_clamped
            ));
        }
        if self.normal_decoded {
            w.push(format!(
                "{}: normals look [0,1]-encoded (no negative values); decoded with n*2-1 to [-1,1]",
                path.display()
            ));
        }
        if self.normal_out_of_range > 0 {
            w.push(format!(
                "{}: {} normal components outside [-1,1] (clamped); normals should be in [-1,1]",
                path.display(),
                self.normal_out_of_range
            ));
        }
        if let Some(layer) = &self.render_layer {
            w.push(format!(
                "{}: read as a Blender multilayer file, render layer {layer:?}: colour from its Noisy Image pass (or Combined where there is none), albedo from Denoising Albedo, normals from Denoising Normal (or Normal), depth from Depth",
                path.display()
            ));
        }
        if self.depth_background > 0 {
            w.push(format!(
                "{}: {} depth values at or above {DEPTH_NO_SURFACE:e} read as background (no surface hit) and set to 0, the convention of the built-in renderer",
                path.display(),
                self.depth_background
            ));
        }
        if self.depth_negated {
            w.push(format!(
                "{}: depth has no positive value (camera-space z looking down -z?); negated to a positive distance",
                path.display()
            ));
        }
        if self.depth_negative_clamped > 0 {
            w.push(format!(
                "{}: {} negative depth values beside positive ones clamped to 0; depth should be a distance >= 0",
                path.display(),
                self.depth_negative_clamped
            ));
        }
        w
    }
}

impl Frame {
    pub fn new(width: usize, height: usize) -> Self {
        Frame {
            width,
            height,
            buffers: BTreeMap::new(),
            origin: (0, 0),
        }
    }

    pub fn pixels(&self) -> usize {
        self.width * self.height
    }

    pub fn get(&self, b: Buffer) -> Option<&[f32]> {
        self.buffers.get(&b).map(|v| v.as_slice())
    }

    /// The same frame with every radiance buffer (colour and the components) multiplied by
    /// `k`: what the renderer would have written for a light `k` times as bright.
    pub fn scaled_radiance(&self, k: f32) -> Frame {
        let mut f = self.clone();
        if k != 1.0 {
            for b in Buffer::RADIANCE {
                if let Some(v) = f.buffers.get_mut(&b) {
                    v.iter_mut().for_each(|x| *x *= k);
                }
            }
        }
        f
    }

    pub fn color(&self) -> &[f32] {
        self.buffers.get(&Buffer::Color).expect("a Frame always has color")
    }

    /// The buffer, or an error naming the file, the missing channels and what is present.
    pub fn require(&self, b: Buffer, source: &Path) -> Result<&[f32]> {
        match self.get(b) {
            Some(v) => Ok(v),
            None => bail!(
                "{}: missing the {} buffer (channels {}); buffers present: {}. Render it with these \
                 channel names, or pass it as a separate file",
                source.display(),
                b.name(),
                b.channel_names().join(","),
                self.buffers.keys().map(|b| b.name()).collect::<Vec<_>>().join(", ")
            ),
        }
    }

    /// Load a multi-layer EXR with the channel names of DESIGN §3. Colour is required; every
    /// other buffer is loaded when all its channels are present.
    pub fn load(path: &Path) -> Result<(Frame, LoadReport)> {
        let exr = read_exr(path)?;
        Self::from_channels(&exr, path)
    }

    pub fn from_channels(exr: &ExrChannels, path: &Path) -> Result<(Frame, LoadReport)> {
        let mut report = LoadReport::default();
        let layer = match render_layer(exr.channels.keys().map(String::as_str)) {
            Ok(layer) => layer,
            Err(layers) => bail!(
                "{}: {} render layers have a colour pass ({}); decompdn denoises one render layer: \
                 write each to a file of its own",
                path.display(),
                layers.len(),
                layers.join(", ")
            ),
        };
        let stripped = layer.as_ref().map(|l| exr.layer(l));
        report.render_layer = layer;
        let exr = stripped.as_ref().unwrap_or(exr);
        let mut frame = Frame::new(exr.width, exr.height);
        frame.origin = exr.origin;
        for b in Buffer::ALL {
            match take_buffer(exr, b) {
                Some(mut plane) => {
                    sanitize(b, &mut plane, &mut report);
                    frame.buffers.insert(b, plane);
                }
                None if b == Buffer::Color => bail!(
                    "{}: missing colour channels R,G,B; the file has: {}. decompdn reads colour from \
                     R,G,B (or color.R.., default.R.., RGBA.R.., or a Blender render layer's Noisy \
                     Image or Combined pass)",
                    path.display(),
                    exr.names()
                ),
                None => {}
            }
        }
        Ok((frame, report))
    }

    /// Load OIDN-style separate files: `NAME.hdr.exr` (colour) with optional `NAME.alb.exr` and
    /// `NAME.nrm.exr` beside it, or explicit feature files.
    pub fn load_separate(color: &Path, albedo: Option<&Path>, normal: Option<&Path>, depth: Option<&Path>) -> Result<(Frame, LoadReport)> {
        let (mut frame, mut report) = Self::load(color)?;
        let stem = oidn_stem(color);
        let guess = |suffix: &str| stem.as_ref().map(|s| PathBuf::from(format!("{s}.{suffix}.exr")));
        let albedo = albedo.map(Path::to_path_buf).or_else(|| guess("alb").filter(|p| p.exists()));
        let normal = normal.map(Path::to_path_buf).or_else(|| guess("nrm").filter(|p| p.exists()));
        for (b, file) in [
            (Buffer::Albedo, albedo),
            (Buffer::Normal, normal),
            (Buffer::Depth, depth.map(Path::to_path_buf)),
        ] {
            let Some(file) = file else { continue };
            let exr = read_exr(&file)?;
            if (exr.width, exr.height) != (frame.width, frame.height) {
                bail!(
                    "{}: is {}x{} but the colour {} is {}x{}; feature files must match the colour size",
                    file.display(),
                    exr.width,
                    exr.height,
                    color.display(),
                    frame.width,
                    frame.height
                );
            }
            // A separate feature file stores its values as R,G,B (OIDN) or as its own names.
            let mut plane = take_buffer(&exr, b).or_else(|| take_named(&exr, &rgb_for(b)));
            if plane.is_none() && b == Buffer::Depth {
                plane = exr.channels.values().next().cloned();
            }
            let Some(mut plane) = plane else {
                bail!(
                    "{}: no {} channels ({} or R,G,B); the file has: {}",
                    file.display(),
                    b.name(),
                    b.channel_names().join(","),
                    exr.names()
                );
            };
            sanitize(b, &mut plane, &mut report);
            frame.buffers.insert(b, plane);
        }
        Ok((frame, report))
    }

    /// Write every buffer present as one multi-layer float EXR.
    pub fn save(&self, path: &Path) -> Result<()> {
        let hw = self.pixels();
        let mut channels: Vec<(String, &[f32])> = Vec::new();
        for (b, plane) in &self.buffers {
            for (c, name) in b.channel_names().iter().enumerate() {
                channels.push((name.to_string(), &plane[c * hw..(c + 1) * hw]));
            }
        }
        write_exr_at(path, self.width, self.height, self.origin, &channels)
    }

    /// The sub-image `[x0, x0+w) x [y0, y0+h)` of every buffer.
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Frame {
        let mut out = Frame::new(w, h);
        for (b, plane) in &self.buffers {
            out.buffers
                .insert(*b, crop_plane(plane, b.channels(), self.width, self.height, x0, y0, w, h));
        }
        out
    }
}

/// Crop a `[C, H, W]` plane.
#[allow(clippy::too_many_arguments)]
pub fn crop_plane(plane: &[f32], c: usize, width: usize, height: usize, x0: usize, y0: usize, w: usize, h: usize) -> Vec<f32> {
    debug_assert!(x0 + w <= width && y0 + h <= height);
    let mut out = Vec::with_capacity(c * w * h);
    for ch in 0..c {
        for y in y0..y0 + h {
            let row = ch * width * height + y * width;
            out.extend_from_slice(&plane[row + x0..row + x0 + w]);
        }
    }
    out
}

fn rgb_for(b: Buffer) -> Vec<&'static str> {
    match b.channels() {
        3 => vec!["R", "G", "B"],
        _ => vec!["Y"],
    }
}

fn take_named(exr: &ExrChannels, names: &[&str]) -> Option<Vec<f32>> {
    let mut plane = Vec::with_capacity(names.len() * exr.width * exr.height);
    for n in names {
        plane.extend_from_slice(exr.channels.get(*n)?);
    }
    Some(plane)
}

fn take_buffer(exr: &ExrChannels, b: Buffer) -> Option<Vec<f32>> {
    let mut plane = Vec::with_capacity(b.channels() * exr.width * exr.height);
    for name in b.channel_names() {
        let found = std::iter::once(*name)
            .chain(aliases(name).iter().copied())
            .find_map(|n| exr.channels.get(n))?;
        plane.extend_from_slice(found);
    }
    Some(plane)
}

/// `NAME` of `NAME.hdr.exr`, if the file follows the OIDN naming.
fn oidn_stem(color: &Path) -> Option<String> {
    let s = color.to_str()?;
    s.strip_suffix(".hdr.exr").map(str::to_string)
}

/// The largest radiance kept on load. Far above any rendered value in relative units, and
/// low enough that every sum and square the networks and metrics take (kernel sums over 25
/// taps and 3 scales, (d - r)^2) stays finite in f32.
pub const MAX_RADIANCE: f32 = 1e8;

/// A depth at or above this marks a pixel where no surface was hit: renderers write a huge
/// distance there (Blender's Z pass 1e10, others 1e30 or the largest float), the built-in
/// renderer 0. Left as it is, one such pixel would set the frame's depth scale (the depth is
/// divided by the frame's maximum, crate::data::transform) and flatten every real depth to
/// nearly 0. No scene the tool is meant for is 1e8 units deep.
pub const DEPTH_NO_SURFACE: f32 = 1e8;

/// Replace non-finite values, clamp radiance and albedo, decode or check normals, bring depth
/// to a positive distance with 0 for the background.
pub fn sanitize(b: Buffer, plane: &mut [f32], report: &mut LoadReport) {
    for v in plane.iter_mut() {
        if !v.is_finite() {
            *v = 0.0;
            report.non_finite += 1;
        }
    }
    match b {
        _ if b.is_radiance() => {
            for v in plane.iter_mut() {
                if *v < 0.0 {
                    *v = 0.0;
                    report.negative_clamped += 1;
                } else if *v > MAX_RADIANCE {
                    *v = MAX_RADIANCE;
                    report.huge_clamped += 1;
                }
            }
        }
        Buffer::Albedo => {
            for v in plane.iter_mut() {
                if !(0.0..=1.0).contains(v) {
                    *v = v.clamp(0.0, 1.0);
                    report.albedo_clamped += 1;
                }
            }
        }
        Buffer::Normal => {
            let min = plane.iter().copied().fold(f32::INFINITY, f32::min);
            let nonzero: Vec<f32> = plane.iter().copied().filter(|v| *v != 0.0).collect();
            let mean = nonzero.iter().sum::<f32>() / nonzero.len().max(1) as f32;
            // [0,1]-encoded normals (n*0.5+0.5): nothing negative and centred near 0.5.
            if min >= 0.0 && !nonzero.is_empty() && (mean - 0.5).abs() < 0.25 {
                report.normal_decoded = true;
                for v in plane.iter_mut() {
                    if *v != 0.0 {
                        *v = *v * 2.0 - 1.0;
                    }
                }
            }
            for v in plane.iter_mut() {
                if v.abs() > 1.0 + 1e-3 {
                    report.normal_out_of_range += 1;
                }
                *v = v.clamp(-1.0, 1.0);
            }
        }
        Buffer::Depth => sanitize_depth(plane, report),
        _ => {}
    }
}

fn sanitize_depth(plane: &mut [f32], report: &mut LoadReport) {
    if plane.iter().any(|v| *v < 0.0) && !plane.iter().any(|v| *v > 0.0) {
        report.depth_negated = true;
        plane.iter_mut().for_each(|v| *v = -*v);
    }
    for v in plane.iter_mut() {
        if *v >= DEPTH_NO_SURFACE {
            *v = 0.0;
            report.depth_background += 1;
        } else if *v < 0.0 {
            *v = 0.0;
            report.depth_negative_clamped += 1;
        }
    }
}

/// One of the 8 symmetries of the square: bit 0 = flip x, bit 1 = flip y, bit 2 = transpose.
/// Only pixel positions move: buffer values are kept, normals included, since the built-in
/// renderer writes world-space normals, which an image flip does not change
/// (crate::data::transform).
pub fn augment(f: &Frame, t: usize) -> Frame {
    if t == 0 {
        return f.clone();
    }
    let (w, h) = (f.width, f.height);
    let transpose = t & 4 != 0;
    let (ow, oh) = if transpose { (h, w) } else { (w, h) };
    let mut out = Frame::new(ow, oh);
    for (b, plane) in &f.buffers {
        let c = b.channels();
        let mut p = vec![0f32; c * w * h];
        for ch in 0..c {
            for y in 0..oh {
                for x in 0..ow {
                    let (mut sx, mut sy) = if transpose { (y, x) } else { (x, y) };
                    if t & 1 != 0 {
                        sx = w - 1 - sx;
                    }
                    if t & 2 != 0 {
                        sy = h - 1 - sy;
                    }
                    p[ch * ow * oh + y * ow + x] = plane[ch * w * h + sy * w + sx];
                }
            }
        }
        out.buffers.insert(*b, p);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exr_round_trip_is_exact() {
        let dir = tempfile::tempdir().unwrap();
        let mut f = Frame::new(5, 3);
        for (i, b) in Buffer::ALL.iter().enumerate() {
            let plane: Vec<f32> = (0..b.channels() * 15)
                .map(|k| {
                    let v = (k as f32 * 0.37 + i as f32).sin();
                    match b {
                        Buffer::Normal => v,
                        _ if b.is_radiance() => v.abs() * 10.0,
                        _ => v.abs(),
                    }
                })
                .collect();
            f.buffers.insert(*b, plane);
        }
        let path = dir.path().join("rt.exr");
        f.save(&path).unwrap();
        let (g, report) = Frame::load(&path).unwrap();
        assert_eq!(report, LoadReport::default());
        assert_eq!(f, g);
    }

    #[test]
    fn sanitize_counts_and_clamps() {
        let mut r = LoadReport::default();
        let mut c = vec![f32::NAN, -1.0, 2.0, f32::INFINITY];
        sanitize(Buffer::Color, &mut c, &mut r);
        assert_eq!(c, vec![0.0, 0.0, 2.0, 0.0]);
        assert_eq!((r.non_finite, r.negative_clamped), (2, 1));
        let mut a = vec![1.5, -0.1, 0.5];
        sanitize(Buffer::Albedo, &mut a, &mut r);
        assert_eq!(a, vec![1.0, 0.0, 0.5]);
    }

    #[test]
    fn depth_becomes_a_positive_distance_with_0_for_the_background() {
        let mut r = LoadReport::default();
        // Blender's background marker and an infinity beside real depths.
        let mut d = vec![2.0, 1e10, 5.0, f32::INFINITY, 3.4e38, 7.5e7];
        sanitize(Buffer::Depth, &mut d, &mut r);
        assert_eq!(d, vec![2.0, 0.0, 5.0, 0.0, 0.0, 7.5e7]);
        assert_eq!((r.non_finite, r.depth_background, r.depth_negated), (1, 2, false));
        // Camera-space z looking down -z: all negative (0 for the background) -> negated.
        let mut r = LoadReport::default();
        let mut d = vec![-2.0, 0.0, -5.5, -1e10];
        sanitize(Buffer::Depth, &mut d, &mut r);
        assert_eq!(d, vec![2.0, 0.0, 5.5, 0.0]);
        assert!(r.depth_negated);
        assert_eq!((r.depth_background, r.depth_negative_clamped), (1, 0));
        // Stray negatives beside positive depths are clamped, not negated.
        let mut r = LoadReport::default();
        let mut d = vec![-0.5, 3.0, 4.0];
        sanitize(Buffer::Depth, &mut d, &mut r);
        assert_eq!(d, vec![0.0, 3.0, 4.0]);
        assert!(!r.depth_negated);
        assert_eq!(r.depth_negative_clamped, 1);
        let w = r.warnings(Path::new("f.exr"));
        assert!(w.iter().any(|s| s.contains("f.exr") && s.contains("1 negative depth")), "{w:?}");
        // The built-in renderer's depth is left alone.
        let mut r = LoadReport::default();
        let mut d = vec![0.0, 1.5, 30.0];
        sanitize(Buffer::Depth, &mut d, &mut r);
        assert_eq!(d, vec![0.0, 1.5, 30.0]);
        assert_eq!(r, LoadReport::default());
    }

    /// A Blender multilayer file (one render layer, `LAYER.PASS.CHANNEL`) loads its noisy
    /// colour (not the denoised Combined), Denoising Albedo and Normal, and Depth with the
    /// background marker 1e10 read as 0; two layers with colour are an error naming both.
    #[test]
    fn blender_multilayer_files_load_one_render_layer() {
        let dir = tempfile::tempdir().unwrap();
        let n = 4;
        let plane = |v: f32| vec![v; n];
        let mut channels: Vec<(String, Vec<f32>)> = Vec::new();
        for (pass, chans, v) in [
            ("Combined", ["R", "G", "B"], 0.1),
            ("Noisy Image", ["R", "G", "B"], 0.7),
            ("Denoising Albedo", ["R", "G", "B"], 0.4),
            ("Normal", ["X", "Y", "Z"], -0.2),
            ("Denoising Normal", ["X", "Y", "Z"], -0.6),
        ] {
            for c in chans {
                channels.push((format!("ViewLayer.{pass}.{c}"), plane(v)));
            }
        }
        channels.push(("ViewLayer.Depth.Z".into(), vec![2.0, 1e10, 3.0, 4.0]));
        let path = dir.path().join("blender.exr");
        let refs: Vec<(String, &[f32])> = channels.iter().map(|(k, v)| (k.clone(), v.as_slice())).collect();
        write_exr_at(&path, 2, 2, (0, 0), &refs).unwrap();
        let (f, report) = Frame::load(&path).unwrap();
        assert_eq!(f.color(), &[0.7; 12][..]);
        assert_eq!(f.get(Buffer::Albedo).unwrap(), &[0.4; 12][..]);
        assert_eq!(f.get(Buffer::Normal).unwrap(), &[-0.6; 12][..]);
        assert_eq!(f.get(Buffer::Depth).unwrap(), &[2.0, 0.0, 3.0, 4.0][..]);
        assert_eq!(report.render_layer.as_deref(), Some("ViewLayer"));
        assert_eq!(report.depth_background, 1);
        assert!(report.warnings(&path).iter().any(|w| w.contains("render layer \"ViewLayer\"")));

        // Only Combined: the colour comes from it.
        let only: Vec<(String, &[f32])> = refs.iter().filter(|(k, _)| !k.contains("Noisy")).cloned().collect();
        write_exr_at(&path, 2, 2, (0, 0), &only).unwrap();
        assert_eq!(Frame::load(&path).unwrap().0.color(), &[0.1; 12][..]);

        // A second layer with a colour pass is refused, naming both.
        let mut two = only.clone();
        let other = plane(0.3);
        for c in ["R", "G", "B"] {
            two.push((format!("Shadows.Combined.{c}"), other.as_slice()));
        }
        write_exr_at(&path, 2, 2, (0, 0), &two).unwrap();
        let e = format!("{:#}", Frame::load(&path).unwrap_err());
        assert!(e.contains("Shadows, ViewLayer") && e.contains("blender.exr"), "{e}");
    }
}
