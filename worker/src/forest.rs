//! Growing nearest-neighbour indexes from static kd-trees (Bentley-Saxe).
//!
//! kiddo's mutable tree fails to split leaves once more than a bucket's worth of points share a
//! coordinate on the split axis, which clamped joint limits produce constantly, and its queries
//! degrade in 6-8D; static trees have neither problem but cannot grow. So each forest is a
//! list of static trees of geometrically decreasing size plus a small linearly scanned
//! buffer. Inserting a batch appends to the buffer; a full buffer becomes a tree, and trees of
//! similar size are merged and rebuilt, so there are O(log n) trees and each point is rebuilt
//! O(log n) times. Queries visit every tree and the buffer and keep the best results ordered
//! by `(distance, id)`; distances equal a linear scan's.
//!
//! Forests use our [`KdTree`], whose bounded depth-first search is exact (ties by lowest id),
//! allocation-free and carries one neighbour list through all trees. Until session 29 the
//! planner kept the configuration embedding in one ([`ConfigForest`], 8D, k-NN queries for
//! roadmap neighbours; kiddo's allocation-free radius visits were 2-3x slower in 8D:
//! `docs/MODEL.md`, "Neighbour search"); it now grows one tree in place
//! ([`crate::growtree::GrowTree`]: the same answers without the rebuilds). [`TipForest`] (3D,
//! nearest-one queries) held the end-effector positions until session 9; walks now read their
//! origin from [`crate::goals::NearestToGoals`]. Both types stay for tests and benchmarks, and
//! as the static reference the grown tree is compared with.

use std::time::Instant;

use rayon::prelude::*;

pub use crate::kdtree::{KdTree, sq_dist};

/// Largest neighbour count a query returns.
pub const MAX_K: usize = 64;

/// The k best `(squared distance, id)` pairs of one query, ascending.
#[derive(Clone, Copy, Debug)]
pub struct Neighbours {
    pub len: usize,
    pub items: [(f64, u32); MAX_K],
}

impl Default for Neighbours {
    fn default() -> Self {
        Self {
            len: 0,
            items: [(f64::INFINITY, u32::MAX); MAX_K],
        }
    }
}

impl Neighbours {
    #[inline]
    pub fn better(a: (f64, u32), b: (f64, u32)) -> bool {
        a.0 < b.0 || (a.0 == b.0 && a.1 < b.1)
    }

    /// The distance a candidate must not exceed to enter a list limited to `k` entries
    /// (infinite while it holds fewer).
    #[inline]
    pub fn worst(&self, k: usize) -> f64 {
        if self.len < k {
            f64::INFINITY
        } else {
            self.items[k - 1].0
        }
    }

    /// Offers a candidate to a list limited to `k` entries.
    #[inline]
    pub fn offer(&mut self, k: usize, cand: (f64, u32)) {
        if self.len == k && !Self::better(cand, self.items[k - 1]) {
            return;
        }
        let mut i = if self.len < k { self.len } else { k - 1 };
        while i > 0 && Self::better(cand, self.items[i - 1]) {
            self.items[i] = self.items[i - 1];
            i -= 1;
        }
        self.items[i] = cand;
        if self.len < k {
            self.len += 1;
        }
    }

    pub fn as_slice(&self) -> &[(f64, u32)] {
        &self.items[..self.len]
    }
}

/// A static index a [`Forest`] is made of.
pub trait StaticTree<const K: usize>: Sized + Send + Sync {
    fn build(entries: Vec<(u32, [f64; K])>) -> Self;
    /// The critical path of the build that made this tree (ns; see [`KdTree::build_span_ns`]).
    fn build_span_ns(&self) -> u64;
    fn size(&self) -> usize;
    /// Appends the tree's entries (in any order) to `out`.
    fn extend_entries(&self, out: &mut Vec<(u32, [f64; K])>);
}

impl<const K: usize> StaticTree<K> for KdTree<K> {
    fn build(entries: Vec<(u32, [f64; K])>) -> Self {
        KdTree::build(entries)
    }

    fn build_span_ns(&self) -> u64 {
        KdTree::build_span_ns(self)
    }

    fn size(&self) -> usize {
        KdTree::size(self)
    }

    fn extend_entries(&self, out: &mut Vec<(u32, [f64; K])>) {
        out.extend_from_slice(self.entries());
    }
}

/// End-effector positions: nearest-one queries for goal voxels.
/// Our exact tree, not kiddo's: among exactly tied points (duplicate configurations from
/// clamped joint limits give duplicate tips) it returns the lowest id, which is the choice the
/// origin refresh makes among a batch's nodes, so batched walks start where sequential ones do.
pub type TipForest = Forest<3, KdTree<3>>;

/// The configuration embedding: k-NN queries on [`KdTree`]s.
pub type ConfigForest = Forest<8, KdTree<8>>;

