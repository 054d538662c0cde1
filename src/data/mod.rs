//! From frames to what the networks see: the input transform (`transform`, with the albedo
//! convention of specular surfaces in `albedo_convention`), each method's
//! buffers and the network inputs (`inputs`), the training augmentations of the features
//! (`feature_augment`) and of the colours (`colour_permutation`), and training batches (`sampler`).

pub mod albedo_convention;
pub mod colour_permutation;
pub mod feature_augment;
pub mod inputs;
pub mod sampler;
pub mod transform;
