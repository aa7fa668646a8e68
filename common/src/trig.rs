//! `sincos` for the hot paths: `libm::sincos` bit for bit, with its common case inlined.
//!
//! Forward kinematics takes the sine and cosine of half bend angles (almost always within
//! `pi / 4`) for every sample point it places, millions of times per evaluation. `libm`'s
//! `sincos` is an out-of-line call whose kernels `k_sin` and `k_cos` each square the argument
//! again; where its high-word test puts `|x|` between about `2^-27 sqrt 2` and `pi / 4` it
//! needs no argument reduction and is those two polynomials alone. This module evaluates that
//! case inline with `libm`'s coefficients and exactly its operations in its order (Rust never
//! contracts `a * b + c` into a fused multiply-add), so the result has the same bits, and
//! calls `libm::sincos` for every other argument. `matches_libm_bit_for_bit` checks the
//! equality on the whole range and at the branch boundaries.

// libm's k_sin.rs and k_cos.rs (FreeBSD msun, Sun Microsystems: "Permission to use, copy,
// modify, and distribute this software is freely granted, provided that this notice is
// preserved"), with their decimal literals, which round to the documented bits.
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

/// Whether `libm::sincos(x)` is its two kernels alone.
#[inline(always)]
fn in_kernel_range(x: f64) -> bool {
    let ix = ((x.to_bits() >> 32) as u32) & 0x7fff_ffff;
    (TINY_HIGH..=PIO4_HIGH).contains(&ix)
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

/// `(sin x, cos x)`, the bits of `libm::sincos(x)`.
#[inline(always)]
pub fn sincos(x: f64) -> (f64, f64) {
    if in_kernel_range(x) {
        kernels(x)
    } else {
        libm::sincos(x)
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
            same(seed, rng.range(-1e3, 1e3));
            let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
            same(seed, sign * libm::exp2(rng.range(-40.0, 1.0)));
        }
        // Both sides of each branch boundary, and the special values.
        for high in [PIO4_HIGH, PIO4_HIGH + 1, TINY_HIGH - 1, TINY_HIGH] {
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
