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

use rayon::prelude::*;

use crate::forest::Neighbours;
use crate::kdtree::{KdTree, sq_dist};
use crate::span::Tasks;

/// Goals per leaf at most.
const LEAF: usize = 8;

/// Depth of the subtrees that [`NearestToGoals::insert_all`] updates in parallel (up to
/// `2^FRONTIER_DEPTH` of them).
const FRONTIER_DEPTH: u32 = 4;

/// [`NearestToGoals::insert_all`] folds the pending tips into the table once the scans of
/// them since the last fold have cost this share of the fold's estimated work (measured on
/// synthetic-0: 0.25 was slower at 1e3 nodes per arm, 1 at 1e4; docs/MODEL.md, "Session
/// 39").
const FOLD_SHARE: f64 = 0.5;

/// The most tips pending: a bound on every walk's scan.
const PENDING_MAX: usize = 4096;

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
    /// `best[i]` for the goal at tree position `i`: `(squared distance, node id)`,
    /// `(INFINITY, u32::MAX)` before any node.
    best: Vec<(f64, u32)>,
    /// Tree position of each goal.
    position: Vec<u32>,
    /// The subtrees of [`Self::insert_all`], in tree order: `(node range, goal range)`, and
    /// the nodes above them in descending pre-order (children before their parents).
    frontier: Vec<(std::ops::Range<usize>, std::ops::Range<usize>)>,
    ancestors: Vec<usize>,
    /// Nodes recorded in the table so far (not counting `pending`).
    inserted: usize,
    /// Nodes recorded after those, not yet in the table: [`Self::nearest`] scans them.
    pending: Vec<(u32, [f64; 3])>,
    /// Tips scanned since the last fold (estimated: pending tips times new nodes per batch).
    scan_work: u64,
    /// Goal distances the last fold computed per tip (all goals before the first).
    fold_evals_per_tip: f64,
}

impl NearestToGoals {
    /// An empty table over the goal positions (goal `i` at `goals[i]`).
    pub fn new(goals: &[[f64; 3]]) -> Self {
        let mut order: Vec<u32> = (0..goals.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * goals.len() / LEAF + 2);
        if !goals.is_empty() {
            build(goals, &mut order, 0, &mut nodes);
        }
        let mut position = vec![0u32; goals.len()];
        for (i, &g) in order.iter().enumerate() {
            position[g as usize] = i as u32;
        }
        let (mut frontier, mut ancestors) = (Vec::new(), Vec::new());
        if !nodes.is_empty() {
            split_frontier(&nodes, 0, nodes.len(), 0, &mut frontier, &mut ancestors);
        }
        // Parents after their children: a parent precedes its subtree in pre-order.
        ancestors.sort_unstable_by(|a, b| b.cmp(a));
        Self {
            points: order.iter().map(|&g| goals[g as usize]).collect(),
            order,
            nodes,
            best: vec![(f64::INFINITY, u32::MAX); goals.len()],
            position,
            frontier,
            ancestors,
            inserted: 0,
            pending: Vec::new(),
            scan_work: 0,
            fold_evals_per_tip: goals.len() as f64,
        }
    }

    /// The node nearest goal `goal`, as `(squared distance, id)`; `None` before any insertion.
    #[inline]
    pub fn nearest(&self, goal: usize) -> Option<(f64, u32)> {
        let at = self.position[goal] as usize;
        let mut b = self.best[at];
        for (id, tip) in &self.pending {
            let cand = (sq_dist(&self.points[at], tip), *id);
            if Neighbours::better(cand, b) {
                b = cand;
            }
        }
        (b.1 != u32::MAX).then_some(b)
    }

    /// Records node `id` with tip `tip`.
    pub fn insert(&mut self, id: u32, tip: &[f64; 3]) {
        if !self.nodes.is_empty() {
            let mut sub = Subtree {
                nodes: &mut self.nodes,
                node0: 0,
                best: &mut self.best,
                goal0: 0,
                points: &self.points,
                evals: 0,
            };
            sub.visit(0, id, tip);
        }
        self.inserted += 1;
    }

