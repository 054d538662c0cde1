//! Channel names of decompdn's pixel buffers (DESIGN §3), defined in one place.

/// A per-pixel buffer of a render.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Buffer {
    Color,
    Albedo,
    Normal,
    Depth,
    Diffuse,
    Specular,
    Direct,
    Indirect,
}

impl Buffer {
    pub const ALL: [Buffer; 8] = [
        Buffer::Color,
        Buffer::Albedo,
        Buffer::Normal,
        Buffer::Depth,
        Buffer::Diffuse,
        Buffer::Specular,
        Buffer::Direct,
        Buffer::Indirect,
    ];

    /// The buffers that hold radiance (scale with the light): the colour and its components.
    pub const RADIANCE: [Buffer; 5] = [Buffer::Color, Buffer::Diffuse, Buffer::Specular, Buffer::Direct, Buffer::Indirect];

    /// The EXR channel names of this buffer, in order.
    pub fn channel_names(self) -> &'static [&'static str] {
        match self {
            Buffer::Color => &["R", "G", "B"],
            Buffer::Albedo => &["albedo.R", "albedo.G", "albedo.B"],
            Buffer::Normal => &["normal.X", "normal.Y", "normal.Z"],
            Buffer::Depth => &["depth.Z"],
            Buffer::Diffuse => &["diffuse.R", "diffuse.G", "diffuse.B"],
            Buffer::Specular => &["specular.R", "specular.G", "specular.B"],
            Buffer::Direct => &["direct.R", "direct.G", "direct.B"],
            Buffer::Indirect => &["indirect.R", "indirect.G", "indirect.B"],
        }
    }

    pub fn channels(self) -> usize {
        self.channel_names().len()
    }

    pub fn name(self) -> &'static str {
        match self {
            Buffer::Color => "color",
            Buffer::Albedo => "albedo",
            Buffer::Normal => "normal",
            Buffer::Depth => "depth",
            Buffer::Diffuse => "diffuse",
            Buffer::Specular => "specular",
            Buffer::Direct => "direct",
            Buffer::Indirect => "indirect",
        }
    }

    /// Radiance buffers are clamped to >= 0 on load; features are not.
    pub fn is_radiance(self) -> bool {
        matches!(
            self,
            Buffer::Color | Buffer::Diffuse | Buffer::Specular | Buffer::Direct | Buffer::Indirect
        )
    }
}

/// Alternative channel names accepted on load (other renderers' conventions), tried in order
/// after the canonical name: plain layer names (`color.R`, Arnold's `RGBA.R`, RenderMan's
/// `Ci.R`, `N.X`, `Z`), and Blender's pass names once its render-layer prefix is taken off
/// ([`render_layer`]): the noisy colour `Noisy Image` before `Combined` (which holds the
/// denoised image when Blender's own denoiser ran), `Denoising Albedo`, `Denoising Normal`
/// before `Normal`, and `Depth`.
pub fn aliases(canonical: &str) -> &'static [&'static str] {
    match canonical {
        "R" => &[
            "color.R",
            "default.R",
            "rgb.R",
            "beauty.R",
            "RGBA.R",
            "Ci.R",
            "Noisy Image.R",
            "Combined.R",
        ],
        "G" => &[
            "color.G",
            "default.G",
            "rgb.G",
            "beauty.G",
            "RGBA.G",
            "Ci.G",
            "Noisy Image.G",
            "Combined.G",
        ],
        "B" => &[
            "color.B",
            "default.B",
            "rgb.B",
            "beauty.B",
            "RGBA.B",
            "Ci.B",
            "Noisy Image.B",
            "Combined.B",
        ],
        "albedo.R" => &["Denoising Albedo.R"],
        "albedo.G" => &["Denoising Albedo.G"],
        "albedo.B" => &["Denoising Albedo.B"],
        "normal.X" => &["normal.R", "N.X", "sh_normal.X", "sh_normal.R", "Denoising Normal.X", "Normal.X"],
        "normal.Y" => &["normal.G", "N.Y", "sh_normal.Y", "sh_normal.G", "Denoising Normal.Y", "Normal.Y"],
        "normal.Z" => &["normal.B", "N.Z", "sh_normal.Z", "sh_normal.B", "Denoising Normal.Z", "Normal.Z"],
        "depth.Z" => &["depth.R", "depth.Y", "depth", "Z", "depth.V", "Depth.Z"],
        _ => &[],
    }
}

/// Blender's colour passes, by which [`render_layer`] finds a render layer.
const LAYER_COLOUR_PASSES: [&str; 2] = ["Noisy Image.R", "Combined.R"];

/// The render layer whose prefix to take off the channel names of a Blender multilayer EXR
/// (`ViewLayer.Combined.R`, `ViewLayer.Depth.Z`), found by its colour pass: `None` when the
/// file has a colour channel of its own (`R` or an alias) or no layer with a colour pass, an
/// error naming the layers when several have one.
pub fn render_layer<'a>(names: impl IntoIterator<Item = &'a str> + Clone) -> Result<Option<String>, Vec<String>> {
    let has = |n: &str| names.clone().into_iter().any(|m| m == n);
    if has("R") || aliases("R").iter().any(|a| has(a)) {
        return Ok(None);
    }
    let mut layers: Vec<String> = names
        .into_iter()
        .filter_map(|n| {
            LAYER_COLOUR_PASSES
                .iter()
                .find_map(|pass| n.strip_suffix(pass).and_then(|p| p.strip_suffix('.')))
        })
        .map(str::to_string)
        .collect();
    layers.sort();
    layers.dedup();
    match layers.len() {
        0 => Ok(None),
        1 => Ok(layers.pop()),
        _ => Err(layers),
    }
}