/// A growing point set with nearest-neighbour queries.
pub struct Forest<const K: usize, T: StaticTree<K>> {
    /// Geometrically decreasing sizes, the largest first.
    trees: Vec<T>,
    buffer: Vec<(u32, [f64; K])>,
    buffer_max: usize,
    len: usize,
}

impl<const K: usize, T: StaticTree<K>> Forest<K, T> {
    pub fn new(buffer_max: usize) -> Self {
        Self {
            trees: Vec::new(),
            buffer: Vec::with_capacity(buffer_max),
            buffer_max: buffer_max.max(1),
            len: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Number of static trees (for tests and diagnostics).
    pub fn tree_count(&self) -> usize {
        self.trees.len()
    }

    /// Whether inserting `n` more points builds a tree (otherwise they only join the buffer).
    pub fn builds_on_insert(&self, n: usize) -> bool {
        self.buffer.len() + n >= self.buffer_max
    }

    /// Adds points; ids must be unique. Returns the insertion's critical path (ns): its wall
    /// time, less what the halves of a tree build split over rayon tasks could overlap (the
    /// planner's work-and-span measurement, [`crate::span`]).
    pub fn insert(&mut self, entries: &[(u32, [f64; K])]) -> u64 {
        let start = Instant::now();
        self.len += entries.len();
        self.buffer.extend_from_slice(entries);
        if self.buffer.len() < self.buffer_max {
            return start.elapsed().as_nanos() as u64;
        }
        let mut pending = std::mem::replace(&mut self.buffer, Vec::with_capacity(self.buffer_max));
        // Trees of similar size are merged before anything is built (one build, and each
        // merged tree is freed before the next one, which keeps the peak memory down). The
        // order of `pending` does not matter: a tree is a function of its point set.
        while let Some(last) = self.trees.last() {
            if last.size() > 2 * pending.len() {
                break;
            }
            let last = self.trees.pop().unwrap();
            pending.reserve(last.size());
            last.extend_entries(&mut pending);
        }
        let t = Instant::now();
        let tree = T::build(pending);
        let build_wall = t.elapsed();
        let build_span = tree.build_span_ns();
        self.trees.push(tree);
        start.elapsed().saturating_sub(build_wall).as_nanos() as u64 + build_span
    }
}

impl<const K: usize> Forest<K, KdTree<K>> {
    /// The nearest point to `p`: `(squared distance, id)`, the lowest id among exact ties.
    #[inline]
    pub fn nearest_one(&self, p: &[f64; K]) -> Option<(f64, u32)> {
        let mut n = Neighbours::default();
        self.nearest_n(p, 1, &mut n);
        n.as_slice().first().copied()
    }

    /// The `k` nearest points to each query, written to `out[i]` (ascending by distance, then
    /// id, exactly as a linear scan orders them). Runs on the current rayon pool and allocates
    /// nothing per query: one list is carried from the largest tree to the smallest and then
    /// through the buffer, each search pruned by the k-th distance the earlier ones left.
    pub fn nearest_n_batch(&self, queries: &[[f64; K]], k: usize, out: &mut [Neighbours]) {
        assert!((1..=MAX_K).contains(&k));
        assert!(out.len() >= queries.len());
        let out = &mut out[..queries.len()];
        out.par_iter_mut()
            .enumerate()
            .for_each(|(i, n)| self.nearest_n(&queries[i], k, n));
    }

    /// The `k` nearest points to `q`, written to `out` (as [`Self::nearest_n_batch`] does for
    /// one query; the planner runs it inside its edge tasks).
    #[inline]
    pub fn nearest_n(&self, q: &[f64; K], k: usize, out: &mut Neighbours) {
        debug_assert!((1..=MAX_K).contains(&k));
        out.len = 0;
        for t in &self.trees {
            t.knn_into(q, k, out);
        }
        for (id, p) in &self.buffer {
            out.offer(k, (sq_dist(q, p), *id));
        }
    }

    /// How many points have a `(distance, id)` to `q` better than `key`, counted up to `cap`
    /// (see [`KdTree::count_better`]).
    pub fn count_better(&self, q: &[f64; K], key: (f64, u32), cap: usize) -> usize {
        let mut count = 0;
        for t in &self.trees {
            t.count_better(q, key, cap, &mut count);
        }
        for (id, p) in &self.buffer {
            if count >= cap {
                break;
            }
            if Neighbours::better((sq_dist(q, p), *id), key) {
                count += 1;
            }
        }
        count.min(cap)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::kdtree::linear;
    use dexopt_common::rng::Stream;

    /// Points with heavy duplication and clamped coordinates, as joint limits produce.
    pub(crate) fn clamped_points<const K: usize>(
        rng: &mut Stream,
        n: usize,
        first_id: u32,
    ) -> Vec<(u32, [f64; K])> {
        (0..n)
            .map(|i| {
                let mut p = [0.0; K];
                for c in p.iter_mut() {
                    *c = match rng.below(4) {
                        0 => 0.0,
                        1 => 28.0,
                        _ => (rng.range(-5.0, 33.0)).clamp(0.0, 28.0),
                    };
                }
                if i % 7 == 0 {
                    p = [0.0; K];
                }
                (first_id + i as u32, p)
            })
            .collect()
    }

    /// A query: one of the points (`own`), or uniform over a box a little larger than theirs.
    pub(crate) fn query_point(rng: &mut Stream, all: &[(u32, [f64; 8])], own: bool) -> [f64; 8] {
        if own {
            return all[rng.below(all.len() as u64) as usize].1;
        }
        let mut q = [0.0; 8];
        for c in q.iter_mut() {
            *c = rng.range(-2.0, 30.0);
        }
        q
    }

    #[test]
    fn knn_equals_linear_scan_with_duplicates_and_clamping() {
        let mut rng = Stream::new(&[61]);
        let mut f = ConfigForest::new(64);
        let mut all = Vec::new();
        for batch in 0..40 {
            let count = 1 + rng.below(300) as usize;
            let pts = clamped_points::<8>(&mut rng, count, all.len() as u32);
            f.insert(&pts);
            all.extend_from_slice(&pts);
            let queries: Vec<[f64; 8]> = (0..50)
                .map(|j| query_point(&mut rng, &all, j % 5 == 0))
                .collect();
            for k in [1usize, 5, 48] {
                let mut out = vec![Neighbours::default(); queries.len()];
                f.nearest_n_batch(&queries, k, &mut out);
                for (q, n) in queries.iter().zip(&out) {
                    let want = linear(&all, q, k);
                    // Identical to the linear scan, ties (by id) included.
                    assert_eq!(n.as_slice(), &want[..], "seed 61 batch {batch} k {k}");
                }
            }
            let q = queries[0];
            let one = f.nearest_one(&q).unwrap();
            assert_eq!(
                one,
                linear(&all, &q, 1)[0],
                "seed 61 batch {batch} nearest one"
            );
        }
        assert!(f.tree_count() <= 12, "{} trees", f.tree_count());
        assert_eq!(f.len(), all.len());
    }

    /// The rank test of the planner's neighbour search: the count of better keys equals a
    /// linear count (capped), for keys of the set's own points (ties by id included) and
    /// for keys between them, on clamped and duplicated points.
    #[test]
    fn count_better_equals_linear_count() {
        let mut rng = Stream::new(&[62]);
        let mut f = ConfigForest::new(64);
        let mut all = Vec::new();
        for batch in 0..30 {
            let count = 1 + rng.below(300) as usize;
            let pts = clamped_points::<8>(&mut rng, count, all.len() as u32);
            f.insert(&pts);
            all.extend_from_slice(&pts);
            for j in 0..40 {
                let q = query_point(&mut rng, &all, j % 4 == 0);
                let (_, p) = all[rng.below(all.len() as u64) as usize];
                // A point's own key, or one with its distance and a random id.
                let id = if j % 2 == 0 {
                    rng.below(all.len() as u64) as u32
                } else {
                    rng.below(u64::from(u32::MAX)) as u32
                };
                let key = (sq_dist(&q, &p), id);
                let want = all
                    .iter()
                    .filter(|(i, x)| Neighbours::better((sq_dist(&q, x), *i), key))
                    .count();
                for cap in [1usize, 5, 48, usize::MAX] {
                    assert_eq!(
                        f.count_better(&q, key, cap),
                        want.min(cap),
                        "seed 62 batch {batch} query {j} cap {cap}"
                    );
                }
            }
        }
    }

    #[test]
    fn nearest_one_among_duplicates_is_the_lowest_id() {
        // The origin refresh relies on it: among equally near nodes the earliest one.
        let mut f = TipForest::new(4);
        let pts: Vec<(u32, [f64; 3])> = (0..100)
            .map(|i| ((i * 37 + 11) % 100, [1.0, 2.0, 3.0]))
            .collect();
        f.insert(&pts[..50]);
        f.insert(&pts[50..97]);
        f.insert(&pts[97..]);
        let (d, id) = f.nearest_one(&[1.0, 2.0, 3.5]).unwrap();
        assert_eq!(d, 0.25);
        assert_eq!(id, 0);
    }

    #[test]
    fn offer_keeps_the_k_best_in_order() {
        let mut n = Neighbours::default();
        for (d, id) in [(5.0, 1), (1.0, 9), (3.0, 2), (1.0, 3), (9.0, 0), (0.5, 7)] {
            n.offer(3, (d, id));
        }
        assert_eq!(n.as_slice(), &[(0.5, 7), (1.0, 3), (1.0, 9)]);
    }
}
