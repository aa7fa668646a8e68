//! The centerline search's priority queue: a radix heap (Ahuja, Mehlhorn, Orlin and Tarjan
//! 1990) over the keys `(cost bits, voxel)`.
//!
//! Dijkstra's search pops keys in increasing order and, a step adding a non-negative cost,
//! pushes almost only keys above the last one popped, which is what a radix heap needs: a key
//! sits in the bucket of the highest bit where it differs from the last key popped, so a push
//! is an append and a pop redistributes one bucket into lower ones, all sequential memory.
//! The binary heap it replaces (`BinaryHeap` with a new entry per improvement) missed the
//! cache at every level of every sift-down on large volumes, and was most of the preprocessing
//! (docs/MODEL.md, "Centerline").
//!
//! "Almost": where a path's cost is so large that a step rounds to nothing (weights reach
//! `16^16` at the largest power), a neighbour is pushed at the cost just popped, and a
//! smaller voxel index makes its key the smaller. Such keys wait in a small binary heap that
//! pops before the buckets (every bucket key is at least the last popped, so above them).
//! The queue is therefore a min-queue for any keys, and pops them in the binary heap's order
//! exactly: keys are distinct (a voxel's entries differ in cost), so the settled voxels, and
//! the path, are the same (`pops_in_the_order_of_a_binary_heap`,
//! `any_keys_pop_as_from_a_binary_heap`).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

/// Keys are `cost.to_bits() << 32 | voxel`: a non-negative cost's bits order as the cost, and
/// ties go to the smaller voxel, as the tuples `(bits, voxel)` of the binary heap did.
#[inline]
fn key(cost: f64, voxel: u32) -> u128 {
    (u128::from(cost.to_bits()) << 32) | u128::from(voxel)
}

/// Bucket `0` holds keys equal to the last popped, bucket `b` those whose highest bit that
/// differs from it is bit `b - 1`.
const BUCKETS: usize = 129;

/// Voxels by cost, popped least first (lazily: a voxel pushed again at a lower cost keeps
/// its old entry, which the search skips once the voxel is settled).
#[derive(Debug)]
pub(crate) struct Frontier {
    /// The last key popped from the buckets (0 before any): every bucket key is at least this.
    last: u128,
    buckets: Vec<Vec<u128>>,
    /// Keys in the buckets.
    len: usize,
    /// Keys pushed below `last`.
    below: BinaryHeap<Reverse<u128>>,
}

impl Frontier {
    pub(crate) fn new() -> Self {
        Self {
            last: 0,
            buckets: vec![Vec::new(); BUCKETS],
            len: 0,
            below: BinaryHeap::new(),
        }
    }

    #[inline]
    fn bucket(&self, k: u128) -> usize {
        (u128::BITS - (k ^ self.last).leading_zeros()) as usize
    }

    /// Adds `voxel` at `cost` (non-negative).
    #[inline]
    pub(crate) fn push(&mut self, cost: f64, voxel: u32) {
        debug_assert!(cost >= 0.0, "negative cost {cost}");
        let k = key(cost, voxel);
        if k < self.last {
            self.below.push(Reverse(k));
            return;
        }
        let b = self.bucket(k);
        self.buckets[b].push(k);
        self.len += 1;
    }

    /// The least key, removed, as `(cost, voxel)`.
    #[inline]
    pub(crate) fn pop(&mut self) -> Option<(f64, u32)> {
        let k = match self.below.pop() {
            Some(Reverse(k)) => k,
            None => self.pop_bucket()?,
        };
        Some((f64::from_bits((k >> 32) as u64), k as u32))
    }