    /// Records the nodes `(id, tip)`: they join the pending tips, which [`Self::nearest`]
    /// scans, and the pending tips are folded into the table once the scans since the last
    /// fold have cost [`FOLD_SHARE`] of what folding them is estimated to cost (the goal
    /// distances the last fold computed in the leaves per tip, times the pending tips; the
    /// estimates steer only the speed), or once
    /// [`PENDING_MAX`] are pending. On a small roadmap the table is loose (every goal's
    /// nearest node is far), a tip updates most goals, and the few walks per batch scan a
    /// short list for less: at 1e3 nodes per arm folding every batch was a quarter of the
    /// run (docs/MODEL.md, "Session 39"). Which tips are pending changes no answer (the best
    /// `(distance, id)` of a set does not depend on the order it is taken in).
    ///
    /// A fold records the pending tips in order, as [`Self::insert`] one after the other would
    /// (the same table, bit for bit), with the subtrees below [`FRONTIER_DEPTH`] updated in
    /// parallel, each a task of `tasks`: every goal lives in one subtree and sees the nodes in
    /// the same order, and visiting a subtree that the sequential walk would have pruned at an
    /// ancestor changes nothing (pruning is exact, and a node's largest stored distance is
    /// always the largest of its children's). The ancestors' distances are then taken from
    /// their children.
    ///
    /// A batch at least as large as everything recorded before it meets a loose table (in a
    /// run's first batch every goal holds the start node), where nearly every tip passes the
    /// box tests of nearly every leaf: such a batch is recorded the other way round, each goal
    /// asking a kd-tree over the batch's tips for the nearest that beats its stored best
    /// ([`Subtree::query_all`]; the same answers, since the best `(distance, id)` of a
    /// set does not depend on the order it is taken in).
    pub(crate) fn insert_all(&mut self, items: &[(u32, [f64; 3])], tasks: &Tasks) {
        self.pending.extend_from_slice(items);
        // Each of the next batch's walks scans the pending tips; the batch's new nodes stand
        // in for its walks (about proportional to them).
        self.scan_work += (self.pending.len() * items.len()) as u64;
        let fold_work = self.fold_evals_per_tip * self.pending.len() as f64;
        if (self.scan_work as f64) < FOLD_SHARE * fold_work && self.pending.len() < PENDING_MAX {
            return;
        }
        self.scan_work = 0;
        let pending = std::mem::take(&mut self.pending);
        let by_goal = pending.len() >= self.inserted;
        self.insert_all_by(&pending, tasks, by_goal);
        self.pending = pending;
        self.pending.clear();
    }

    /// [`Self::insert_all`], tip by tip into the goal tree or (`by_goal`) goal by goal.
    fn insert_all_by(&mut self, items: &[(u32, [f64; 3])], tasks: &Tasks, by_goal: bool) {
        self.inserted += items.len();
        if self.nodes.is_empty() || items.is_empty() {
            return;
        }
        let mut subs = Vec::with_capacity(self.frontier.len());
        let (mut nodes, mut best) = (&mut self.nodes[..], &mut self.best[..]);
        let (mut n_at, mut g_at) = (0usize, 0usize);
        for (nr, gr) in &self.frontier {
            let (_, rest) = nodes.split_at_mut(nr.start - n_at);
            let (mine, rest) = rest.split_at_mut(nr.len());
            nodes = rest;
            n_at = nr.end;
            let (_, rest) = best.split_at_mut(gr.start - g_at);
            let (mine_b, rest) = rest.split_at_mut(gr.len());
            best = rest;
            g_at = gr.end;
            subs.push(Subtree {
                nodes: mine,
                node0: nr.start,
                best: mine_b,
                goal0: gr.start,
                points: &self.points,
                evals: 0,
            });
        }
        let tree = by_goal.then(|| tasks.time(|| KdTree::<3>::build(items.to_vec())));
        subs.par_iter_mut().with_max_len(1).for_each(|sub| {
            tasks.time(|| match &tree {
                Some(tree) => sub.query_all(tree),
                None => {
                    let root = sub.node0;
                    for (id, tip) in items {
                        sub.visit(root, *id, tip);
                    }
                }
            })
        });
        let evals: u64 = subs.iter().map(|s| s.evals).sum();
        self.fold_evals_per_tip = evals as f64 / items.len() as f64;
        for &a in &self.ancestors {
            let node = self.nodes[a];
            self.nodes[a].worst = self.nodes[a + 1]
                .worst
                .max(self.nodes[node.right as usize].worst);
        }
    }

