//! A static kd-tree for exact k-nearest-neighbour queries in the configuration embedding.
//!
//! kiddo's allocation-free query is a radius visit, so an exact k-NN query with it has to guess
//! a radius and start again when fewer than `k` points fall inside; in 8D the ball's volume
//! grows with the eighth power of the guess and the guesses cost two to three times a
//! best-bound search (`docs/MODEL.md`, "Neighbour search"). This tree answers k-NN queries
//! depth first, nearer child first, pruning with the current k-th distance of a caller-owned
//! [`Neighbours`] list, so that one list can be carried through every tree of a forest (each
//! tree then starts from the bound the larger trees left) and nothing is allocated per query.
//!
//! Splits are at the median of the dimension of largest spread, ordered by `(coordinate, id)`,
//! so the tree is a function of its point set alone (not of the input order or of how many
//! threads built it). Each node keeps the bounding box of its points, and a far child is
//! visited only if its split plane and then the distance from the query to its box are within
//! the current k-th distance (the near child always is): in 8D, and for queries far from the
//! roadmap (most random samples), the box prunes far more than the split planes on the path
//! from the root (measured in `docs/MODEL.md`, "Neighbour search"). Pruning is exact: the box
//! distance is summed like a point's distance ([`sq_dist`]), from per-dimension offsets that
//! are never larger than the point's own, so by the monotonicity of rounded arithmetic it
//! never exceeds the computed distance of any point in the box, and a pruned box holds no
//! point that could enter the list. A leaf is first screened in `f32` (`screen_bound`):
//! only points that could enter the list get their exact distance.

use std::time::Instant;

use crate::forest::Neighbours;

/// Points per leaf at most (32 measured best for the 8D embedding, against 8, 16 and 64).
pub(crate) const LEAF: usize = 32;

/// Subtrees at least this large are built on two rayon tasks; the recursion is the same
/// either way, so they are the same trees. A 4,096-point subtree takes ~0.5 ms, far above a
/// task's hand-over; at 16,384 the largest rebuilds of a run (64k points) kept ~2 ms of
/// serial work on one job's critical path (session 22, docs/MODEL.md).
pub(crate) const PARALLEL_BUILD: usize = 4_096;

/// Marks a leaf in [`Node::dim`].
pub(crate) const IS_LEAF: u32 = u32::MAX;

/// The squared Euclidean distance, summed in dimension order. Everything that compares
/// neighbour distances uses this one function, so equal inputs give equal bits.
#[inline]
pub fn sq_dist<const K: usize>(a: &[f64; K], b: &[f64; K]) -> f64 {
    let mut s = 0.0;
    for i in 0..K {
        let d = a[i] - b[i];
        s += d * d;
    }
    s
}

#[derive(Clone, Copy, Debug, Default)]
struct Node {
    /// Split dimension, or [`IS_LEAF`].
    dim: u32,
    /// Index of the right child (the left child follows its parent).
    right: u32,
    /// Leaf: the point range `start..end`.
    start: u32,
    end: u32,
    /// Left points have `coordinate <= split`, right points `>= split`.
    split: f64,
}

impl Node {
    /// An inner node `n`'s child on the query's side of the split, the other child, and the
    /// query's signed offset from the split plane.
    #[inline]
    fn sides<const K: usize>(&self, n: usize, q: &[f64; K]) -> (usize, usize, f64) {
        let diff = q[self.dim as usize] - self.split;
        if diff < 0.0 {
            (n + 1, self.right as usize, diff)
        } else {
            (self.right as usize, n + 1, diff)
        }
    }
}

/// A static kd-tree over `(id, point)` entries.
#[derive(Clone, Debug)]
pub struct KdTree<const K: usize> {
    /// The entries, permuted into leaf order (built in place, so a build needs no copy).
    entries: Vec<(u32, [f64; K])>,
    nodes: Vec<Node>,
    /// `boxes[n]`: the smallest and largest coordinates of node `n`'s points.
    boxes: Vec<[[f64; K]; 2]>,
    /// The leaves' coordinates in `f32`, one column of [`LEAF`] per dimension
    /// (`lanes[b * K + d]` for the leaf with block `b`), for the screen in [`Self::search`].
    lanes: Vec<[f32; LEAF]>,
    /// The largest coordinate magnitude, for the screen's error bound.
    max_abs: f64,
    /// The build's critical path (ns): its serial steps plus, where the build splits over
    /// rayon tasks, the longer of each pair (see [`build_timed`]).
    build_span_ns: u64,
}