    fn pop_bucket(&mut self) -> Option<u128> {
        if self.len == 0 {
            return None;
        }
        if self.buckets[0].is_empty() {
            let b = (1..BUCKETS)
                .find(|&b| !self.buckets[b].is_empty())
                .expect("a non-empty bucket");
            let mut moving = std::mem::take(&mut self.buckets[b]);
            self.last = *moving.iter().min().expect("non-empty");
            // Every key of bucket `b` shares the bits above `b - 1` with the new minimum and
            // differs from it below: each lands in a lower bucket.
            for k in moving.drain(..) {
                let to = self.bucket(k);
                self.buckets[to].push(k);
            }
            // (Dropped: a bucket emptied this way fills again only after many pops, and keeping
            // every bucket's largest capacity cost more memory than the binary heap.)
            drop(moving);
        }
        self.len -= 1;
        Some(self.buckets[0].pop().expect("the minimum is in bucket 0"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;
    use std::cmp::Reverse;
    use std::collections::BinaryHeap;

    /// A Dijkstra search over a random graph, run with each queue: the settled voxels in order.
    fn settle_order(seed: u64, n: usize, degree: usize, binary: bool) -> Vec<u32> {
        let mut rng = Stream::new(&[seed, 0]);
        // Costs on a coarse lattice, so that many paths tie exactly and the voxel index
        // decides.
        let edges: Vec<Vec<(u32, f64)>> = (0..n)
            .map(|_| {
                (0..degree)
                    .map(|_| (rng.below(n as u64) as u32, (1 + rng.below(4)) as f64 * 0.25))
                    .collect()
            })
            .collect();
        let mut cost = vec![f64::INFINITY; n];
        let mut done = vec![false; n];
        let mut order = Vec::new();
        cost[0] = 0.0;
        let mut binary_heap = BinaryHeap::new();
        let mut radix = Frontier::new();
        binary_heap.push(Reverse((0u64, 0u32)));
        radix.push(0.0, 0);
        loop {
            let next = if binary {
                binary_heap
                    .pop()
                    .map(|Reverse((b, v))| (f64::from_bits(b), v))
            } else {
                radix.pop()
            };
            let Some((c, i)) = next else { break };
            if done[i as usize] {
                continue;
            }
            assert_eq!(c.to_bits(), cost[i as usize].to_bits(), "seed {seed}");
            done[i as usize] = true;
            order.push(i);
            for &(j, w) in &edges[i as usize] {
                let nc = c + w;
                if !done[j as usize] && nc < cost[j as usize] {
                    cost[j as usize] = nc;
                    if binary {
                        binary_heap.push(Reverse((nc.to_bits(), j)));
                    } else {
                        radix.push(nc, j);
                    }
                }
            }
        }
        order
    }

    #[test]
    fn pops_in_the_order_of_a_binary_heap() {
        for seed in 1..40u64 {
            let n = 1 + (seed as usize * 37) % 900;
            for degree in [1, 3, 8, 26] {
                let binary = settle_order(seed, n, degree, true);
                let radix = settle_order(seed, n, degree, false);
                assert_eq!(binary, radix, "seed {seed}, n {n}, degree {degree}");
            }
        }
    }

    #[test]
    fn pops_every_key_once_in_order() {
        let mut rng = Stream::new(&[7, 1]);
        let keys: Vec<(f64, u32)> = (0..2000).map(|v| (rng.below(50) as f64 * 0.5, v)).collect();
        let mut f = Frontier::new();
        for &(c, v) in keys.iter().rev() {
            f.push(c, v);
        }
        let mut got = Vec::new();
        while let Some(k) = f.pop() {
            got.push(k);
        }
        let mut want = keys;
        want.sort_by_key(|&(c, v)| (c.to_bits(), v));
        assert_eq!(got, want);
        assert!(f.pop().is_none());
    }

    /// Pushes and pops interleaved at random, keys below the last popped included: the
    /// binary heap's order.
    #[test]
    fn any_keys_pop_as_from_a_binary_heap() {
        for seed in 0..50u64 {
            let mut rng = Stream::new(&[seed, 3]);
            let (mut f, mut oracle) = (Frontier::new(), BinaryHeap::new());
            let mut next_voxel = 0u32;
            for _ in 0..3000 {
                if rng.below(3) == 0 {
                    let got = f.pop();
                    let want = oracle.pop().map(|Reverse((b, v))| (f64::from_bits(b), v));
                    assert_eq!(got, want, "seed {seed}");
                } else {
                    // Few distinct costs, so many keys tie on cost below the last popped.
                    let c = rng.below(8) as f64 * 0.5;
                    let v = if rng.below(2) == 0 {
                        next_voxel
                    } else {
                        rng.below(u64::from(next_voxel) + 1) as u32 + 1_000_000
                    };
                    next_voxel += 1;
                    f.push(c, v);
                    oracle.push(Reverse((c.to_bits(), v)));
                }
            }
            while let Some(Reverse((b, v))) = oracle.pop() {
                assert_eq!(f.pop(), Some((f64::from_bits(b), v)), "seed {seed}");
            }
            assert_eq!(f.pop(), None, "seed {seed}");
        }
    }
}
