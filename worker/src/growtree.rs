//! The configuration embedding's neighbour index: a kd-tree that grows in place.
//!
//! The Bentley-Saxe forest ([`crate::forest`]) rebuilds every point about four to five times
//! as trees of similar size merge, and its rebuilds were 10-15% of a run's instructions at
//! 1e5 nodes per arm (callgrind, `docs/MODEL.md`, "Session 29"). This tree never rebuilds in
//! normal use: points go down to a bucket of at most [`LEAF`] points, and a full bucket splits
//! at the median of its dimension of largest spread, ordered by `(coordinate, id)` as the
//! static tree orders its splits. That order is total, so a bucket of identical points still
//! splits (by id), which is where kiddo's mutable tree fails ("cannot split leaf") on the
//! duplicates that clamped joint limits produce.
//!
//! Every node keeps the tight bounding box of its points (extended on each insertion) and its
//! split plane; a point goes left exactly when its coordinate is below the plane, so left
//! points lie at or below it and right points at or above it. Queries are those of the static
//! [`crate::kdtree::KdTree`] (depth first, nearer child first, the far child pruned by its
//! plane and then its box, leaves screened in `f32` with the same leaf functions), so the
//! answers are exact: the `k` best `(squared distance, id)` pairs of a linear scan.
//!
//! The shape depends on the insertion order, which the planner fixes (sample order), and no
//! answer depends on the shape. Points that arrive sorted along one axis would grow a path of
//! buckets; a path deeper than [`max_depth`] rebuilds the whole tree balanced, so depth and
//! query cost stay logarithmic whatever the order.

use std::time::Instant;

use crate::forest::Neighbours;
use crate::kdtree::{IS_LEAF, LEAF, Query, Screen, box_dist, count_leaf, knn_leaf};

/// One node: an inner node's split and children, or a leaf's bucket.
#[derive(Clone, Copy, Debug)]
struct Node {
    /// Split dimension, or [`IS_LEAF`].
    dim: u32,
    /// Inner: the left child (coordinates at or below `split`). Leaf: its bucket.
    a: u32,
    /// Inner: the right child (coordinates at or above `split`).
    b: u32,
    split: f64,
}

impl Node {
    fn leaf(bucket: usize) -> Self {
        Self {
            dim: IS_LEAF,
            a: bucket as u32,
            b: 0,
            split: 0.0,
        }
    }
}

/// Up to [`LEAF`] points and their `f32` columns (for the screen of the leaf functions).
#[derive(Clone, Debug)]
struct Bucket<const K: usize> {
    len: usize,
    entries: [(u32, [f64; K]); LEAF],
    lanes: [[f32; LEAF]; K],
}

impl<const K: usize> Bucket<K> {
    fn new(entries: &[(u32, [f64; K])]) -> Self {
        let mut b = Self {
            len: 0,
            entries: [(0, [0.0; K]); LEAF],
            lanes: [[0.0; LEAF]; K],
        };
        for &(id, p) in entries {
            b.push(id, p);
        }
        b
    }

    #[inline]
    fn push(&mut self, id: u32, p: [f64; K]) {
        let i = self.len;
        self.entries[i] = (id, p);
        for (col, &x) in self.lanes.iter_mut().zip(&p) {
            col[i] = x as f32;
        }
        self.len += 1;
    }

    #[inline]
    fn points(&self) -> &[(u32, [f64; K])] {
        &self.entries[..self.len]
    }
}

/// Buckets per chunk of [`Buckets`].
const CHUNK: usize = 256;

/// The buckets, in fixed chunks: a bucket is 3.3 KB in 8D, and one doubling `Vec` of them would
/// hold up to twice a large roadmap's buckets (a 1e6-node roadmap has ~45,000), while a chunk
/// allocates once per ~4,000 points and wastes at most one chunk.
#[derive(Clone, Debug, Default)]
struct Buckets<const K: usize> {
    chunks: Vec<Vec<Bucket<K>>>,
    len: usize,
}

