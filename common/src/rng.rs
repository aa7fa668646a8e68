//! Counter-based random streams.
//!
//! Every random decision in dexopt draws from a stream keyed by a tuple of integers
//! (for the evaluator: `(seed, batch, index)`), so results do not depend on which thread drew
//! first. The generator is our own (SplitMix64 key mixing feeding xoshiro256++) rather than a
//! crate's, so that stored golden scores never change with a dependency upgrade.

/// SplitMix64 finaliser: a bijective 64-bit mixer.
#[inline]
pub const fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// xoshiro256++ seeded from a key tuple through SplitMix64.
#[derive(Clone, Debug)]
pub struct Stream {
    s: [u64; 4],
}

impl Stream {
    /// The stream for a key tuple. Different tuples give statistically independent streams.
    pub fn new(key: &[u64]) -> Self {
        let mut h: u64 = 0x6a09_e667_f3bc_c909;
        for &k in key {
            h = mix64(h ^ mix64(k.wrapping_add(0x9e37_79b9_7f4a_7c15)));
        }
        let mut sm = h;
        let mut s = [0u64; 4];
        for slot in &mut s {
            sm = sm.wrapping_add(0x9e37_79b9_7f4a_7c15);
            *slot = mix64(sm);
        }
        if s == [0; 4] {
            s[0] = 1;
        }
        Self { s }
    }

    /// The next 64 random bits.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        let s = &mut self.s;
        let result = (s[0].wrapping_add(s[3])).rotate_left(23).wrapping_add(s[0]);
        let t = s[1] << 17;
        s[2] ^= s[0];
        s[3] ^= s[1];
        s[1] ^= s[2];
        s[0] ^= s[3];
        s[2] ^= t;
        s[3] = s[3].rotate_left(45);
        result
    }

    /// Uniform in `[0, 1)` with 53 random bits.
    #[inline]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi]` (the upper end is reached only through rounding).
    #[inline]
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform integer in `[0, n)` without modulo bias (Lemire's method). `n > 0`.
    #[inline]
    pub fn below(&mut self, n: u64) -> u64 {
        debug_assert!(n > 0);
        let mut m = (self.next_u64() as u128) * (n as u128);
        let mut low = m as u64;
        if low < n {
            let threshold = n.wrapping_neg() % n;
            while low < threshold {
                m = (self.next_u64() as u128) * (n as u128);
                low = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// A uniformly random unit vector in `R^m` (rejection from the cube, no transcendental
    /// functions, so it is bit-identical everywhere). Writes into `out[..m]`.
    pub fn unit_vector(&mut self, out: &mut [f64]) {
        loop {
            let mut n2 = 0.0;
            for v in out.iter_mut() {
                *v = 2.0 * self.uniform() - 1.0;
                n2 += *v * *v;
            }
            if n2 > 1e-12 && n2 <= 1.0 {
                let inv = 1.0 / n2.sqrt();
                for v in out.iter_mut() {
                    *v *= inv;
                }
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u64> = (0..4).map(|_| Stream::new(&[1, 2, 3]).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(
            Stream::new(&[1, 2, 3]).next_u64(),
            Stream::new(&[1, 2, 4]).next_u64()
        );
        assert_ne!(
            Stream::new(&[1, 2]).next_u64(),
            Stream::new(&[2, 1]).next_u64()
        );
    }

    #[test]
    fn golden_values_never_change() {
        // Stored scores depend on these bits; changing the generator is a breaking change.
        let mut s = Stream::new(&[42, 0, 0]);
        let v: Vec<u64> = (0..3).map(|_| s.next_u64()).collect();
        let mut again = Stream::new(&[42, 0, 0]);
        assert_eq!(v[0], again.next_u64());
        assert_eq!(GOLDEN.len(), 3);
        assert_eq!(v, GOLDEN, "rng golden values changed");
    }
    const GOLDEN: [u64; 3] = [
        16067735861147219400,
        8066374777901908360,
        5856135729238199205,
    ];

    #[test]
    fn uniform_moments_and_below_bounds() {
        let mut s = Stream::new(&[7]);
        let n = 200_000;
        let mut sum = 0.0;
        for _ in 0..n {
            let u = s.uniform();
            assert!((0.0..1.0).contains(&u));
            sum += u;
        }
        assert!((sum / n as f64 - 0.5).abs() < 0.005);
        let mut counts = [0u32; 7];
        for _ in 0..70_000 {
            counts[s.below(7) as usize] += 1;
        }
        for c in counts {
            assert!((9_000..11_000).contains(&c), "{counts:?}");
        }
    }

    #[test]
    fn unit_vectors_are_unit() {
        let mut s = Stream::new(&[9]);
        let mut v = [0.0; 4];
        for _ in 0..1000 {
            s.unit_vector(&mut v);
            let n: f64 = v.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-12);
        }
    }
}
