//! `sincos` for the hot paths: `libm::sincos` bit for bit, with its common cases inlined.
//!
//! Forward kinematics takes the sine and cosine of half bend angles and of bending-plane
//! angles for every sample point it places, millions of times per evaluation. `libm`'s
//! `sincos` is an out-of-line call, and its argument reduction another. Where its high-word
//! test puts `|x|` between about `2^-27 sqrt 2` and `pi / 4` it needs no reduction and is the
//! kernels `k_sin` and `k_cos` alone. Up to about `5 pi / 4` (bends past 90 degrees, whose
//! half angles pass `pi / 4`, and bending-plane angles in `[-pi, pi]`) `rem_pio2` subtracts
//! one or two multiples of a two-part `pi / 2`, and the kernels take the remainder's tail.
//! This module evaluates both cases inline with `libm`'s constants and exactly its
//! operations in its order (Rust never contracts `a * b + c` into a fused multiply-add), so
//! the result has the same bits, and calls `libm::sincos` for every other argument
//! (including those `rem_pio2` sends to its careful path because they lie close to a
//! multiple of `pi / 2`). `matches_libm_bit_for_bit` checks the equality on the whole range
//! and at the branch boundaries.

// libm's k_sin.rs, k_cos.rs and rem_pio2.rs (FreeBSD msun, Sun Microsystems: "Permission to
// use, copy, modify, and distribute this software is freely granted, provided that this
// notice is preserved"), with their decimal literals, which round to the documented bits.
#![allow(clippy::excessive_precision)]
const S1: f64 = -1.66666666666666324348e-01;
const S2: f64 = 8.33333333332248946124e-03;
const S3: f64 = -1.98412698298579493134e-04;
const S4: f64 = 2.75573137070700676789e-06;
const S5: f64 = -2.50507602534068634195e-08;
const S6: f64 = 1.58969099521155010221e-10;
const C1: f64 = 4.16666666666666019037e-02;
const C2: f64 = -1.38888888888741095749e-03;
const C3: f64 = 2.48015872894767294178e-05;
const C4: f64 = -2.75573143513906633035e-07;
const C5: f64 = 2.08757232129817482790e-09;
const C6: f64 = -1.13596475577881948265e-11;

/// High words bounding `libm::sincos`'s kernel-only case (its `|x| ~< pi/4` and `|x| <
/// 2^-27 sqrt 2` tests).
const PIO4_HIGH: u32 = 0x3fe9_21fb;
const TINY_HIGH: u32 = 0x3e46_a09e;

/// `rem_pio2`'s high-word bounds of its one- and two-multiple cases (`|x| ~<= 3 pi/4` and
/// `~<= 5 pi/4`), and the low 20 bits of the high word that send `|x| ~= pi/2, pi` to its
/// careful ("medium") path instead.
const PIO3_4_HIGH: u32 = 0x4002_d97c;
const PIO5_4_HIGH: u32 = 0x400f_6a7a;
const NEAR_PIO2_LOW20: u32 = 0x9_21fb;

/// The first 33 bits of `pi / 2`, and `pi / 2` less them.
const PIO2_1: f64 = 1.57079632673412561417e+00;
const PIO2_1T: f64 = 6.07710050650619224932e-11;

/// `|x|`'s high word, as `libm` tests it.
#[inline(always)]
fn high_word(x: f64) -> u32 {
    ((x.to_bits() >> 32) as u32) & 0x7fff_ffff
}

/// `k_sin(x, 0.0, 0)` and `k_cos(x, 0.0)`, term for term.
#[inline(always)]
fn kernels(x: f64) -> (f64, f64) {
    let z = x * x;
    let w = z * z;
    let r = S2 + z * (S3 + z * S4) + z * w * (S5 + z * S6);
    let v = z * x;
    let s = x + v * (S1 + z * r);
    let rc = z * (C1 + z * (C2 + z * C3)) + w * w * (C4 + z * (C5 + z * C6));
    let hz = 0.5 * z;
    let wc = 1.0 - hz;
    let c = wc + (((1.0 - wc) - hz) + (z * rc - x * 0.0));
    (s, c)
}

/// `k_sin(x, y, 1)` and `k_cos(x, y)` for a remainder `x + y`, term for term. (Not
/// [`kernels`] with `y = 0`: libm's `k_sin` rounds differently with a tail. As separate
/// `k_sin`, `k_cos` functions shared by both cases the build ran 0.7% more instructions.)
#[inline(always)]
fn kernels_with_tail(x: f64, y: f64) -> (f64, f64) {
    let z = x * x;
    let w = z * z;
    let r = S2 + z * (S3 + z * S4) + z * w * (S5 + z * S6);
    let v = z * x;
    let s = x - ((z * (0.5 * y - v * r) - y) - v * S1);
    let rc = z * (C1 + z * (C2 + z * C3)) + w * w * (C4 + z * (C5 + z * C6));
    let hz = 0.5 * z;
    let wc = 1.0 - hz;
    let c = wc + (((1.0 - wc) - hz) + (z * rc - x * y));
    (s, c)
}

