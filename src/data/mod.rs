//! From frames to what the networks see: the input transform (`transform`), each method's
//! buffers and the network inputs (`inputs`), and training batches (`sampler`).

pub mod inputs;
pub mod sampler;
pub mod transform;
