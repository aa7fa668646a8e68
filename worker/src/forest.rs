//! Growing nearest-neighbour indexes from kiddo's `ImmutableKdTree` (Bentley-Saxe).
//!
//! kiddo's mutable tree fails to split leaves once more than a bucket's worth of points share a
//! coordinate on the split axis, which clamped joint limits produce constantly, and its queries
//! degrade in 6-8D; the immutable tree has neither problem but cannot grow. So each forest is a
//! list of immutable trees of geometrically decreasing size plus a small linearly scanned
//! buffer. Inserting a batch appends to the buffer; a full buffer becomes a tree, and trees of
//! similar size are merged and rebuilt, so there are O(log n) trees and each point is rebuilt
//! O(log n) times. Queries visit every tree and the buffer and keep the best results ordered
//! by `(distance, id)`; distances equal a linear scan's, and among exactly tied points the
//! choice is fixed by the trees' structure, a function of the insertion history alone.

use kiddo::{Eytzinger, ImmutableKdTree, QueryScratch, SquaredEuclidean};
use rayon::prelude::*;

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
    fn better(a: (f64, u32), b: (f64, u32)) -> bool {
        a.0 < b.0 || (a.0 == b.0 && a.1 < b.1)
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

    /// Merges a list sorted by distance (ties in any order) into this one, keeping `k`.
    #[inline]
    pub fn merge(&mut self, k: usize, other: &mut [(f64, u32)]) {
        // Order ties by id (kiddo sorts by distance only).
        for i in 1..other.len() {
            let mut j = i;
            while j > 0 && Self::better(other[j], other[j - 1]) {
                other.swap(j, j - 1);
                j -= 1;
            }
        }
        let mut merged = [(f64::INFINITY, u32::MAX); MAX_K];
        let (mut a, mut b, mut n) = (0usize, 0usize, 0usize);
        while n < k && (a < self.len || b < other.len()) {
            let take_a =
                b >= other.len() || (a < self.len && Self::better(self.items[a], other[b]));
            merged[n] = if take_a {
                a += 1;
                self.items[a - 1]
            } else {
                b += 1;
                other[b - 1]
            };
            n += 1;
        }
        self.items = merged;
        self.len = n;
    }

    pub fn as_slice(&self) -> &[(f64, u32)] {
        &self.items[..self.len]
    }
}

#[inline]
fn sq_dist<const K: usize>(a: &[f64; K], b: &[f64; K]) -> f64 {
    let mut s = 0.0;
    for i in 0..K {
        let d = a[i] - b[i];
        s += d * d;
    }
    s
}

/// A growing point set with nearest-neighbour queries.
pub struct Forest<const K: usize> {
    trees: Vec<ImmutableKdTree<f64, K>>,
    buffer: Vec<(u32, [f64; K])>,
    buffer_max: usize,
    len: usize,
}

impl<const K: usize> Forest<K> {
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

    /// Number of immutable trees (for tests and diagnostics).
    pub fn tree_count(&self) -> usize {
        self.trees.len()
    }

    /// Adds points; ids must be unique.
    pub fn insert(&mut self, entries: &[(u32, [f64; K])]) {
        self.len += entries.len();
        self.buffer.extend_from_slice(entries);
        if self.buffer.len() < self.buffer_max {
            return;
        }
        let fresh = std::mem::take(&mut self.buffer);
        self.buffer = Vec::with_capacity(self.buffer_max);
        let mut tree = build(&fresh);
        while let Some(last) = self.trees.last() {
            if last.size() > 2 * tree.size() {
                break;
            }
            let last = self.trees.pop().unwrap();
            let mut all: Vec<(u32, [f64; K])> = last.iter().collect();
            all.extend(tree.iter());
            all.sort_unstable_by_key(|e| e.0);
            tree = build(&all);
        }
        self.trees.push(tree);
    }

    /// The nearest point to `p`: `(squared distance, id)`. Among exactly tied points the
    /// answer is fixed by the trees' structure, which depends only on the insertion history.
    pub fn nearest_one(&self, p: &[f64; K]) -> Option<(f64, u32)> {
        let mut best: Option<(f64, u32)> = None;
        let mut offer = |c: (f64, u32)| {
            if best.is_none_or(|b| Neighbours::better(c, b)) {
                best = Some(c);
            }
        };
        for t in &self.trees {
            let r = t.query(p).nearest_one::<SquaredEuclidean<f64>>().execute();
            offer((r.distance, r.item));
        }
        for (id, q) in &self.buffer {
            offer((sq_dist(p, q), *id));
        }
        best
    }

