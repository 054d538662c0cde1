//! From frames to what the networks see: the input transform (`transform`, with the albedo
//! convention of specular surfaces in `albedo_convention`), each method's
//! buffers and the network inputs (`inputs`), the training augmentations of the features
//! (`feature_augment`), and training batches (`sampler`).

pub mod albedo_convention;
pub mod feature_augment;
pub mod inputs;
pub mod sampler;
pub mod transform;
