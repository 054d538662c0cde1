//! Topology of the decomposition tree (supplemental §1): a complete full binary tree with K
//! leaves and K-1 decomposition modules, depth D = ceil(log2 K) + 1 levels.
//!
//! Nodes use heap numbering: the root is 1, node i has children 2i and 2i+1, so internal
//! nodes are 1..K-1 and leaves are K..2K-1. At depth d the node with heap number i is the
//! supplemental's l-th node, l = i - 2^d + 1, and its parent is the floor((l+1)/2)-th node at
//! depth d-1, which is heap number floor(i/2) — equation (1)'s indexing.

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topology {
    pub k: usize,
}

impl Topology {
    pub fn new(k: usize) -> Topology {
        assert!(k >= 1);
        Topology { k }
    }
    /// Heap numbers of the decomposition modules, root first.
    pub fn internal(&self) -> std::ops::Range<usize> {
        1..self.k
    }
    /// Heap numbers of the leaves (components), in heap order.
    pub fn leaves(&self) -> std::ops::Range<usize> {
        self.k..2 * self.k
    }
    pub fn modules(&self) -> usize {
        self.k - 1
    }
    /// Depth of a node (root 0).
    pub fn depth(&self, i: usize) -> usize {
        (usize::BITS - 1 - i.leading_zeros()) as usize
    }
    pub fn parent(&self, i: usize) -> Option<usize> {
        (i > 1).then_some(i / 2)
    }
    /// The supplemental's 1-based position of a node within its depth level.
    pub fn position(&self, i: usize) -> usize {
        i - (1 << self.depth(i)) + 1
    }
    /// Number of levels D = ceil(log2 K) + 1.
    pub fn levels(&self) -> usize {
        self.leaves().map(|i| self.depth(i)).max().unwrap_or(0) + 1
    }
    /// Supplemental 2.2: when K is not a power of two, the deepest leaves' masks are scaled by 2
    /// before the variance penalty.
    pub fn penalty_scale(&self, leaf: usize) -> f32 {
        let deepest = self.levels() - 1;
        if !self.k.is_power_of_two() && self.depth(leaf) == deepest {
            2.0
        } else {
            1.0
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Hand-written tables: (K, modules, leaf depths in heap order, parents of nodes 2..2K-1).
    #[test]
    fn topology_tables() {
        let table: &[(usize, usize, &[usize], &[usize])] = &[
            (2, 1, &[1, 1], &[1, 1]),
            (3, 2, &[1, 2, 2], &[1, 1, 2, 2]),
            (4, 3, &[2, 2, 2, 2], &[1, 1, 2, 2, 3, 3]),
            (5, 4, &[2, 2, 2, 3, 3], &[1, 1, 2, 2, 3, 3, 4, 4]),
            (6, 5, &[2, 2, 3, 3, 3, 3], &[1, 1, 2, 2, 3, 3, 4, 4, 5, 5]),
        ];
        for &(k, modules, depths, parents) in table {
            let t = Topology::new(k);
            assert_eq!(t.modules(), modules, "K={k}");
            assert_eq!(t.leaves().map(|i| t.depth(i)).collect::<Vec<_>>(), depths, "K={k}");
            assert_eq!((2..2 * k).map(|i| t.parent(i).unwrap()).collect::<Vec<_>>(), parents, "K={k}");
            // D = ceil(log2 K) + 1
            assert_eq!(t.levels(), (k as f64).log2().ceil() as usize + 1, "K={k}");
            // Supplemental eq. (1): parent of the l-th node at depth d is the floor((l+1)/2)-th at d-1.
            for i in 2..2 * k {
                let p = t.parent(i).unwrap();
                assert_eq!(t.position(p), (t.position(i) + 1) / 2);
                assert_eq!(t.depth(p) + 1, t.depth(i));
            }
        }
        assert_eq!(Topology::new(3).penalty_scale(3), 1.0);
        assert_eq!(Topology::new(3).penalty_scale(4), 2.0);
        assert_eq!(Topology::new(4).penalty_scale(4), 1.0);
    }
}
