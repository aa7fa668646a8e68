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

/// Squared distance, in index units, from the cell of each voxel (the unit cube around its
/// centre) to the nearest cell of a site voxel, everything outside the grid counting as a
/// site. Between the cells of voxels `v` and `w` that is `sum_a max(|v_a - w_a| - 1, 0)^2`,
/// an integer, so the result is exact (below `u32::MAX`, where it saturates).
///
/// Separable like [`squared_edt`]: `max(|d| - 1, 0)^2 = min over delta in {-1, 0, 1} of
/// (d - delta)^2` for integer `d`, so each axis pass is the plain lower envelope followed by
/// a three-wide minimum filter; the first pass, on 0/infinity input, is a linear scan.
pub fn squared_cell_distance(dims: [usize; 3], is_site: &[bool]) -> Vec<u32> {
    let n = dims[0] * dims[1] * dims[2];
    assert_eq!(is_site.len(), n);
    // Integers below `nx^2 + ny^2 + nz^2`: u32 halves the transient memory of f64 on large
    // crops; the row transform runs in f64, where these integers and its envelope are exact.
    // Beyond u32 (an axis of over 37,000 voxels) values saturate, which only lowers them: the
    // result stays a lower bound, all its users need.
    let mut d = vec![0u32; n];
    let nx = dims[0];
    if nx == 0 {
        return d;
    }
    for (row_site, row) in is_site.chunks_exact(nx).zip(d.chunks_exact_mut(nx)) {
        // Distance (in voxels) to the nearest site on the left, then the right; the outside
        // sits at -1 and nx.
        let mut last = -1i64;
        for (x, (out, &site)) in row.iter_mut().zip(row_site).enumerate() {
            if site {
                last = x as i64;
            }
            *out = (x as i64 - last) as u32;
        }
        let mut next = nx as i64;
        for (x, (out, &site)) in row.iter_mut().zip(row_site).enumerate().rev() {
            if site {
                next = x as i64;
            }
            let gap = (*out).min((next - x as i64) as u32).saturating_sub(1);
            *out = gap.saturating_mul(gap);
        }
    }
    let maxn = *dims.iter().max().unwrap_or(&0);
    let mut buf = Row::new(maxn);
    let strides = [1, dims[0], dims[0] * dims[1]];
    for axis in 1..3 {
        let len = dims[axis];
        let stride = strides[axis];
        let (o1, o2) = if axis == 1 { (0, 2) } else { (0, 1) };
        for b in 0..dims[o2] {
            for a in 0..dims[o1] {
                let start = a * strides[o1] + b * strides[o2];
                for t in 0..len {
                    buf.f[t] = f64::from(d[start + t * stride]);
                }
                buf.transform(len, 1.0, true);
                // The outside, one step beyond either end, is a site.
                for t in 0..len {
                    d[start + t * stride] = if t == 0 || t + 1 == len {
                        0
                    } else {
                        buf.out[t - 1].min(buf.out[t]).min(buf.out[t + 1]) as u32
                    };
                }
            }
        }
    }
    d
}

struct Row {
    f: Vec<f64>,
    out: Vec<f64>,
    /// The lower envelope: positions, values, `value + position^2`, left boundaries.
    v: Vec<f64>,
    fv: Vec<f64>,
    h: Vec<f64>,
    z: Vec<f64>,
}

impl Row {
    fn new(n: usize) -> Self {
        Self {
            f: vec![0.0; n],
            out: vec![0.0; n],
            v: vec![0.0; n + 2],
            fv: vec![0.0; n + 2],
            h: vec![0.0; n + 2],
            z: vec![0.0; n + 3],
        }
    }

    /// Adds the parabola at `xq` with value `fq` to an envelope of `k` parabolas.
    #[inline(always)]
    fn push(&mut self, k: &mut usize, xq: f64, fq: f64) {
        let hq = fq + xq * xq;
        while *k > 0 {
            let top = *k - 1;
            let s = (hq - self.h[top]) / (2.0 * (xq - self.v[top]));
            if s <= self.z[top] {
                *k = top;
            } else {
                self.v[*k] = xq;
                self.fv[*k] = fq;
                self.h[*k] = hq;
                self.z[*k] = s;
                *k += 1;
                return;
            }
        }
        self.v[0] = xq;
        self.fv[0] = fq;
        self.h[0] = hq;
        self.z[0] = f64::NEG_INFINITY;
        *k = 1;
    }

    /// 1D lower envelope of parabolas `(x - x_q)^2 + f(q)` at positions `x_q = w q`.
    fn transform(&mut self, n: usize, w: f64, boundary: bool) {
        let mut k = 0usize;
        if boundary {
            self.push(&mut k, -w, 0.0);
        }
        for q in 0..n {
            let fq = self.f[q];
            if fq.is_finite() {
                self.push(&mut k, w * q as f64, fq);
            }
        }
        if boundary {
            self.push(&mut k, w * n as f64, 0.0);
        }
        if k == 0 {
            self.out[..n].fill(f64::INFINITY);
            return;
        }
        self.z[k] = f64::INFINITY;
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

    #[test]
    fn cell_distance_matches_brute_force() {
        let mut rng = Stream::new(&[42]);
        for case in 0..200 {
            let dims = [
                1 + rng.below(9) as usize,
                1 + rng.below(9) as usize,
                1 + rng.below(9) as usize,
            ];
            let density = [0.0, 0.02, 0.1, 0.5][case % 4];
            let site: Vec<bool> = (0..dims[0] * dims[1] * dims[2])
                .map(|_| rng.uniform() < density)
                .collect();
            let fast = squared_cell_distance(dims, &site);
            let [nx, ny, nz] = dims.map(|d| d as i64);
            let is_site = |a: i64, b: i64, c: i64| {
                a < 0 || b < 0 || c < 0 || a >= nx || b >= ny || c >= nz || {
                    site[(a + nx * (b + ny * c)) as usize]
                }
            };
            let gap = |d: i64| (d.abs() - 1).max(0).pow(2) as u32;
            for z in 0..nz {
                for y in 0..ny {
                    for x in 0..nx {
                        let mut best = u32::MAX;
                        for c in -1..=nz {
                            for b in -1..=ny {
                                for a in -1..=nx {
                                    if is_site(a, b, c) {
                                        best = best.min(gap(a - x) + gap(b - y) + gap(c - z));
                                    }
                                }
                            }
                        }
                        let v = (x + nx * (y + ny * z)) as usize;
                        assert_eq!(fast[v], best, "seed 42 case {case} voxel {v} dims {dims:?}");
                    }
                }
            }
        }
    }
}