impl<const K: usize> Buckets<K> {
    fn push(&mut self, b: Bucket<K>) -> usize {
        if self.len.is_multiple_of(CHUNK) {
            self.chunks.push(Vec::with_capacity(CHUNK));
        }
        self.chunks.last_mut().expect("a chunk").push(b);
        self.len += 1;
        self.len - 1
    }

    #[inline]
    fn get(&self, i: usize) -> &Bucket<K> {
        &self.chunks[i / CHUNK][i % CHUNK]
    }

    #[inline]
    fn get_mut(&mut self, i: usize) -> &mut Bucket<K> {
        &mut self.chunks[i / CHUNK][i % CHUNK]
    }

    fn iter(&self) -> impl Iterator<Item = &Bucket<K>> {
        self.chunks.iter().flatten()
    }

    fn heap_bytes(&self) -> usize {
        self.chunks.capacity() * std::mem::size_of::<Vec<Bucket<K>>>()
            + self
                .chunks
                .iter()
                .map(|c| c.capacity() * std::mem::size_of::<Bucket<K>>())
                .sum::<usize>()
    }
}

/// A kd-tree with bucket leaves that grows by insertion (see the module docs).
#[derive(Clone, Debug)]
pub struct GrowTree<const K: usize> {
    nodes: Vec<Node>,
    /// `boxes[n]`: the smallest and largest coordinates of node `n`'s points.
    boxes: Vec<[[f64; K]; 2]>,
    buckets: Buckets<K>,
    len: usize,
    /// The largest coordinate magnitude, for the screen's error bound.
    max_abs: f64,
    /// How many times a too deep path rebuilt the tree (for tests and diagnostics).
    rebuilds: u32,
}

impl<const K: usize> Default for GrowTree<K> {
    fn default() -> Self {
        Self::new()
    }
}

/// The deepest path (in inner nodes) that an insertion may leave before the tree is rebuilt
/// balanced: twice the depth of a balanced tree of half-full buckets, plus a margin for the
/// first few hundred points.
pub fn max_depth(len: usize) -> usize {
    let buckets = len / (LEAF / 2) + 1;
    2 * (usize::BITS - buckets.leading_zeros()) as usize + 16
}