/// `rem_pio2(x)` where it subtracts one or two multiples of `pi / 2` directly (`pi/4 <~ |x|
/// <~ 5 pi/4`, not near `pi / 2` or `pi`): `(n, y0, y1)` with `x ~= n pi/2 + y0 + y1`.
/// `None` elsewhere.
#[inline(always)]
fn reduce_once_or_twice(x: f64, ix: u32) -> Option<(i32, f64, f64)> {
    if ix <= PIO4_HIGH || ix > PIO5_4_HIGH || (ix & 0xf_ffff) == NEAR_PIO2_LOW20 {
        return None;
    }
    let negative = (x.to_bits() >> 63) != 0;
    Some(match (ix <= PIO3_4_HIGH, negative) {
        (true, false) => {
            let z = x - PIO2_1;
            let y0 = z - PIO2_1T;
            (1, y0, (z - y0) - PIO2_1T)
        }
        (true, true) => {
            let z = x + PIO2_1;
            let y0 = z + PIO2_1T;
            (-1, y0, (z - y0) + PIO2_1T)
        }
        (false, false) => {
            let z = x - 2.0 * PIO2_1;
            let y0 = z - 2.0 * PIO2_1T;
            (2, y0, (z - y0) - 2.0 * PIO2_1T)
        }
        (false, true) => {
            let z = x + 2.0 * PIO2_1;
            let y0 = z + 2.0 * PIO2_1T;
            (-2, y0, (z - y0) + 2.0 * PIO2_1T)
        }
    })
}

/// `(sin x, cos x)`, the bits of `libm::sincos(x)`.
#[inline(always)]
pub fn sincos(x: f64) -> (f64, f64) {
    let ix = high_word(x);
    if (TINY_HIGH..=PIO4_HIGH).contains(&ix) {
        return kernels(x);
    }
    match reduce_once_or_twice(x, ix) {
        Some((n, y0, y1)) => {
            let (s, c) = kernels_with_tail(y0, y1);
            match n & 3 {
                0 => (s, c),
                1 => (c, -s),
                2 => (-s, -c),
                _ => (-c, s),
            }
        }
        None => libm::sincos(x),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    fn same(seed: u64, x: f64) {
        let (s, c) = sincos(x);
        let (ls, lc) = libm::sincos(x);
        assert_eq!(
            (s.to_bits(), c.to_bits()),
            (ls.to_bits(), lc.to_bits()),
            "seed {seed}: x = {x:e} ({:#018x})",
            x.to_bits()
        );
    }

    #[test]
    fn matches_libm_bit_for_bit() {
        let seed = 93u64;
        let mut rng = Stream::new(&[seed]);
        for _ in 0..200_000 {
            // Uniform on the kernel range and beyond it, and log-uniform towards zero.
            same(seed, rng.range(-1.0, 1.0));
            same(seed, rng.range(-4.0, 4.0));
            same(seed, rng.range(-8.0, 8.0));
            same(seed, rng.range(-1e3, 1e3));
            let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
            same(seed, sign * libm::exp2(rng.range(-40.0, 1.0)));
        }
        // Around the reduction's multiples of pi/2 (where its careful path takes over) and
        // its case boundaries, to the last bits.
        for centre in [0.5f64, 1.0, 1.5, 2.0, 2.5, 3.0].map(|m| m * std::f64::consts::FRAC_PI_2) {
            for ulps in -3000i64..=3000 {
                let x = f64::from_bits((centre.to_bits() as i64 + ulps) as u64);
                same(seed, x);
                same(seed, -x);
            }
            for _ in 0..20_000 {
                same(seed, centre + rng.range(-1e-6, 1e-6));
                same(seed, -centre + rng.range(-1e-3, 1e-3));
            }
        }
        // Both sides of each branch boundary, and the special values.
        for high in [
            PIO4_HIGH,
            PIO4_HIGH + 1,
            TINY_HIGH - 1,
            TINY_HIGH,
            PIO3_4_HIGH,
            PIO3_4_HIGH + 1,
            PIO5_4_HIGH,
            PIO5_4_HIGH + 1,
            0x3ff9_21fb,
            0x4009_21fb,
            0x3ff9_21fa,
            0x3ff9_21fc,
            0x4009_21fa,
            0x4009_21fc,
        ] {
            for low in [0u32, 1, 0x5444_2d18, u32::MAX] {
                let bits = (u64::from(high) << 32) | u64::from(low);
                same(seed, f64::from_bits(bits));
                same(seed, -f64::from_bits(bits));
            }
        }
        for x in [
            0.0,
            -0.0,
            std::f64::consts::FRAC_PI_4,
            -std::f64::consts::FRAC_PI_4,
            std::f64::consts::PI,
            f64::MIN_POSITIVE,
            5e-324,
            f64::MAX,
            f64::INFINITY,
        ] {
            same(seed, x);
        }
        let (s, c) = sincos(f64::NAN);
        assert!(s.is_nan() && c.is_nan());
    }
}