/// `f32` unit roundoff.
const E32: f64 = 1.0 / 16_777_216.0;

/// A squared distance that every point whose exact squared distance is at most `worst`
/// keeps in the `f32` screen, given coordinates (tree and query) of magnitude at most `c`:
/// rounding each coordinate to `f32` and each difference moves a difference by at most
/// `4 E32 c`, so the vector of differences by at most `a = sqrt(K) 4 E32 c` and its length
/// to at most `sqrt(worst) + a`; the `K` squares and sums add a relative `(K + 2) E32`. The
/// result is rounded up to an `f32`. Infinite when `worst` is, or for coordinates so large
/// that `f32` could overflow.
#[inline]
pub(crate) fn screen_bound<const K: usize>(worst: f64, c: f64) -> f32 {
    // (Beyond 1e15 a square could overflow f32: no screen.)
    if !worst.is_finite() || c > 1e15 {
        return f32::INFINITY;
    }
    let a = (K as f64).sqrt() * 4.0 * E32 * c;
    let r = worst.sqrt() + a;
    let b = r * r * (1.0 + (K as f64 + 2.0) * E32) * (1.0 + 1e-12);
    let b32 = b as f32;
    if f64::from(b32) < b {
        b32.next_up()
    } else {
        b32
    }
}

/// The other side of [`screen_bound`]: every point whose exact squared distance is at least
/// `least` has an `f32` distance of at least this, so a point screened below it is strictly
/// nearer than `least` (the vector of differences is at least `sqrt(least) - a` long, and the
/// squares and sums lose at most a relative `(K + 2) E32`). Rounded down to an `f32`; zero
/// (no point is known nearer) when the rounding could be as large as the distance, or the
/// distance is small enough for `f32` underflow.
#[inline]
pub(crate) fn screen_floor<const K: usize>(least: f64, c: f64) -> f32 {
    // (Below 1e-30 the `f32` squares could be subnormal, whose rounding is not relative.)
    if !least.is_finite() || least < 1e-30 || c > 1e15 {
        return 0.0;
    }
    let a = (K as f64).sqrt() * 4.0 * E32 * c;
    let r = least.sqrt() - a;
    if r <= 0.0 {
        return 0.0;
    }
    let b = r * r * (1.0 - (K as f64 + 2.0) * E32) * (1.0 - 1e-12);
    let b32 = b as f32;
    if f64::from(b32) > b {
        b32.next_down()
    } else {
        b32
    }
}

/// The squared distance from `q` to the box `b`, summed in dimension order like [`sq_dist`].
#[inline]
pub(crate) fn box_dist<const K: usize>(q: &[f64; K], b: &[[f64; K]; 2]) -> f64 {
    let mut s = 0.0;
    for i in 0..K {
        let d = (b[0][i] - q[i]).max(q[i] - b[1][i]).max(0.0);
        s += d * d;
    }
    s
}

/// Nodes of a subtree over `m` points (a function of `m` alone, so subtrees can be laid out in
/// pre-order before they are built).
fn node_count(m: usize) -> usize {
    if m <= LEAF {
        1
    } else {
        1 + node_count(m / 2) + node_count(m - m / 2)
    }
}

