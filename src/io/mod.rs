//! Files: channel names and layouts, EXR reading and writing, frames (crop, augment),
//! dataset folders, PNG previews and plots. Nothing here knows about networks.

pub mod channels;
pub mod dataset;
pub mod exr;
pub mod frame;
pub mod plot;
pub mod png;
