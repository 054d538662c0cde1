//! OpenEXR reading and writing. The only module that imports `exr`.
//!
//! Files are read into a flat map from full channel name (`albedo.R`, or `R`) to an `f32`
//! plane in row-major order. Multi-part files whose parts carry a layer name (`albedo` with
//! channels `R,G,B`) are flattened to the same dotted names, so both conventions of other
//! renderers load the same way.

use anyhow::{bail, Context, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// Every channel of one EXR file, as `f32` planes of `width * height` values, row-major.
#[derive(Debug, Clone)]
pub struct ExrChannels {
    pub width: usize,
    pub height: usize,
    /// The data window's position (top-left pixel) of part 0.
    pub origin: (i32, i32),
    pub channels: BTreeMap<String, Vec<f32>>,
}

impl ExrChannels {
    /// The names of all channels, comma separated (for error messages).
    pub fn names(&self) -> String {
        self.channels.keys().cloned().collect::<Vec<_>>().join(", ")
    }

    /// The channels named `LAYER.rest`, renamed `rest` (one render layer of a Blender
    /// multilayer file); the others are left out.
    pub fn layer(&self, layer: &str) -> ExrChannels {
        let prefix = format!("{layer}.");
        ExrChannels {
            width: self.width,
            height: self.height,
            origin: self.origin,
            channels: self
                .channels
                .iter()
                .filter_map(|(n, v)| n.strip_prefix(&prefix).map(|rest| (rest.to_string(), v.clone())))
                .collect(),
        }
    }
}

/// Check that `path` starts with a readable OpenEXR header (cheap: the pixels are not read).
pub fn check_header(path: &Path) -> Result<()> {
    exr::meta::MetaData::read_from_file(path, false)
        .map(|_| ())
        .map_err(|e| anyhow::anyhow!("{}: not a readable OpenEXR file ({e})", path.display()))
}

/// Read every channel of the largest resolution level of every part of `path`.
pub fn read_exr(path: &Path) -> Result<ExrChannels> {
    use exr::prelude::*;
    if !path.exists() {
        bail!("{}: no such file", path.display());
    }
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .all_layers()
        .all_attributes()
        .from_file(path)
        .map_err(|e| {
            anyhow::anyhow!(
                "{}: not a readable OpenEXR file ({e}); check that it is a complete .exr (a truncated \
                 or non-EXR file gives this error)",
                path.display()
            )
        })?;
    let mut out = ExrChannels {
        width: 0,
        height: 0,
        origin: (0, 0),
        channels: BTreeMap::new(),
    };
    for (i, layer) in image.layer_data.iter().enumerate() {
        let (w, h) = (layer.size.width(), layer.size.height());
        if i == 0 {
            out.width = w;
            out.height = h;
            let p = layer.attributes.layer_position;
            out.origin = (p.x(), p.y());
        } else if (w, h) != (out.width, out.height) {
            bail!(
                "{}: part {i} is {w}x{h} but part 0 is {}x{}; all parts must have the same size",
                path.display(),
                out.width,
                out.height
            );
        }
        let prefix = layer.attributes.layer_name.as_ref().map(|t| t.to_string());
        for channel in &layer.channel_data.list {
            let name = match &prefix {
                Some(p) if !p.is_empty() => format!("{p}.{}", channel.name),
                _ => channel.name.to_string(),
            };
            let values: Vec<f32> = channel.sample_data.values_as_f32().collect();
            out.channels.insert(name, values);
        }
    }
    if out.channels.is_empty() {
        bail!("{}: the EXR file has no channels", path.display());
    }
    Ok(out)
}

/// Frames of at least this many pixels are compressed on several threads (a 1 MP frame's ZIP
/// compression took 4% of a `denoise` on one thread). The exr crate builds a thread pool for
/// each parallel write, so the small files of a dataset, written from parallel tasks, stay on
/// their own thread. Scan lines are written in increasing order either way
/// (`Encoding::SMALL_LOSSLESS`), so the bytes are the same.
const PARALLEL_PIXELS: usize = 1 << 18;

/// Write `channels` (name, row-major plane) as one single-part float EXR, ZIP compressed.
/// The output is a deterministic function of the input (same channels, same bytes).
pub fn write_exr(path: &Path, width: usize, height: usize, channels: &[(String, &[f32])]) -> Result<()> {
    write_exr_at(path, width, height, (0, 0), channels)
}

/// [`write_exr`] with the data window at `origin` (kept from an input with an offset window).
pub fn write_exr_at(path: &Path, width: usize, height: usize, origin: (i32, i32), channels: &[(String, &[f32])]) -> Result<()> {
    write_layer(path, width, height, origin, channels, width * height >= PARALLEL_PIXELS)
}

/// [`write_exr_at`], compressed on several threads or on this one.
fn write_layer(path: &Path, width: usize, height: usize, origin: (i32, i32), channels: &[(String, &[f32])], parallel: bool) -> Result<()> {
    use exr::prelude::*;
    for (name, data) in channels {
        if data.len() != width * height {
            bail!("internal: channel {name} has {} values, expected {}", data.len(), width * height);
        }
    }
    let list: SmallVec<[AnyChannel<FlatSamples>; 4]> = channels
        .iter()
        .map(|(name, data)| AnyChannel::new(name.as_str(), FlatSamples::F32(data.to_vec())))
        .collect();
    let mut attributes = LayerAttributes::default();
    attributes.layer_position = Vec2(origin.0, origin.1);
    let layer = Layer::new((width, height), attributes, Encoding::SMALL_LOSSLESS, AnyChannels::sort(list));
    if let Some(dir) = path.parent() {
        if !dir.as_os_str().is_empty() {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
    }
    // Write to a temporary name and rename, so an interrupted write never leaves a partial file.
    let tmp = path.with_extension("exr.tmp");
    let image = Image::from_layer(layer);
    let written = if parallel {
        image.write().to_file(&tmp)
    } else {
        image.write().non_parallel().to_file(&tmp)
    };
    written.map_err(|e| anyhow::anyhow!("writing {}: {e}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The parallel compression writes the same bytes as the sequential one, and they read back.
    #[test]
    fn parallel_writes_match_sequential_ones() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (640, 512);
        let mut rng = crate::rng::Rng::new(7);
        let planes: Vec<Vec<f32>> = (0..3).map(|_| (0..w * h).map(|_| rng.f32() * 4.0).collect()).collect();
        let channels: Vec<(String, &[f32])> = ["B", "G", "R"]
            .iter()
            .zip(&planes)
            .map(|(n, p)| (n.to_string(), p.as_slice()))
            .collect();
        assert!(w * h >= PARALLEL_PIXELS, "the frame must take the parallel path");
        let (a, b) = (dir.path().join("parallel.exr"), dir.path().join("sequential.exr"));
        write_exr(&a, w, h, &channels).unwrap();
        write_layer(&b, w, h, (0, 0), &channels, false).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "the two writes differ");
        let back = read_exr(&a).unwrap();
        for (name, plane) in &channels {
            assert_eq!(back.channels[name.as_str()], *plane, "channel {name} read back differs");
        }
    }
}
