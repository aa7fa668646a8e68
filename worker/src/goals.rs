//! For every goal voxel, the roadmap node whose tip is nearest it, kept up to date as nodes
//! arrive.
//!
//! A goal-directed walk starts from the node nearest its goal, and the goals are a fixed, small
//! set (about a thousand voxel centres) while the roadmap grows to a million nodes. So instead
//! of a kd-forest over the nodes' tips, rebuilt as it grows (Bentley-Saxe, every tip copied
//! into about `log2(n / 128)` trees), the answer for every goal is stored and each new node
//! updates the goals it is nearer to. The goals sit in a static tree whose nodes know the
//! largest stored distance below them; a new tip visits a subtree only if the distance to its
//! bounding box is below that largest distance, so once the roadmap covers the goals a node
//! touches only the few goals around its tip.
//!
//! The answer is exactly the forest's: the best `(squared distance, id)` over every inserted
//! node, the distance summed by [`sq_dist`] from the goal to the tip (the same bits), ties
//! to the smaller id. Pruning is exact: a box distance never exceeds the computed distance of
//! a goal inside (per-dimension offsets no larger than the goal's own, summed in the same
//! order; rounded arithmetic is monotone), so a pruned subtree holds no goal the tip would
//! improve.

use crate::forest::Neighbours;
use crate::kdtree::sq_dist;

/// Goals per leaf at most.
const LEAF: usize = 8;

#[derive(Clone, Copy, Debug)]
struct Node {
    /// The bounding box of the node's goals.
    lo: [f64; 3],
    hi: [f64; 3],
    /// Goals `start..end` of [`NearestToGoals::order`]; children for an inner node.
    start: u32,
    end: u32,
    /// Index of the right child (the left child follows its parent); 0 for a leaf.
    right: u32,
    /// The largest stored squared distance among the node's goals.
    worst: f64,
}

/// The nearest inserted tip of every goal.
#[derive(Clone, Debug)]
pub struct NearestToGoals {
    /// Goal positions, in tree order.
    points: Vec<[f64; 3]>,
    /// Goal ids, in tree order.
    order: Vec<u32>,
    nodes: Vec<Node>,
    /// `best[goal]`: `(squared distance, node id)`, `(INFINITY, u32::MAX)` before any node.
    best: Vec<(f64, u32)>,
}

impl NearestToGoals {
    /// An empty table over the goal positions (goal `i` at `goals[i]`).
    pub fn new(goals: &[[f64; 3]]) -> Self {
        let mut order: Vec<u32> = (0..goals.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * goals.len() / LEAF + 2);
        if !goals.is_empty() {
            build(goals, &mut order, 0, &mut nodes);
        }
        Self {
            points: order.iter().map(|&g| goals[g as usize]).collect(),
            order,
            nodes,
            best: vec![(f64::INFINITY, u32::MAX); goals.len()],
        }
    }

    /// The node nearest goal `goal`, as `(squared distance, id)`; `None` before any insertion.
    #[inline]
    pub fn nearest(&self, goal: usize) -> Option<(f64, u32)> {
        let b = self.best[goal];
        (b.1 != u32::MAX).then_some(b)
    }

    /// Records node `id` with tip `tip`.
    pub fn insert(&mut self, id: u32, tip: &[f64; 3]) {
        if !self.nodes.is_empty() {
            self.visit(0, id, tip);
        }
    }

    /// Updates the goals below node `n`; returns its new largest stored distance.
    fn visit(&mut self, n: usize, id: u32, tip: &[f64; 3]) -> f64 {
        let node = self.nodes[n];
        let mut off = 0.0;
        for d in 0..3 {
            let o = (node.lo[d] - tip[d]).max(tip[d] - node.hi[d]).max(0.0);
            off += o * o;
        }
        if off > node.worst {
            return node.worst;
        }
        let worst = if node.right == 0 {
            let mut worst = 0.0f64;
            for i in node.start as usize..node.end as usize {
                let g = self.order[i] as usize;
                let cand = (sq_dist(&self.points[i], tip), id);
                if Neighbours::better(cand, self.best[g]) {
                    self.best[g] = cand;
                }
                worst = worst.max(self.best[g].0);
            }
            worst
        } else {
            let a = self.visit(n + 1, id, tip);
            let b = self.visit(node.right as usize, id, tip);
            a.max(b)
        };
        self.nodes[n].worst = worst;
        worst
    }