    pub fn heap_bytes(&self) -> usize {
        self.points.capacity() * std::mem::size_of::<[f64; 3]>()
            + self.order.capacity() * 4
            + self.position.capacity() * 4
            + self.nodes.capacity() * std::mem::size_of::<Node>()
            + self.best.capacity() * std::mem::size_of::<(f64, u32)>()
            + self.pending.capacity() * std::mem::size_of::<(u32, [f64; 3])>()
    }
}

/// One subtree of the goal tree: its nodes (pre-order indices from `node0`) and its goals'
/// stored best (tree positions from `goal0`).
struct Subtree<'a> {
    nodes: &'a mut [Node],
    node0: usize,
    best: &'a mut [(f64, u32)],
    goal0: usize,
    points: &'a [[f64; 3]],
    /// Goal distances computed (the work of an insertion).
    evals: u64,
}

/// The squared distance from `tip` to a node's box, summed like [`sq_dist`].
#[inline]
fn box_off(node: &Node, tip: &[f64; 3]) -> f64 {
    let mut off = 0.0;
    for d in 0..3 {
        // Comparisons rather than `f64::max`, which also handles NaN (no coordinate is one):
        // the same value, in fewer instructions on this hot path.
        let (below, above) = (node.lo[d] - tip[d], tip[d] - node.hi[d]);
        let o = if below > above { below } else { above };
        let o = if o > 0.0 { o } else { 0.0 };
        off += o * o;
    }
    off
}

impl Subtree<'_> {
    /// Updates the goals below node `n`; returns its new largest stored distance. The box
    /// test is made before the call (most tips are pruned at the subtree roots, and a test
    /// is far cheaper than a call).
    #[inline]
    fn visit(&mut self, n: usize, id: u32, tip: &[f64; 3]) -> f64 {
        let node = &self.nodes[n - self.node0];
        if box_off(node, tip) > node.worst {
            return node.worst;
        }
        self.visit_inside(n, id, tip)
    }

    /// Every goal of the subtree takes the nearest of the tips in `tree` that beats its
    /// stored best, then the nodes' largest stored distances are recomputed, children first.
    fn query_all(&mut self, tree: &KdTree<3>) {
        self.evals += 16 * self.best.len() as u64;
        for (i, b) in self.best.iter_mut().enumerate() {
            let mut nb = Neighbours::default();
            if b.1 != u32::MAX {
                nb.items[0] = *b;
                nb.len = 1;
            }
            tree.knn_into(&self.points[self.goal0 + i], 1, &mut nb);
            if nb.len == 1 {
                *b = nb.items[0];
            }
        }
        for n in (0..self.nodes.len()).rev() {
            let node = self.nodes[n];
            let worst = if node.right == 0 {
                let mut worst = 0.0f64;
                for b in
                    &self.best[node.start as usize - self.goal0..node.end as usize - self.goal0]
                {
                    if b.0 > worst {
                        worst = b.0;
                    }
                }
                worst
            } else {
                let (a, b) = (
                    self.nodes[n + 1].worst,
                    self.nodes[node.right as usize - self.node0].worst,
                );
                if a > b { a } else { b }
            };
            self.nodes[n].worst = worst;
        }
    }

    /// [`Self::visit`] for a node whose box test passed.
    fn visit_inside(&mut self, n: usize, id: u32, tip: &[f64; 3]) -> f64 {
        let node = self.nodes[n - self.node0];
        let worst = if node.right == 0 {
            self.evals += u64::from(node.end - node.start);
            let mut worst = 0.0f64;
            for i in node.start as usize..node.end as usize {
                let b = &mut self.best[i - self.goal0];
                let cand = (sq_dist(&self.points[i], tip), id);
                if Neighbours::better(cand, *b) {
                    *b = cand;
                }
                if b.0 > worst {
                    worst = b.0;
                }
            }
            worst
        } else {
            let a = self.visit(n + 1, id, tip);
            let b = self.visit(node.right as usize, id, tip);
            if a > b { a } else { b }
        };
        self.nodes[n - self.node0].worst = worst;
        worst
    }
}

