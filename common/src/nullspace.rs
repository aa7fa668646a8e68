//! The two Jacobian steps of Algorithm 1: damped least squares towards a goal, and a random
//! self-motion inside the null space of `J`.
//!
//! The null-space basis comes from an SVD (one-sided Jacobi on `J^T`, completed to `R^6` by
//! Gram-Schmidt). It is written here rather than taken from nalgebra because nalgebra's SVD
//! calls the platform `hypot`, whose last bit differs between CPUs; this one uses only `+ - * /`
//! and `sqrt`, which IEEE 754 rounds identically everywhere. Tests check it against nalgebra.

use nalgebra::{Matrix3, Matrix3x6, Vector3};

/// `dq = (J^T J + lambda^2 I)^-1 J^T dx`, computed as `J^T (J J^T + lambda^2 I)^-1 dx` (the same
/// matrix, a 3 x 3 instead of a 6 x 6 solve). `lambda = 1` is the paper's step.
pub fn dls_step(j: &Matrix3x6<f64>, dx: &Vector3<f64>, lambda: f64) -> [f64; 6] {
    let mut m: Matrix3<f64> = j * j.transpose();
    let l2 = lambda * lambda;
    for i in 0..3 {
        m[(i, i)] += l2;
    }
    let y = solve_spd3(&m, dx);
    let dq = j.transpose() * y;
    [dq[0], dq[1], dq[2], dq[3], dq[4], dq[5]]
}

/// Cholesky solve of a 3 x 3 symmetric positive-definite system.
fn solve_spd3(m: &Matrix3<f64>, b: &Vector3<f64>) -> Vector3<f64> {
    let l00 = m[(0, 0)].sqrt();
    let l10 = m[(1, 0)] / l00;
    let l20 = m[(2, 0)] / l00;
    let l11 = (m[(1, 1)] - l10 * l10).sqrt();
    let l21 = (m[(2, 1)] - l20 * l10) / l11;
    let l22 = (m[(2, 2)] - l20 * l20 - l21 * l21).sqrt();
    let z0 = b[0] / l00;
    let z1 = (b[1] - l10 * z0) / l11;
    let z2 = (b[2] - l20 * z0 - l21 * z1) / l22;
    let x2 = z2 / l22;
    let x1 = (z1 - l21 * x2) / l11;
    let x0 = (z0 - l10 * x1 - l20 * x2) / l00;
    Vector3::new(x0, x1, x2)
}

/// An orthonormal basis of the null space of a 3 x 6 Jacobian: `basis[..dim]`.
#[derive(Clone, Copy, Debug)]
pub struct NullSpace {
    pub dim: usize,
    pub basis: [[f64; 6]; 6],
    /// Singular values of `J`, descending.
    pub singular_values: [f64; 3],
}

impl NullSpace {
    /// A random unit combination of the basis vectors, `coeffs` a unit vector of length `dim`.
    pub fn combine(&self, coeffs: &[f64]) -> [f64; 6] {
        let mut v = [0.0; 6];
        for (c, b) in coeffs.iter().zip(&self.basis[..self.dim]) {
            for i in 0..6 {
                v[i] += c * b[i];
            }
        }
        v
    }
}

/// How far below the largest estimated squared residual a completion candidate is skipped
/// (the estimates are accurate to ~1e-14; see [`null_space`]).
const SCREEN: f64 = 1e-6;

/// Relative tolerance below which a singular value counts as zero.
pub const RANK_TOL: f64 = 1e-10;

#[inline]
fn dot6(a: &[f64; 6], b: &[f64; 6]) -> f64 {
    let mut s = 0.0;
    for i in 0..6 {
        s += a[i] * b[i];
    }
    s
}

/// The null space of `j` by SVD (see the module docs).
pub fn null_space(j: &Matrix3x6<f64>) -> NullSpace {
    null_space_screened(j, SCREEN)
}