impl<const K: usize> KdTree<K> {
    /// Builds the tree over `entries`, reordering them in place; coordinates must be finite.
    pub fn build(mut entries: Vec<(u32, [f64; K])>) -> Self {
        let start = Instant::now();
        let count = node_count(entries.len().max(1));
        let mut nodes = vec![Node::default(); count];
        let mut boxes = vec![[[0.0; K]; 2]; count];
        let t_rec = Instant::now();
        let rec_span = build_timed(&mut entries, 0, 0, &mut nodes, &mut boxes);
        let rec_wall = t_rec.elapsed();
        // Each leaf's block of f32 columns; a leaf's `right` (unused by leaves) holds its block.
        let mut lanes = Vec::new();
        for node in nodes.iter_mut().filter(|n| n.dim == IS_LEAF) {
            let b = lanes.len() / K;
            node.right = b as u32;
            let pts = &entries[node.start as usize..node.end as usize];
            for d in 0..K {
                let mut col = [0.0f32; LEAF];
                for (c, (_, p)) in col.iter_mut().zip(pts) {
                    *c = p[d] as f32;
                }
                lanes.push(col);
            }
        }
        let max_abs = entries
            .iter()
            .flat_map(|(_, p)| p.iter())
            .fold(0.0f64, |m, x| m.max(x.abs()));
        // Everything outside the recursion is serial.
        let serial = start.elapsed().saturating_sub(rec_wall);
        Self {
            entries,
            nodes,
            boxes,
            lanes,
            max_abs,
            build_span_ns: serial.as_nanos() as u64 + rec_span,
        }
    }

    /// The critical path of this tree's build, ns: what it would take on unlimited threads
    /// (on one thread, its wall time less what its parallel halves could overlap).
    pub fn build_span_ns(&self) -> u64 {
        self.build_span_ns
    }

    pub fn size(&self) -> usize {
        self.entries.len()
    }

    /// The tree's entries, in leaf order.
    pub fn entries(&self) -> &[(u32, [f64; K])] {
        &self.entries
    }

    /// Heap bytes held.
    pub fn heap_bytes(&self) -> usize {
        self.entries.capacity() * std::mem::size_of::<(u32, [f64; K])>()
            + self.nodes.capacity() * std::mem::size_of::<Node>()
            + self.boxes.capacity() * std::mem::size_of::<[[f64; K]; 2]>()
            + self.lanes.capacity() * std::mem::size_of::<[f32; LEAF]>()
    }

    /// Offers every point that can enter `nb` (the `k` best by `(distance, id)`) to it.
    #[inline]
    pub fn knn_into(&self, q: &[f64; K], k: usize, nb: &mut Neighbours) {
        if self.entries.is_empty() {
            return;
        }
        if box_dist(q, &self.boxes[0]) <= nb.worst(k) {
            self.search(0, &Query::new(q, self.max_abs), k, nb);
        }
    }

    fn search(&self, n: usize, query: &Query<'_, K>, k: usize, nb: &mut Neighbours) {
        let q = query.q;
        let node = self.nodes[n];
        if node.dim == IS_LEAF {
            let cols = &self.lanes[node.right as usize * K..][..K];
            let pts = &self.entries[node.start as usize..node.end as usize];
            knn_leaf(pts, cols, query, k, nb);
            return;
        }
        let (near, far, diff) = node.sides(n, q);
        // The near child without a box test: it holds the query's side of the split, and
        // its box rarely prunes (measured: 1.6% fewer instructions in the evaluator).
        self.search(near, query, k, nb);
        // The far child's points lie beyond the split plane, so its box is at least `diff^2`
        // away (rounded arithmetic is monotone, so the computed box distance is too): a far
        // child pruned by the plane needs no box distance.
        let worst = nb.worst(k);
        if diff * diff <= worst && box_dist(q, &self.boxes[far]) <= worst {
            self.search(far, query, k, nb);
        }
    }
}

/// The `f32` squared distances from `q32` to a leaf's points, given its columns (one per
/// dimension, so the loop vectorises; lanes past the leaf's points are padding).
#[inline]
pub(crate) fn leaf_d32<const K: usize>(cols: &[[f32; LEAF]], q32: &[f32; K]) -> [f32; LEAF] {
    let mut d32 = [0.0f32; LEAF];
    for (col, &qd) in cols[..K].iter().zip(q32) {
        for i in 0..LEAF {
            let t = col[i] - qd;
            d32[i] += t * t;
        }
    }
    d32
}