    pub fn heap_bytes(&self) -> usize {
        self.points.capacity() * std::mem::size_of::<[f64; 3]>()
            + self.order.capacity() * 4
            + self.nodes.capacity() * std::mem::size_of::<Node>()
            + self.best.capacity() * std::mem::size_of::<(f64, u32)>()
    }
}

/// Builds the subtree over `order[..]` (positions `offset..` of the tree order) in pre-order.
fn build(goals: &[[f64; 3]], order: &mut [u32], offset: usize, nodes: &mut Vec<Node>) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for &g in order.iter() {
        for d in 0..3 {
            lo[d] = lo[d].min(goals[g as usize][d]);
            hi[d] = hi[d].max(goals[g as usize][d]);
        }
    }
    let me = nodes.len();
    nodes.push(Node {
        lo,
        hi,
        start: offset as u32,
        end: (offset + order.len()) as u32,
        right: 0,
        worst: f64::INFINITY,
    });
    if order.len() <= LEAF {
        return;
    }
    let mut dim = 0;
    for d in 1..3 {
        if hi[d] - lo[d] > hi[dim] - lo[dim] {
            dim = d;
        }
    }
    let mid = order.len() / 2;
    order.select_nth_unstable_by(mid, |&a, &b| {
        goals[a as usize][dim]
            .total_cmp(&goals[b as usize][dim])
            .then(a.cmp(&b))
    });
    let (l, r) = order.split_at_mut(mid);
    build(goals, l, offset, nodes);
    nodes[me].right = nodes.len() as u32;
    build(goals, r, offset + mid, nodes);
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::rng::Stream;

    /// The oracle: the best `(distance, id)` over every inserted tip, by a linear scan.
    fn linear(tips: &[(u32, [f64; 3])], g: &[f64; 3]) -> Option<(f64, u32)> {
        tips.iter()
            .map(|(id, t)| (sq_dist(g, t), *id))
            .reduce(|a, b| if Neighbours::better(b, a) { b } else { a })
    }

    #[test]
    fn every_goal_holds_the_nearest_tip_of_a_linear_scan() {
        for (seed, lattice, goals_n) in [(81u64, false, 1usize), (82, true, 7), (83, false, 1353)] {
            let mut rng = Stream::new(&[seed]);
            let coord = |rng: &mut Stream| {
                if lattice {
                    rng.below(4) as f64
                } else {
                    rng.range(-20.0, 20.0)
                }
            };
            let goals: Vec<[f64; 3]> = (0..goals_n)
                .map(|_| [coord(&mut rng), coord(&mut rng), coord(&mut rng)])
                .collect();
            let mut table = NearestToGoals::new(&goals);
            assert!(table.nearest(0).is_none());
            let mut tips = Vec::new();
            // Ids out of order too: ties must go to the smaller id whatever the order.
            for i in 0..3000u32 {
                let id = if i % 5 == 0 { 100_000 - i } else { i };
                let t = if i % 7 == 0 {
                    goals[rng.below(goals_n as u64) as usize]
                } else {
                    [coord(&mut rng), coord(&mut rng), coord(&mut rng)]
                };
                table.insert(id, &t);
                tips.push((id, t));
                if i % 97 == 0 || i < 20 {
                    for (g, p) in goals.iter().enumerate() {
                        assert_eq!(table.nearest(g), linear(&tips, p), "seed {seed} goal {g}");
                    }
                }
            }
        }
    }

    #[test]
    fn no_goals_is_an_empty_table() {
        let mut t = NearestToGoals::new(&[]);
        t.insert(0, &[0.0; 3]);
        assert!(t.best.is_empty() && t.nodes.is_empty());
    }
}