    /// The `k` nearest points to each query, written to `out[i]` (ascending by distance, then
    /// id, exactly as a linear scan orders them). Runs on the current rayon pool and allocates
    /// nothing per query: each tree is searched with kiddo's allocation-free radius visit
    /// (reusable scratch per rayon job), the radius being the current k-th distance, or for the
    /// first tree a multiple of the nearest distance, widened until `k` points are inside.
    pub fn nearest_n_batch(&self, queries: &[[f64; K]], k: usize, out: &mut [Neighbours]) {
        assert!((1..=MAX_K).contains(&k));
        assert!(out.len() >= queries.len());
        let out = &mut out[..queries.len()];
        let trees = &self.trees;
        let buffer = &self.buffer;
        out.par_iter_mut().enumerate().for_each_init(
            || None::<QueryScratch<Eytzinger, f64, K>>,
            |scratch, (i, n)| {
                let q = &queries[i];
                n.len = 0;
                for (id, p) in buffer {
                    n.offer(k, (sq_dist(q, p), *id));
                }
                for t in trees {
                    let sc =
                        scratch.get_or_insert_with(|| t.create_scratch::<SquaredEuclidean<f64>>());
                    let mut radius = if n.len == k {
                        n.items[k - 1].0
                    } else {
                        let d1 = t
                            .query(q)
                            .nearest_one::<SquaredEuclidean<f64>>()
                            .execute()
                            .distance;
                        (3.0 * d1).max(1e-9)
                    };
                    let saved = *n;
                    loop {
                        let mut seen = 0usize;
                        t.query(q)
                            .within::<SquaredEuclidean<f64>>(radius)
                            .unsorted()
                            .with_scratch(sc)
                            .visit(|r| {
                                seen += 1;
                                n.offer(k, (r.distance, r.item));
                            });
                        // Complete once the k-th best lies inside the searched radius (points
                        // outside it cannot beat it), or the whole tree was seen.
                        if (n.len == k && n.items[k - 1].0 <= radius) || seen >= t.size() {
                            break;
                        }
                        *n = saved;
                        radius *= 2.0;
                    }
                }
            },
        );
    }
}

/// Trees at least this large are built with rayon (the same recursion, so the same tree).
const PARALLEL_BUILD: usize = 16_384;

fn build<const K: usize>(entries: &[(u32, [f64; K])]) -> ImmutableKdTree<f64, K> {
    ImmutableKdTree::<f64, K>::builder()
        .with_parallel_construction_threshold(PARALLEL_BUILD)
        .build_from_entries(entries)
        .expect("finite coordinates build a tree")
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::rng::Stream;

    fn linear<const K: usize>(pts: &[(u32, [f64; K])], q: &[f64; K], k: usize) -> Vec<(f64, u32)> {
        let mut v: Vec<(f64, u32)> = pts.iter().map(|(id, p)| (sq_dist(q, p), *id)).collect();
        v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        v.truncate(k);
        v
    }

    /// Points with heavy duplication and clamped coordinates, as joint limits produce.
    fn clamped_points<const K: usize>(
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

    #[test]
    fn knn_equals_linear_scan_with_duplicates_and_clamping() {
        let mut rng = Stream::new(&[61]);
        let mut f: Forest<8> = Forest::new(64);
        let mut all = Vec::new();
        for batch in 0..40 {
            let count = 1 + rng.below(300) as usize;
            let pts = clamped_points::<8>(&mut rng, count, all.len() as u32);
            f.insert(&pts);
            all.extend_from_slice(&pts);
            let queries: Vec<[f64; 8]> = (0..50)
                .map(|j| {
                    if j % 5 == 0 {
                        all[rng.below(all.len() as u64) as usize].1
                    } else {
                        let mut q = [0.0; 8];
                        for c in q.iter_mut() {
                            *c = rng.range(-2.0, 30.0);
                        }
                        q
                    }
                })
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
            assert_eq!(one.0, linear(&all, &q, 1)[0].0);
        }
        assert!(f.tree_count() <= 12, "{} trees", f.tree_count());
        assert_eq!(f.len(), all.len());
    }

    #[test]
    fn nearest_one_among_duplicates_is_a_tied_point() {
        let mut f: Forest<3> = Forest::new(4);
        let pts: Vec<(u32, [f64; 3])> = (0..100).map(|i| (i, [1.0, 2.0, 3.0])).collect();
        f.insert(&pts[..50]);
        f.insert(&pts[50..]);
        let (d, id) = f.nearest_one(&[1.0, 2.0, 3.5]).unwrap();
        assert_eq!(d, 0.25);
        assert!(id < 100);
    }

    /// Ties are resolved by the tree's structure, so the structure must not depend on how many
    /// threads built it: kiddo's parallel construction runs the same recursion.
    #[test]
    fn parallel_and_serial_construction_answer_identically() {
        let mut rng = Stream::new(&[62]);
        let pts = clamped_points::<8>(&mut rng, 40_000, 0);
        let serial = ImmutableKdTree::<f64, 8>::builder()
            .with_parallel_construction_threshold(usize::MAX)
            .build_from_entries(&pts)
            .unwrap();
        for threads in [2, 4, 7] {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            let par = pool.install(|| {
                ImmutableKdTree::<f64, 8>::builder()
                    .with_parallel_construction_threshold(1)
                    .build_from_entries(&pts)
                    .unwrap()
            });
            for i in 0..2000 {
                let q = pts[(i * 7919) % pts.len()].1;
                let a = serial
                    .query(&q)
                    .nearest_one::<SquaredEuclidean<f64>>()
                    .execute();
                let b = par
                    .query(&q)
                    .nearest_one::<SquaredEuclidean<f64>>()
                    .execute();
                assert_eq!(
                    (a.item, a.distance),
                    (b.item, b.distance),
                    "threads {threads}"
                );
                let k = std::num::NonZeroUsize::new(20).unwrap();
                let an: Vec<u32> = serial
                    .query(&q)
                    .nearest_n::<SquaredEuclidean<f64>>(k)
                    .execute()
                    .iter()
                    .map(|r| r.item)
                    .collect();
                let bn: Vec<u32> = par
                    .query(&q)
                    .nearest_n::<SquaredEuclidean<f64>>(k)
                    .execute()
                    .iter()
                    .map(|r| r.item)
                    .collect();
                assert_eq!(an, bn, "threads {threads}");
            }
        }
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