/// Offers every point of one leaf (`pts`, with `f32` columns `cols`) that can enter `nb`.
/// A screen in `f32` over the whole leaf, conservative by [`screen_bound`]: only points it
/// keeps get the exact distance, so the answer is the exact one (most leaf points are
/// farther than the k-th).
#[inline]
pub(crate) fn knn_leaf<const K: usize>(
    pts: &[(u32, [f64; K])],
    cols: &[[f32; LEAF]],
    query: &Query<'_, K>,
    k: usize,
    nb: &mut Neighbours,
) {
    let q = query.q;
    let mut worst = nb.worst(k);
    let bound = screen_bound::<K>(worst, query.c);
    let d32 = leaf_d32(cols, &query.q32);
    for ((id, p), &d32) in pts.iter().zip(&d32) {
        if d32 > bound {
            continue;
        }
        // The first half of the sum already exceeds the k-th distance for most points; the
        // rest is added in the same order, so `d` has the bits of `sq_dist`.
        let mut d = 0.0;
        for i in 0..K / 2 {
            let t = q[i] - p[i];
            d += t * t;
        }
        if d > worst {
            continue;
        }
        for i in K / 2..K {
            let t = q[i] - p[i];
            d += t * t;
        }
        debug_assert_eq!(d.to_bits(), sq_dist(q, p).to_bits());
        // (A point at exactly the k-th distance may still win its tie by id.)
        if d <= worst {
            nb.offer(k, (d, *id));
            worst = nb.worst(k);
        }
    }
}

/// Adds to `count` the points of one leaf whose `(distance, id)` is better than `key`,
/// stopping at `cap`: the `f32` screen settles most points both ways ([`screen_floor`]).
#[inline]
pub(crate) fn count_leaf<const K: usize>(
    pts: &[(u32, [f64; K])],
    cols: &[[f32; LEAF]],
    q: &[f64; K],
    key: (f64, u32),
    screen: &Screen<K>,
    cap: usize,
    count: &mut usize,
) {
    let d32 = leaf_d32(cols, &screen.q32);
    for ((id, p), &d32) in pts.iter().zip(&d32) {
        if d32 > screen.above {
            continue;
        }
        if d32 < screen.below || Neighbours::better((sq_dist(q, p), *id), key) {
            *count += 1;
            if *count >= cap {
                return;
            }
        }
    }
}

impl<const K: usize> KdTree<K> {
    /// Adds to `count` the points whose `(distance, id)` to `q` is better than `key` (in
    /// [`Neighbours::better`]'s order), stopping once `count` reaches `cap`: whether a point
    /// with key `key` is among the `cap` nearest, without finding them (the planner's
    /// neighbour search asks it of the few points outside the start component). Boxes and
    /// split planes prune as in [`Self::knn_into`], with `key`'s distance as the bound, and
    /// the `f32` screen settles most leaf points both ways ([`screen_floor`]).
    pub fn count_better(&self, q: &[f64; K], key: (f64, u32), cap: usize, count: &mut usize) {
        if self.entries.is_empty() || *count >= cap || box_dist(q, &self.boxes[0]) > key.0 {
            return;
        }
        self.count_rec(0, q, key, &Screen::new(q, key, self.max_abs), cap, count);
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
            let cols = &self.lanes[node.right as usize * K..][..K];
            let pts = &self.entries[node.start as usize..node.end as usize];
            count_leaf(pts, cols, q, key, screen, cap, count);
            return;
        }
        let (near, far, diff) = node.sides(n, q);
        self.count_rec(near, q, key, screen, cap, count);
        if *count < cap && diff * diff <= key.0 && box_dist(q, &self.boxes[far]) <= key.0 {
            self.count_rec(far, q, key, screen, cap, count);
        }
    }
}

/// The `f32` query and the two bounds of [`KdTree::count_better`]'s screen.
pub(crate) struct Screen<const K: usize> {
    q32: [f32; K],
    above: f32,
    below: f32,
}

impl<const K: usize> Screen<K> {
    /// Leaves are screened in `f32` on both sides of `key`'s distance: only points whose
    /// `f32` distance falls between the two bounds get the exact one. `max_abs` bounds the
    /// tree's coordinates.
    #[inline]
    pub(crate) fn new(q: &[f64; K], key: (f64, u32), max_abs: f64) -> Self {
        let query = Query::new(q, max_abs);
        Self {
            q32: query.q32,
            above: screen_bound::<K>(key.0, query.c),
            below: screen_floor::<K>(key.0, query.c),
        }
    }
}

