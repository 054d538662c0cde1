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
/// after the canonical name.
pub fn aliases(canonical: &str) -> &'static [&'static str] {
    match canonical {
        "R" => &["color.R", "default.R", "rgb.R", "beauty.R"],
        "G" => &["color.G", "default.G", "rgb.G", "beauty.G"],
        "B" => &["color.B", "default.B", "rgb.B", "beauty.B"],
        "normal.X" => &["normal.R", "N.X", "sh_normal.X", "sh_normal.R"],
        "normal.Y" => &["normal.G", "N.Y", "sh_normal.Y", "sh_normal.G"],
        "normal.Z" => &["normal.B", "N.Z", "sh_normal.Z", "sh_normal.B"],
        "depth.Z" => &["depth.R", "depth.Y", "depth", "Z", "depth.V"],
        _ => &[],
    }
}
