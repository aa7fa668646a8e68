//! Exact Euclidean distance transform (Felzenszwalb & Huttenlocher 2012), separable over the
//! three axes, with anisotropic voxel spacing.
//!
//! The result at each voxel is the squared distance (mm^2) from its centre to the nearest
//! site voxel centre. Optionally everything outside the grid counts as a site, which is how
//! "outside the volume counts as tissue" enters the clearance field: a one-voxel shell of
//! virtual sites around the grid, added as a site just before and after every row.

/// Squared distance transform. `is_site[i]` marks sites; `outside_is_site` adds the virtual
/// shell. Voxels with no site anywhere get `f64::INFINITY`.
pub fn squared_edt(
    dims: [usize; 3],
    spacing: [f64; 3],
    is_site: &[bool],
    outside_is_site: bool,
) -> Vec<f64> {
    let n = dims[0] * dims[1] * dims[2];
    assert_eq!(is_site.len(), n);
    let mut d: Vec<f64> = is_site
        .iter()
        .map(|&s| if s { 0.0 } else { f64::INFINITY })
        .collect();
    let maxn = *dims.iter().max().unwrap_or(&0);
    let mut buf = Row::new(maxn);
    let strides = [1, dims[0], dims[0] * dims[1]];
    for axis in 0..3 {
        let len = dims[axis];
        let stride = strides[axis];
        let (o1, o2) = match axis {
            0 => (1, 2),
            1 => (0, 2),
            _ => (0, 1),
        };
        for b in 0..dims[o2] {
            for a in 0..dims[o1] {
                let start = a * strides[o1] + b * strides[o2];
                for t in 0..len {
                    buf.f[t] = d[start + t * stride];
                }
                buf.transform(len, spacing[axis], outside_is_site);
                for t in 0..len {
                    d[start + t * stride] = buf.out[t];
                }
            }
        }
    }
    d
}

struct Row {
    f: Vec<f64>,
    out: Vec<f64>,
    v: Vec<f64>,
    fv: Vec<f64>,
    z: Vec<f64>,
}

impl Row {
    fn new(n: usize) -> Self {
        Self {
            f: vec![0.0; n],
            out: vec![0.0; n],
            v: vec![0.0; n + 2],
            fv: vec![0.0; n + 2],
            z: vec![0.0; n + 3],
        }
    }

    /// 1D lower envelope of parabolas `(x - x_q)^2 + f(q)` at positions `x_q = w q`.
    fn transform(&mut self, n: usize, w: f64, boundary: bool) {
        let mut k: isize = -1;
        let mut push = |this: &mut Self, xq: f64, fq: f64| {
            while k >= 0 {
                let ku = k as usize;
                let s = ((fq + xq * xq) - (this.fv[ku] + this.v[ku] * this.v[ku]))
                    / (2.0 * (xq - this.v[ku]));
                if s <= this.z[ku] {
                    k -= 1;
                } else {
                    k += 1;
                    let ku = k as usize;
                    this.v[ku] = xq;
                    this.fv[ku] = fq;
                    this.z[ku] = s;
                    return;
                }
            }
            k = 0;
            this.v[0] = xq;
            this.fv[0] = fq;
            this.z[0] = f64::NEG_INFINITY;
        };
        if boundary {
            push(self, -w, 0.0);
        }
        for q in 0..n {
            let fq = self.f[q];
            if fq.is_finite() {
                push(self, w * q as f64, fq);
            }
        }
        if boundary {
            push(self, w * n as f64, 0.0);
        }
        if k < 0 {
            for p in 0..n {
                self.out[p] = f64::INFINITY;
            }
            return;
        }
        let top = k as usize;
        self.z[top + 1] = f64::INFINITY;
        let mut j = 0usize;
        for p in 0..n {
            let x = w * p as f64;
            while self.z[j + 1] < x {
                j += 1;
            }
            let dx = x - self.v[j];
            self.out[p] = dx * dx + self.fv[j];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;

    fn brute(dims: [usize; 3], sp: [f64; 3], site: &[bool], outside: bool) -> Vec<f64> {
        let idx = |i: i64, j: i64, k: i64| -> Option<bool> {
            if i < 0
                || j < 0
                || k < 0
                || i >= dims[0] as i64
                || j >= dims[1] as i64
                || k >= dims[2] as i64
            {
                None
            } else {
                Some(site[i as usize + dims[0] * (j as usize + dims[1] * k as usize)])
            }
        };
        let mut out = vec![f64::INFINITY; site.len()];
        for k in 0..dims[2] as i64 {
            for j in 0..dims[1] as i64 {
                for i in 0..dims[0] as i64 {
                    let mut best = f64::INFINITY;
                    for c in -1..=dims[2] as i64 {
                        for b in -1..=dims[1] as i64 {
                            for a in -1..=dims[0] as i64 {
                                let s = match idx(a, b, c) {
                                    Some(s) => s,
                                    None => outside,
                                };
                                if s {
                                    let dx = (a - i) as f64 * sp[0];
                                    let dy = (b - j) as f64 * sp[1];
                                    let dz = (c - k) as f64 * sp[2];
                                    best = best.min(dx * dx + dy * dy + dz * dz);
                                }
                            }
                        }
                    }
                    out[i as usize + dims[0] * (j as usize + dims[1] * k as usize)] = best;
                }
            }
        }
        out
    }

    #[test]
    fn matches_brute_force_on_random_volumes() {
        let mut rng = Stream::new(&[41]);
        for case in 0..150 {
            let dims = [
                1 + rng.below(9) as usize,
                1 + rng.below(9) as usize,
                1 + rng.below(9) as usize,
            ];
            let iso = case % 2 == 0;
            let sp = if iso {
                [1.0; 3]
            } else {
                [
                    rng.range(0.3, 2.0),
                    rng.range(0.3, 2.0),
                    rng.range(0.3, 2.0),
                ]
            };
            let density = [0.0, 0.02, 0.1, 0.5][case % 4];
            let site: Vec<bool> = (0..dims[0] * dims[1] * dims[2])
                .map(|_| rng.uniform() < density)
                .collect();
            for outside in [true, false] {
                let fast = squared_edt(dims, sp, &site, outside);
                let slow = brute(dims, sp, &site, outside);
                for (i, (a, b)) in fast.iter().zip(&slow).enumerate() {
                    if iso {
                        assert_eq!(a, b, "seed 41 case {case} voxel {i} dims {dims:?}");
                    } else {
                        assert!(
                            a == b || (a - b).abs() <= 1e-9 * b,
                            "seed 41 case {case} voxel {i}: {a} vs {b}"
                        );
                    }
                }
            }
        }
    }
}