/// [`null_space`] with the completion's screen at `screen` (`INFINITY`: every candidate is
/// computed, the reference its tests compare against).
fn null_space_screened(j: &Matrix3x6<f64>, screen: f64) -> NullSpace {
    // Columns of J^T, i.e. rows of J.
    let mut a = [[0.0; 6]; 3];
    for (r, row) in a.iter_mut().enumerate() {
        for c in 0..6 {
            row[c] = j[(r, c)];
        }
    }
    // One-sided Jacobi: rotate pairs of columns until they are mutually orthogonal.
    for _sweep in 0..60 {
        let mut rotated = false;
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            let alpha = dot6(&a[p], &a[p]);
            let beta = dot6(&a[q], &a[q]);
            let gamma = dot6(&a[p], &a[q]);
            if gamma == 0.0 || gamma.abs() <= 1e-15 * (alpha * beta).sqrt() {
                continue;
            }
            rotated = true;
            let zeta = (beta - alpha) / (2.0 * gamma);
            let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
            let c = 1.0 / (1.0 + t * t).sqrt();
            let s = c * t;
            for i in 0..6 {
                let x = a[p][i];
                let y = a[q][i];
                a[p][i] = c * x - s * y;
                a[q][i] = s * x + c * y;
            }
        }
        if !rotated {
            break;
        }
    }
    let mut sv = [0.0; 3];
    for i in 0..3 {
        sv[i] = dot6(&a[i], &a[i]).sqrt();
    }
    let smax = sv.iter().cloned().fold(0.0, f64::max);
    // Orthonormal basis of the row space.
    // A fixed array, not a Vec: this runs for every self-motion step (no allocation per sample).
    let mut span = [[0.0f64; 6]; 6];
    let mut spanned = 0usize;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&x, &y| sv[y].total_cmp(&sv[x]).then(x.cmp(&y)));
    for &i in &order {
        if smax > 0.0 && sv[i] > RANK_TOL * smax {
            let mut u = a[i];
            for x in &mut u {
                *x /= sv[i];
            }
            span[spanned] = u;
            spanned += 1;
        }
    }
    let rank = spanned;
    // Complete to R^6: repeatedly take the unit vector e_k with the largest residual.
    let mut basis = [[0.0; 6]; 6];
    let dim = 6 - rank;
    for slot in basis.iter_mut().take(dim) {
        // The squared residual of `e_k` is `1 - sum_u u_k^2` for an orthonormal span: a
        // cheap estimate, within ~1e-14 of what the two passes below compute. Their sum is
        // `6 - spanned >= 1`, so the largest is at least 1/6; a candidate more than `SCREEN`
        // below the largest estimate cannot have the largest computed norm, and skipping it
        // leaves the choice (the first largest, in `k` order) and its bits unchanged.
        let mut est = [1.0f64; 6];
        for u in &span[..spanned] {
            for k in 0..6 {
                est[k] -= u[k] * u[k];
            }
        }
        let top = est.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mut best = [0.0; 6];
        let mut best_norm = -1.0;
        for k in 0..6 {
            if est[k] < top - screen {
                continue;
            }
            let mut v = [0.0; 6];
            v[k] = 1.0;
            // Two passes of Gram-Schmidt for orthogonality to working precision.
            for _ in 0..2 {
                for u in &span[..spanned] {
                    let d = dot6(&v, u);
                    for i in 0..6 {
                        v[i] -= d * u[i];
                    }
                }
            }
            let n = dot6(&v, &v).sqrt();
            if n > best_norm {
                best_norm = n;
                best = v;
            }
        }
        for x in &mut best {
            *x /= best_norm;
        }
        *slot = best;
        span[spanned] = best;
        spanned += 1;
    }
    let mut singular_values = [sv[order[0]], sv[order[1]], sv[order[2]]];
    for s in &mut singular_values {
        if *s <= RANK_TOL * smax {
            *s = 0.0;
        }
    }
    NullSpace {
        dim,
        basis,
        singular_values,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::ArmKinematics;
    use crate::rng::Stream;
    use crate::robot::{Arm, Design, RobotModel};
    use nalgebra::{DMatrix, Matrix6};

    fn random_jacobians(seed: u64, n: usize) -> Vec<Matrix3x6<f64>> {
        let mut rng = Stream::new(&[seed]);
        let model = RobotModel::default();
        (0..n)
            .map(|i| {
                let arm = if i % 2 == 0 { Arm::Left } else { Arm::Right };
                let d = Design::new([
                    rng.range(0.0, 50.0),
                    rng.range(0.0, 50.0),
                    rng.range(0.0, 50.0),
                ])
                .unwrap();
                let k = ArmKinematics::new(&model, arm, d);
                let mut q = k.limits.sample(&mut rng);
                if i % 7 == 0 {
                    q = [0.0; 6]; // straight: rank-deficient
                }
                k.jacobian(&q)
            })
            .collect()
    }

    #[test]
    fn null_space_is_orthonormal_and_annihilated() {
        for (i, j) in random_jacobians(21, 2000).iter().enumerate() {
            let ns = null_space(j);
            let scale = j.norm().max(1.0);
            for a in 0..ns.dim {
                let v = nalgebra::Vector6::from_row_slice(&ns.basis[a]);
                assert!((j * v).norm() < 1e-9 * scale, "case {i}: J v = {}", j * v);
                for b in 0..ns.dim {
                    let w = nalgebra::Vector6::from_row_slice(&ns.basis[b]);
                    let want = if a == b { 1.0 } else { 0.0 };
                    assert!((v.dot(&w) - want).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn null_space_matches_nalgebra_svd() {
        // Oracle: nalgebra's SVD of the zero-padded 6 x 6 matrix gives the full V; the null
        // space projector must be the same whatever basis either side picked.
        for (i, j) in random_jacobians(22, 500).iter().enumerate() {
            let ns = null_space(j);
            let mut padded = Matrix6::zeros();
            padded.fixed_view_mut::<3, 6>(0, 0).copy_from(j);
            let svd = DMatrix::from_iterator(6, 6, padded.iter().cloned()).svd(false, true);
            let vt = svd.v_t.unwrap();
            let smax = svd.singular_values.max();
            let mut p_ref = DMatrix::<f64>::zeros(6, 6);
            let mut dim_ref = 0;
            for r in 0..6 {
                if svd.singular_values[r] <= RANK_TOL * smax {
                    let v = vt.row(r).transpose();
                    p_ref += &v * v.transpose();
                    dim_ref += 1;
                }
            }
            assert_eq!(ns.dim, dim_ref, "case {i}");
            let mut p = DMatrix::<f64>::zeros(6, 6);
            for a in 0..ns.dim {
                let v = nalgebra::DVector::from_row_slice(&ns.basis[a]);
                p += &v * v.transpose();
            }
            assert!((p - p_ref).norm() < 1e-8, "case {i}");
        }
    }

    #[test]
    fn screened_completion_is_bit_identical_to_the_full_one() {
        // Random arms and designs, straight and clamped configurations among them, and
        // Jacobians with exactly tied columns (zeroed rows and duplicated columns).
        let mut js = random_jacobians(71, 4000);
        let mut rng = Stream::new(&[72]);
        for i in 0..2000 {
            let mut j = js[i];
            match i % 4 {
                0 => j.row_mut(rng.below(3) as usize).fill(0.0),
                1 => {
                    let (a, b) = (rng.below(6) as usize, rng.below(6) as usize);
                    let c = j.column(a).into_owned();
                    j.set_column(b, &c);
                }
                2 => j = Matrix3x6::zeros(),
                _ => j.column_mut(rng.below(6) as usize).fill(0.0),
            }
            js.push(j);
        }
        for (i, j) in js.iter().enumerate() {
            let a = null_space(j);
            let b = null_space_screened(j, f64::INFINITY);
            assert_eq!(a.dim, b.dim, "seeds 71/72 case {i}");
            for (x, y) in a.basis.iter().flatten().zip(b.basis.iter().flatten()) {
                assert_eq!(x.to_bits(), y.to_bits(), "seeds 71/72 case {i}");
            }
        }
    }

    #[test]
    fn straight_configuration_has_rank_two() {
        let k = ArmKinematics::new(
            &RobotModel::default(),
            Arm::Left,
            Design::new([30.0, 20.0, 30.0]).unwrap(),
        );
        let ns = null_space(&k.jacobian(&[0.0; 6]));
        assert_eq!(ns.dim, 4);
        assert_eq!(ns.singular_values[2], 0.0);
    }

    #[test]
    fn dls_matches_the_normal_equations() {
        let mut rng = Stream::new(&[23]);
        for j in random_jacobians(24, 300) {
            let dx = Vector3::new(
                rng.range(-5.0, 5.0),
                rng.range(-5.0, 5.0),
                rng.range(-5.0, 5.0),
            );
            let dq = dls_step(&j, &dx, 1.0);
            let jtj = j.transpose() * j + Matrix6::identity();
            let want = jtj.lu().solve(&(j.transpose() * dx)).unwrap();
            for i in 0..6 {
                assert!((dq[i] - want[i]).abs() < 1e-9 * (1.0 + want.norm()));
            }
        }
    }
}
