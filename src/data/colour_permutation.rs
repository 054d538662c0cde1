//! Colour-channel permutation (`train.permute_channels`): each training example's R, G and B
//! are reordered by one of the 6 permutations, drawn uniformly, in every RGB buffer of the
//! input and of its reference alike (the colour, its components and the albedo; normals and
//! depth are not colours). The built-in renderer's palette is narrow (a blue sky, warm suns,
//! the tints of a few metals): a permuted example shows the networks the same light transport
//! in other colours, so that they do not tie what they do to which channel holds which hue.
//! Open Image Denoise trains with the same augmentation (its `training/` code).
//!
//! It draws from its own random stream, so a run without it sees exactly the crops it saw
//! before it existed.

use crate::data::inputs::Render;
use crate::io::channels::Buffer;
use crate::io::frame::Frame;
use crate::rng::{hash, Rng};

/// The 6 orders of three channels.
pub const PERMUTATIONS: [[usize; 3]; 6] = [[0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]];

/// The buffers whose three channels are a colour.
pub const COLOUR_BUFFERS: [Buffer; 6] = [
    Buffer::Color,
    Buffer::Albedo,
    Buffer::Diffuse,
    Buffer::Specular,
    Buffer::Direct,
    Buffer::Indirect,
];

/// The permutation of example `i` of `step`'s batch under run seed `seed`.
pub fn draw(seed: u64, step: usize, i: usize) -> [usize; 3] {
    let mut rng = Rng::new(hash(&[seed, step as u64, i as u64, 0xC010]));
    PERMUTATIONS[rng.below(PERMUTATIONS.len())]
}

/// Reorder the channels of every colour buffer of `frame`: output channel `c` is input channel
/// `perm[c]`.
pub fn permute_frame(frame: &mut Frame, perm: [usize; 3]) {
    if perm == [0, 1, 2] {
        return;
    }
    let hw = frame.pixels();
    for b in COLOUR_BUFFERS {
        if let Some(plane) = frame.buffers.get_mut(&b) {
            let old = plane.clone();
            for (c, &src) in perm.iter().enumerate() {
                plane[c * hw..(c + 1) * hw].copy_from_slice(&old[src * hw..(src + 1) * hw]);
            }
        }
    }
}

/// The same permutation of an example's input (its pixels and every sample) and reference.
pub fn permute_example(input: &mut Render, reference: &mut Frame, perm: [usize; 3]) {
    permute_frame(&mut input.frame, perm);
    for s in input.samples.iter_mut().flatten() {
        permute_frame(s, perm);
    }
    permute_frame(reference, perm);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(hw: usize) -> Frame {
        let mut f = Frame::new(hw, 1);
        for (k, b) in [Buffer::Color, Buffer::Albedo, Buffer::Normal, Buffer::Depth]
            .into_iter()
            .enumerate()
        {
            let plane = (0..b.channels() * hw).map(|v| (100 * k + v) as f32).collect();
            f.buffers.insert(b, plane);
        }
        f
    }

    #[test]
    fn permutes_colours_and_leaves_normals_and_depth() {
        let mut f = frame(2);
        permute_frame(&mut f, [2, 0, 1]);
        // Channel c of the output is channel perm[c] of the input: B, R, G.
        assert_eq!(f.get(Buffer::Color).unwrap(), &[4.0, 5.0, 0.0, 1.0, 2.0, 3.0]);
        assert_eq!(f.get(Buffer::Albedo).unwrap(), &[104.0, 105.0, 100.0, 101.0, 102.0, 103.0]);
        assert_eq!(f.get(Buffer::Normal).unwrap(), frame(2).get(Buffer::Normal).unwrap());
        assert_eq!(f.get(Buffer::Depth).unwrap(), frame(2).get(Buffer::Depth).unwrap());
        let mut g = frame(2);
        permute_frame(&mut g, [0, 1, 2]);
        assert_eq!(g, frame(2));
    }

    #[test]
    fn every_permutation_is_drawn_and_the_draw_is_repeatable() {
        let drawn: std::collections::BTreeSet<[usize; 3]> = (0..200).map(|s| draw(1, s, 0)).collect();
        assert_eq!(drawn.len(), 6);
        assert_eq!(draw(1, 17, 3), draw(1, 17, 3));
    }
}