/// The tight bounding box of `e` (not empty).
fn bounds<const K: usize>(e: &[(u32, [f64; K])]) -> [[f64; K]; 2] {
    let mut lo = [f64::INFINITY; K];
    let mut hi = [f64::NEG_INFINITY; K];
    for (_, p) in e {
        for d in 0..K {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    [lo, hi]
}

/// The dimension of largest spread (the first among equals), as the static tree picks it.
fn widest<const K: usize>(b: &[[f64; K]; 2]) -> usize {
    let mut dim = 0;
    for d in 1..K {
        if b[1][d] - b[0][d] > b[1][dim] - b[0][dim] {
            dim = d;
        }
    }
    dim
}

/// Points with their ids.
type Entries<const K: usize> = [(u32, [f64; K])];

/// Splits `e` at its median along `dim` in `(coordinate, id)` order: the halves and the
/// split coordinate (left coordinates at or below it, right ones at or above it).
fn halve<const K: usize>(
    e: &mut Entries<K>,
    dim: usize,
) -> (&mut Entries<K>, &mut Entries<K>, f64) {
    let mid = e.len() / 2;
    e.select_nth_unstable_by(mid, |a, b| {
        a.1[dim].total_cmp(&b.1[dim]).then(a.0.cmp(&b.0))
    });
    let split = e[mid].1[dim];
    let (l, r) = e.split_at_mut(mid);
    (l, r, split)
}

impl<const K: usize> GrowTree<K> {
    pub fn new() -> Self {
        Self {
            nodes: Vec::new(),
            boxes: Vec::new(),
            buckets: Buckets::default(),
            len: 0,
            max_abs: 0.0,
            rebuilds: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// How many times a too deep path rebuilt the tree.
    pub fn rebuilds(&self) -> u32 {
        self.rebuilds
    }

    /// The deepest path from the root to a bucket, in inner nodes.
    pub fn depth(&self) -> usize {
        fn rec(nodes: &[Node], n: usize) -> usize {
            let node = nodes[n];
            if node.dim == IS_LEAF {
                0
            } else {
                1 + rec(nodes, node.a as usize).max(rec(nodes, node.b as usize))
            }
        }
        if self.nodes.is_empty() {
            0
        } else {
            rec(&self.nodes, 0)
        }
    }

    /// Heap bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.nodes.capacity() * std::mem::size_of::<Node>()
            + self.boxes.capacity() * std::mem::size_of::<[[f64; K]; 2]>()
            + self.buckets.heap_bytes()
    }

    /// Adds points in order; ids must be unique and coordinates finite. Returns the time it
    /// took (ns): the insertion is serial, so that is also its critical path (the planner's
    /// work-and-span measurement, [`crate::span`]).
    pub fn insert(&mut self, entries: &[(u32, [f64; K])]) -> u64 {
        let start = Instant::now();
        for &(id, p) in entries {
            self.insert_one(id, p);
        }
        start.elapsed().as_nanos() as u64
    }

    fn insert_one(&mut self, id: u32, p: [f64; K]) {
        assert!(
            p.iter().all(|x| x.is_finite()),
            "non-finite point {p:?} (id {id})"
        );
        for x in &p {
            self.max_abs = self.max_abs.max(x.abs());
        }
        self.len += 1;
        if self.nodes.is_empty() {
            let bucket = self.buckets.push(Bucket::new(&[(id, p)]));
            self.nodes.push(Node::leaf(bucket));
            self.boxes.push([p, p]);
            return;
        }
        let (mut n, mut depth) = (0usize, 0usize);
        loop {
            let b = &mut self.boxes[n];
            // (Compare-and-select rather than `f64::min`/`max`, whose NaN handling costs
            // three instructions each: the points are finite.)
            for d in 0..K {
                if p[d] < b[0][d] {
                    b[0][d] = p[d];
                }
                if p[d] > b[1][d] {
                    b[1][d] = p[d];
                }
            }
            let node = self.nodes[n];
            if node.dim == IS_LEAF {
                break;
            }
            n = if p[node.dim as usize] < node.split {
                node.a
            } else {
                node.b
            } as usize;
            depth += 1;
        }
        let bucket = self.buckets.get_mut(self.nodes[n].a as usize);
        if bucket.len < LEAF {
            bucket.push(id, p);
            return;
        }
        self.split_bucket(n, id, p);
        if depth + 1 > max_depth(self.len) {
            self.rebuild();
        }
    }

    /// Splits the full bucket of leaf `n` with the new point `(id, p)` (already in `n`'s box).
    fn split_bucket(&mut self, n: usize, id: u32, p: [f64; K]) {
        let bucket = self.nodes[n].a as usize;
        let mut e = [(0u32, [0.0; K]); LEAF + 1];
        e[..LEAF].copy_from_slice(self.buckets.get(bucket).points());
        e[LEAF] = (id, p);
        // The box is tight, so it is these points' box.
        let dim = widest(&self.boxes[n]);
        let (l, r, split) = halve(&mut e, dim);
        // The left half refills the bucket (its lanes past the new length are padding).
        let left = self.buckets.get_mut(bucket);
        left.len = 0;
        for &(id, p) in l.iter() {
            left.push(id, p);
        }
        let right_bucket = self.buckets.push(Bucket::new(r));
        let first = self.nodes.len();
        self.nodes.push(Node::leaf(bucket));
        self.boxes.push(bounds(l));
        self.nodes.push(Node::leaf(right_bucket));
        self.boxes.push(bounds(r));
        self.nodes[n] = Node {
            dim: dim as u32,
            a: first as u32,
            b: first as u32 + 1,
            split,
        };
    }

    /// Rebuilds the tree balanced over its points (median splits down to full buckets).
    fn rebuild(&mut self) {
        let mut all: Vec<(u32, [f64; K])> = Vec::with_capacity(self.len);
        for b in self.buckets.iter() {
            all.extend_from_slice(b.points());
        }
        self.nodes.clear();
        self.boxes.clear();
        self.buckets = Buckets::default();
        self.build(&mut all);
        self.rebuilds += 1;
    }

    /// Builds the subtree over `e` (not empty); returns its node.
    fn build(&mut self, e: &mut [(u32, [f64; K])]) -> u32 {
        let me = self.nodes.len();
        let b = bounds(e);
        self.boxes.push(b);
        if e.len() <= LEAF {
            let bucket = self.buckets.push(Bucket::new(e));
            self.nodes.push(Node::leaf(bucket));
            return me as u32;
        }
        self.nodes.push(Node::leaf(0));
        let dim = widest(&b);
        let (l, r, split) = halve(e, dim);
        let a = self.build(l);
        let b = self.build(r);
        self.nodes[me] = Node {
            dim: dim as u32,
            a,
            b,
            split,
        };
        me as u32
    }

    /// The `k` nearest points to `q` (ascending by distance, then id, exactly as a linear scan
    /// orders them), merged into `out`, which the caller clears.
    #[inline]
    pub fn knn_into(&self, q: &[f64; K], k: usize, out: &mut Neighbours) {
        if self.nodes.is_empty() || box_dist(q, &self.boxes[0]) > out.worst(k) {
            return;
        }
        self.search(0, &Query::new(q, self.max_abs), k, out);
    }

    /// The `k` nearest points to `q`, written to `out`.
    #[inline]
    pub fn nearest_n(&self, q: &[f64; K], k: usize, out: &mut Neighbours) {
        out.len = 0;
        self.knn_into(q, k, out);
    }

    fn search(&self, n: usize, query: &Query<'_, K>, k: usize, nb: &mut Neighbours) {
        let node = self.nodes[n];
        if node.dim == IS_LEAF {
            let b = self.buckets.get(node.a as usize);
            knn_leaf(b.points(), &b.lanes, query, k, nb);
            return;
        }
        let q = query.point();
        let diff = q[node.dim as usize] - node.split;
        let (near, far) = if diff < 0.0 {
            (node.a, node.b)
        } else {
            (node.b, node.a)
        };
        // As in the static tree: the near child without a box test, the far one only when
        // its plane and then its box are within the current k-th distance.
        self.search(near as usize, query, k, nb);
        let worst = nb.worst(k);
        if diff * diff <= worst && box_dist(q, &self.boxes[far as usize]) <= worst {
            self.search(far as usize, query, k, nb);
        }
    }

    /// How many points have a `(distance, id)` to `q` better than `key`, counted up to `cap`
    /// (see [`crate::kdtree::KdTree::count_better`]).
    pub fn count_better(&self, q: &[f64; K], key: (f64, u32), cap: usize) -> usize {
        let mut count = 0;
        if !self.nodes.is_empty() && cap > 0 && box_dist(q, &self.boxes[0]) <= key.0 {
            let screen = Screen::new(q, key, self.max_abs);
            self.count_rec(0, q, key, &screen, cap, &mut count);
        }
        count.min(cap)
    }

    fn count_rec(
        &self,
        n: usize,
        q: &[f64; K],
        key: (f64, u32),
        screen: &Screen<K>,
        cap: usize,
        count: &mut usize,
    ) {
        let node = self.nodes[n];
        if node.dim == IS_LEAF {
            let b = self.buckets.get(node.a as usize);
            count_leaf(b.points(), &b.lanes, q, key, screen, cap, count);
            return;
        }
        let diff = q[node.dim as usize] - node.split;
        let (near, far) = if diff < 0.0 {
            (node.a, node.b)
        } else {
            (node.b, node.a)
        };
        self.count_rec(near as usize, q, key, screen, cap, count);
        if *count < cap && diff * diff <= key.0 && box_dist(q, &self.boxes[far as usize]) <= key.0 {
            self.count_rec(far as usize, q, key, screen, cap, count);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::forest::tests::{clamped_points, query_point};
    use crate::kdtree::{linear, sq_dist};
    use dexopt_common::rng::Stream;

    /// The tree's answers are a linear scan's, and `count_better` counts as a linear scan.
    fn assert_exact(t: &GrowTree<8>, all: &[(u32, [f64; 8])], q: &[f64; 8], ctx: &str) {
        for k in [1usize, 5, 36, 64] {
            let mut nb = Neighbours::default();
            t.nearest_n(q, k, &mut nb);
            let want = linear(all, q, k);
            assert_eq!(nb.as_slice(), &want[..], "{ctx} k {k}");
            // A key at, just before and just after the k-th answer.
            let kth = want[want.len() - 1];
            for key in [kth, (kth.0, 0), (kth.0, u32::MAX), (kth.0 * 0.999, kth.1)] {
                for cap in [1usize, k, 64] {
                    let truth = all
                        .iter()
                        .filter(|(id, p)| Neighbours::better((sq_dist(q, p), *id), key))
                        .count()
                        .min(cap);
                    assert_eq!(
                        t.count_better(q, key, cap),
                        truth,
                        "{ctx} k {k} key {key:?} cap {cap}"
                    );
                }
            }
        }
    }

    #[test]
    fn knn_equals_a_linear_scan_with_duplicates_and_clamping() {
        let seed = 91u64;
        let mut rng = Stream::new(&[seed]);
        let mut t = GrowTree::<8>::new();
        let mut all = Vec::new();
        for batch in 0..30 {
            let count = 1 + rng.below(300) as usize;
            let pts = clamped_points::<8>(&mut rng, count, all.len() as u32);
            t.insert(&pts);
            all.extend_from_slice(&pts);
            assert_eq!(t.len(), all.len());
            for j in 0..20 {
                let q = query_point(&mut rng, &all, j % 4 == 0);
                assert_exact(
                    &t,
                    &all,
                    &q,
                    &format!("seed {seed} batch {batch} query {j}"),
                );
            }
        }
        assert!(t.depth() <= max_depth(t.len()), "depth {}", t.depth());
    }

    #[test]
    fn identical_points_split_by_id() {
        let mut t = GrowTree::<8>::new();
        let all: Vec<(u32, [f64; 8])> = (0..500u32).map(|i| (i, [3.0; 8])).collect();
        t.insert(&all);
        for q in [[3.0; 8], [0.0; 8], [3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 3.0, 4.0]] {
            assert_exact(&t, &all, &q, "identical points");
        }
    }

    #[test]
    fn sorted_insertions_rebuild_and_stay_shallow() {
        let mut rng = Stream::new(&[92]);
        let mut t = GrowTree::<8>::new();
        // Sorted along one axis, tiny spread elsewhere: every point lands in the last
        // bucket, which without rebuilds would grow a path of one bucket per 16 points.
        let all: Vec<(u32, [f64; 8])> = (0..20_000u32)
            .map(|i| {
                let mut p = [0.0; 8];
                p[0] = f64::from(i) * 0.01;
                for c in &mut p[1..] {
                    *c = rng.range(0.0, 1e-3);
                }
                (i, p)
            })
            .collect();
        for chunk in all.chunks(256) {
            t.insert(chunk);
            assert!(
                t.depth() <= max_depth(t.len()),
                "depth {} at {}",
                t.depth(),
                t.len()
            );
        }
        assert!(t.rebuilds() > 0, "the path never grew too deep");
        for j in 0..40 {
            let q = if j % 2 == 0 {
                all[rng.below(all.len() as u64) as usize].1
            } else {
                [rng.range(-1.0, 201.0), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
            };
            assert_exact(&t, &all, &q, &format!("seed 92 query {j}"));
        }
    }

    #[test]
    fn empty_and_tiny_trees() {
        let t = GrowTree::<8>::new();
        let mut nb = Neighbours::default();
        t.nearest_n(&[0.0; 8], 3, &mut nb);
        assert_eq!(nb.len, 0);
        assert_eq!(t.count_better(&[0.0; 8], (1.0, 0), 5), 0);
        let mut t = GrowTree::<8>::new();
        let all = [(7u32, [1.0; 8])];
        t.insert(&all);
        assert_exact(&t, &all, &[0.5; 8], "one point");
    }
}