/// A query point, with its `f32` rounding and the coordinate bound of the screen.
pub(crate) struct Query<'a, const K: usize> {
    q: &'a [f64; K],
    q32: [f32; K],
    c: f64,
}

impl<'a, const K: usize> Query<'a, K> {
    /// `max_abs` bounds the tree's coordinates.
    #[inline]
    pub(crate) fn new(q: &'a [f64; K], max_abs: f64) -> Self {
        let mut q32 = [0.0f32; K];
        let mut c = max_abs;
        for (a, &x) in q32.iter_mut().zip(q) {
            *a = x as f32;
            c = c.max(x.abs());
        }
        Self { q, q32, c }
    }

    #[inline]
    pub(crate) fn point(&self) -> &'a [f64; K] {
        self.q
    }
}

/// Builds the subtree over `e` (points `offset..offset + e.len()` of the tree) into
/// `nodes[0..node_count(e.len())]`. A subtree that splits over two rayon tasks (at least
/// [`PARALLEL_BUILD`] points) returns its critical path in ns; one built on its task returns 0.
fn build_rec<const K: usize>(
    e: &mut [(u32, [f64; K])],
    offset: usize,
    me: usize,
    nodes: &mut [Node],
    boxes: &mut [[[f64; K]; 2]],
) -> u64 {
    let m = e.len();
    let start = (m >= PARALLEL_BUILD).then(Instant::now);
    let mut lo = [f64::INFINITY; K];
    let mut hi = [f64::NEG_INFINITY; K];
    for (_, p) in e.iter() {
        for d in 0..K {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    boxes[0] = [lo, hi];
    if m <= LEAF {
        nodes[0] = Node {
            dim: IS_LEAF,
            right: 0,
            start: offset as u32,
            end: (offset + m) as u32,
            split: 0.0,
        };
        return 0;
    }
    let mut dim = 0;
    for d in 1..K {
        if hi[d] - lo[d] > hi[dim] - lo[dim] {
            dim = d;
        }
    }
    let mid = m / 2;
    // A total order, so the two halves are the same sets whatever the selection algorithm.
    e.select_nth_unstable_by(mid, |a, b| {
        a.1[dim].total_cmp(&b.1[dim]).then(a.0.cmp(&b.0))
    });
    let split = e[mid].1[dim];
    let left_nodes = node_count(mid);
    let (head, rest) = nodes.split_at_mut(1);
    let (left_n, right_n) = rest.split_at_mut(left_nodes);
    let (left_b, right_b) = boxes[1..].split_at_mut(left_nodes);
    head[0] = Node {
        dim: dim as u32,
        right: (me + 1 + left_nodes) as u32,
        start: 0,
        end: 0,
        split,
    };
    let (l, r) = e.split_at_mut(mid);
    if m >= PARALLEL_BUILD {
        let own = start.map_or(0, |t| t.elapsed().as_nanos() as u64);
        let (sl, sr) = rayon::join(
            || build_timed(l, offset, me + 1, left_n, left_b),
            || build_timed(r, offset + mid, me + 1 + left_nodes, right_n, right_b),
        );
        own + sl.max(sr)
    } else {
        build_rec(l, offset, me + 1, left_n, left_b);
        build_rec(r, offset + mid, me + 1 + left_nodes, right_n, right_b);
        0
    }
}

/// [`build_rec`] with its critical path (ns): a subtree built on one task counts whole, one
/// that splits over two tasks counts its own serial steps (bounding box, median selection)
/// plus the longer of its halves. Only subtrees of at least [`PARALLEL_BUILD`] points read
/// the clock, a handful per build.
fn build_timed<const K: usize>(
    e: &mut [(u32, [f64; K])],
    offset: usize,
    me: usize,
    nodes: &mut [Node],
    boxes: &mut [[[f64; K]; 2]],
) -> u64 {
    if e.len() >= PARALLEL_BUILD {
        return build_rec(e, offset, me, nodes, boxes);
    }
    let t = Instant::now();
    build_rec(e, offset, me, nodes, boxes);
    t.elapsed().as_nanos() as u64
}

/// The oracle of the neighbour tests: the `k` best `(distance, id)` by a linear scan.
#[cfg(test)]
pub(crate) fn linear<const K: usize>(
    pts: &[(u32, [f64; K])],
    q: &[f64; K],
    k: usize,
) -> Vec<(f64, u32)> {
    let mut v: Vec<(f64, u32)> = pts.iter().map(|(id, p)| (sq_dist(q, p), *id)).collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v.truncate(k);
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::rng::Stream;

    /// Random points on a coarse lattice (many exact ties and duplicates) or continuous.
    fn points<const K: usize>(rng: &mut Stream, n: usize, lattice: bool) -> Vec<(u32, [f64; K])> {
        (0..n)
            .map(|i| {
                let mut p = [0.0; K];
                for c in p.iter_mut() {
                    *c = if lattice {
                        rng.below(5) as f64
                    } else {
                        rng.range(-10.0, 10.0)
                    };
                }
                // Ids not in insertion order.
                ((i as u32).wrapping_mul(2_654_435_761) >> 4, p)
            })
            .collect()
    }

    /// One tree's k nearest to `q` are the linear scan's, ties included.
    fn assert_knn_is_linear(
        tree: &KdTree<8>,
        pts: &[(u32, [f64; 8])],
        q: &[f64; 8],
        k: usize,
        ctx: &str,
    ) {
        let mut nb = Neighbours::default();
        tree.knn_into(q, k, &mut nb);
        assert_eq!(nb.as_slice(), &linear(pts, q, k)[..], "{ctx} k {k}");
    }

    #[test]
    fn knn_equals_a_linear_scan() {
        for (seed, lattice) in [(71u64, false), (72, true)] {
            let mut rng = Stream::new(&[seed]);
            for n in [1usize, 7, 32, 33, 100, 3000] {
                let pts = points::<8>(&mut rng, n, lattice);
                let tree = KdTree::build(pts.clone());
                assert_eq!(tree.size(), n);
                for j in 0..60 {
                    let q = if j % 3 == 0 {
                        pts[rng.below(n as u64) as usize].1
                    } else {
                        let mut q = [0.0; 8];
                        for c in q.iter_mut() {
                            *c = rng.range(-12.0, 12.0);
                        }
                        q
                    };
                    for k in [1usize, 3, 34, 64] {
                        assert_knn_is_linear(&tree, &pts, &q, k, &format!("seed {seed} n {n}"));
                    }
                }
            }
        }
    }

    /// The f32 screen never drops a point the exact answer holds: coordinates far from 0
    /// with differences below f32 resolution (many points round to the same f32 values),
    /// exact and near ties at the k-th distance.
    #[test]
    fn the_f32_screen_keeps_the_exact_answer() {
        let mut rng = Stream::new(&[75]);
        for trial in 0..20 {
            let scale = [1.0, 1e3, 1e6, 1e-3][trial % 4];
            let n = 2000;
            let pts: Vec<(u32, [f64; 8])> = (0..n)
                .map(|i| {
                    let mut p = [0.0; 8];
                    for c in p.iter_mut() {
                        *c = scale * (3.0 + rng.below(3) as f64 + rng.below(3) as f64 * 1e-9);
                    }
                    (i as u32, p)
                })
                .collect();
            let tree = KdTree::build(pts.clone());
            for j in 0..40 {
                let mut q = pts[rng.below(n as u64) as usize].1;
                if j % 2 == 0 {
                    q[rng.below(8) as usize] += scale * 1e-9;
                }
                for k in [1usize, 7, 48] {
                    assert_knn_is_linear(&tree, &pts, &q, k, &format!("seed 75 trial {trial}"));
                }
            }
        }
    }

    #[test]
    fn screen_bound_covers_the_rounding() {
        // The f32 distance of random pairs lies between the floor and the bound of their
        // exact distance.
        let mut rng = Stream::new(&[76]);
        for trial in 0..100_000 {
            let c = [1.0, 50.0, 1e4][trial % 3];
            let mut p = [0.0f64; 8];
            let mut q = [0.0f64; 8];
            for i in 0..8 {
                p[i] = rng.range(-c, c);
                q[i] = if trial % 2 == 0 {
                    p[i] + rng.range(-1e-4, 1e-4) * c
                } else {
                    rng.range(-c, c)
                };
            }
            let d = sq_dist(&p, &q);
            let mut d32 = 0.0f32;
            for i in 0..8 {
                let t = p[i] as f32 - q[i] as f32;
                d32 += t * t;
            }
            assert!(d32 <= screen_bound::<8>(d, c), "seed 76 trial {trial}");
            assert!(
                d32 >= screen_floor::<8>(d, c),
                "seed 76 trial {trial} floor"
            );
        }
    }

    /// One list carried through several trees gives the k best of their union.
    #[test]
    fn a_shared_list_merges_trees_exactly() {
        let mut rng = Stream::new(&[73]);
        let pts = points::<8>(&mut rng, 5000, true);
        let trees: Vec<KdTree<8>> = [0..3000, 3000..4500, 4500..4990, 4990..5000]
            .into_iter()
            .map(|r| KdTree::build(pts[r].to_vec()))
            .collect();
        for _ in 0..200 {
            let q = pts[rng.below(5000) as usize].1;
            let mut nb = Neighbours::default();
            for t in &trees {
                t.knn_into(&q, 40, &mut nb);
            }
            assert_eq!(nb.as_slice(), &linear(&pts, &q, 40)[..], "seed 73");
        }
    }

    /// On one thread a build's critical path is its serial steps plus the longer half at each
    /// parallel split: positive, and never more than the build's own wall time (the clock
    /// readings nest inside it). A tree below the parallel size counts whole.
    #[test]
    fn build_span_is_at_most_the_build_time() {
        let mut rng = Stream::new(&[75]);
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        for n in [100, PARALLEL_BUILD - 1, 4 * PARALLEL_BUILD + 17] {
            let pts = points::<8>(&mut rng, n, false);
            let t = Instant::now();
            let tree = one.install(|| KdTree::build(pts));
            let wall = t.elapsed().as_nanos() as u64;
            let span = tree.build_span_ns();
            assert!(
                span > 0 && span <= wall,
                "n {n}: span {span} ns, wall {wall} ns, seed 75"
            );
        }
    }

    /// The tree is a function of the point set: input order and thread count do not matter.
    #[test]
    fn structure_depends_on_the_point_set_alone() {
        let mut rng = Stream::new(&[74]);
        let pts = points::<8>(&mut rng, 40_000, true);
        let serial = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| KdTree::build(pts.clone()));
        let mut reversed = pts.clone();
        reversed.reverse();
        let par = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap()
            .install(|| KdTree::build(reversed));
        let a: Vec<u32> = serial.entries().iter().map(|e| e.0).collect();
        let b: Vec<u32> = par.entries().iter().map(|e| e.0).collect();
        let leaves = |t: &KdTree<8>| {
            t.nodes
                .iter()
                .map(|n| (n.dim, n.right, n.start, n.end, n.split.to_bits()))
                .collect::<Vec<_>>()
        };
        assert_eq!(leaves(&serial), leaves(&par));
        // Same leaves hold the same sets (their order inside a leaf may differ).
        for n in serial.nodes.iter().filter(|n| n.dim == IS_LEAF) {
            let r = n.start as usize..n.end as usize;
            let mut x = a[r.clone()].to_vec();
            let mut y = b[r].to_vec();
            x.sort_unstable();
            y.sort_unstable();
            assert_eq!(x, y);
        }
    }

    #[test]
    fn node_count_matches_the_layout() {
        for m in [1usize, 16, 17, 33, 1000, 12_345] {
            let pts: Vec<(u32, [f64; 2])> = (0..m as u32).map(|i| (i, [i as f64, 0.0])).collect();
            let t = KdTree::build(pts);
            assert_eq!(t.nodes.len(), node_count(m));
            assert_eq!(
                t.nodes
                    .iter()
                    .filter(|n| n.dim == IS_LEAF)
                    .map(|n| n.end - n.start)
                    .sum::<u32>() as usize,
                m
            );
        }
    }
}