/// The subtrees at depth [`FRONTIER_DEPTH`] (or leaves above it) of the subtree of node `n`,
/// whose nodes are `n..end` in pre-order, and the nodes above them.
fn split_frontier(
    nodes: &[Node],
    n: usize,
    end: usize,
    depth: u32,
    frontier: &mut Vec<(std::ops::Range<usize>, std::ops::Range<usize>)>,
    ancestors: &mut Vec<usize>,
) {
    let node = nodes[n];
    if node.right == 0 || depth == FRONTIER_DEPTH {
        frontier.push((n..end, node.start as usize..node.end as usize));
        return;
    }
    ancestors.push(n);
    let right = node.right as usize;
    split_frontier(nodes, n + 1, right, depth + 1, frontier, ancestors);
    split_frontier(nodes, right, end, depth + 1, frontier, ancestors);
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
        // Lattices give exact ties; offsets of 5000 mm make the coordinates' rounding larger
        // than the distances', where an inexact prune would show.
        for (seed, lattice, offset, goals_n) in [
            (81u64, false, 0.0, 1usize),
            (82, true, 0.0, 7),
            (83, false, 0.0, 1353),
            (84, true, 5000.0, 40),
            (85, false, -5000.0, 300),
        ] {
            let mut rng = Stream::new(&[seed]);
            let coord = |rng: &mut Stream| {
                offset
                    + if lattice {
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
        t.insert_all(&[(1, [0.0; 3])], &Tasks::off());
        t.insert_all_by(&[(2, [0.0; 3])], &Tasks::off(), true);
        assert!(t.best.is_empty());
    }

    /// Batches of nodes recorded in parallel subtrees leave the table exactly as one insertion
    /// after another: every goal's best and every tree node's largest stored distance, on one
    /// and on three threads, goal counts from a single leaf to many subtrees, whether the
    /// batch goes tip by tip into the goal tree, goal by goal into a tree of its tips, or as
    /// [`NearestToGoals::insert_all`] chooses. Lattice points and repeated tips make exact
    /// ties, which the smaller id must win either way.
    #[test]
    fn inserting_a_batch_equals_inserting_one_by_one() {
        // Offsets of 5000 mm make the coordinates' rounding larger than the distances', where
        // an inexact prune or `f32` screen would show.
        for (seed, goals_n, threads, lattice, offset) in [
            (91u64, 1usize, 1usize, false, 0.0),
            (92, 9, 3, false, 0.0),
            (93, 700, 1, false, 0.0),
            (94, 1353, 3, false, 0.0),
            (95, 500, 3, true, 0.0),
            (96, 400, 3, false, 5000.0),
            (97, 300, 1, true, -5000.0),
        ] {
            let mut rng = Stream::new(&[seed]);
            let coord = |rng: &mut Stream, half: f64| {
                offset
                    + if lattice {
                        rng.below(6) as f64
                    } else {
                        rng.range(-half, half)
                    }
            };
            let goals: Vec<[f64; 3]> = (0..goals_n)
                .map(|_| {
                    [
                        coord(&mut rng, 20.0),
                        coord(&mut rng, 20.0),
                        coord(&mut rng, 5.0),
                    ]
                })
                .collect();
            let mut one = NearestToGoals::new(&goals);
            // Tip by tip, goal by goal, and as `insert_all` chooses.
            let mut batched = [one.clone(), one.clone(), one.clone()];
            assert!(one.frontier.len() <= 1 << FRONTIER_DEPTH);
            let covered: usize = one.frontier.iter().map(|(_, g)| g.len()).sum();
            assert_eq!(covered, goals_n, "the subtrees hold every goal once");
            let pool = crate::thread_pool(threads).unwrap();
            let mut next = 0u32;
            let mut folds = 0;
            for batch in 0..40 {
                // The first batch meets an empty table; later ones are both smaller and larger
                // than what came before.
                let size = [300usize, 1, 7, 64][batch % 4];
                let mut items: Vec<(u32, [f64; 3])> = Vec::with_capacity(size);
                for i in 0..size {
                    next += 1;
                    let id = if i % 3 == 0 { 1_000_000 - next } else { next };
                    let t = if i % 5 == 0 {
                        goals[rng.below(goals_n as u64) as usize]
                    } else if i % 11 == 10 {
                        items[i - 1].1
                    } else {
                        [
                            coord(&mut rng, 25.0),
                            coord(&mut rng, 25.0),
                            coord(&mut rng, 6.0),
                        ]
                    };
                    items.push((id, t));
                }
                for (id, t) in &items {
                    one.insert(*id, t);
                }
                pool.install(|| {
                    let [by_tip, by_goal, chosen] = &mut batched;
                    by_tip.insert_all_by(&items, &Tasks::off(), false);
                    by_goal.insert_all_by(&items, &Tasks::off(), true);
                    chosen.insert_all(&items, &Tasks::off());
                });
                for (way, all) in batched.iter().enumerate() {
                    for g in 0..goals_n {
                        assert_eq!(
                            one.nearest(g),
                            all.nearest(g),
                            "seed {seed} batch {batch} way {way} goal {g}"
                        );
                    }
                    // (Tips pending are not in the tree yet.)
                    if !all.pending.is_empty() {
                        continue;
                    }
                    for (a, b) in one.nodes.iter().zip(&all.nodes) {
                        assert_eq!(
                            a.worst.to_bits(),
                            b.worst.to_bits(),
                            "seed {seed} batch {batch} way {way}"
                        );
                    }
                }
                folds += usize::from(batched[2].pending.is_empty());
            }
            assert!(
                folds > 1,
                "seed {seed}: the pending tips were folded {folds} times"
            );
        }
    }

    /// The pending tips are scanned until scanning them has cost half of folding them: on a
    /// loose table (tips far from every goal, so each updates most of them) a few small
    /// batches stay pending, and once the table holds nearby tips it is folded every batch.
    #[test]
    fn pending_tips_wait_while_the_table_is_loose() {
        let goals: Vec<[f64; 3]> = (0..500)
            .map(|i| {
                [
                    f64::from(i % 10),
                    f64::from(i / 10 % 10),
                    f64::from(i / 100),
                ]
            })
            .collect();
        let mut table = NearestToGoals::new(&goals);
        table.insert(0, &[1000.0, 0.0, 0.0]);
        let far = |k: u32| (k, [900.0 - f64::from(k), 0.0, 0.0]);
        // The first fold's estimate is every goal per tip: ten tips per batch wait.
        table.insert_all(&(1..=10).map(far).collect::<Vec<_>>(), &Tasks::off());
        assert_eq!(table.pending.len(), 10);
        for g in [0, 250, 499] {
            assert_eq!(table.nearest(g).unwrap().1, 10, "goal {g}");
        }
        let mut batches = 1;
        while !table.pending.is_empty() {
            let k = 10 * batches;
            table.insert_all(
                &(k + 1..=k + 10).map(far).collect::<Vec<_>>(),
                &Tasks::off(),
            );
            batches += 1;
            assert!(batches < 100, "never folded");
        }
        assert!(batches > 2, "folded after {batches} batches");
        // Tips among the goals: each improves a few goals only, so folds follow at once.
        let near = |k: u32| (k, [f64::from(k % 10), 4.5, 2.0]);
        for b in 0..5u32 {
            let k = 10_000 + 10 * b;
            table.insert_all(&(k..k + 10).map(near).collect::<Vec<_>>(), &Tasks::off());
        }
        assert!(table.pending.len() < 50, "{} pending", table.pending.len());
    }
}
