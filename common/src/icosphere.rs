//! The direction discretisation of SPEC section 3: an icosahedron subdivided twice, vertices
//! reprojected onto the unit sphere after each subdivision, 320 triangles.
//!
//! A direction belongs to the triangle whose three edge planes it lies on the inner side of
//! (`d . (a x b) >= 0`); on a shared edge or vertex, the lowest triangle index wins. Adjacent
//! triangles compute their shared edge normal from the same two vertices in opposite order, so
//! the two normals are exact negations in floating point and no direction falls in a gap. The
//! fast lookup narrows the candidates with a cube map and returns exactly what the brute-force
//! scan over all 320 triangles returns.

use std::collections::HashMap;
use std::sync::OnceLock;

/// Number of triangles.
pub const TRIANGLES: usize = 320;

/// Cells per cube-map face edge.
const GRID: usize = 8;

/// The subdivided icosahedron with its lookup structure.
#[derive(Debug)]
pub struct Icosphere {
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Edge-plane normals `a x b`, `b x c`, `c x a` per triangle.
    normals: Vec<[[f64; 3]; 3]>,
    /// Exact spherical areas, steradians.
    pub areas: Vec<f64>,
    /// Unit centroid directions.
    pub centres: Vec<[f64; 3]>,
    /// Candidate triangles per cube-map cell, ascending.
    cells: Vec<Vec<u16>>,
}

#[inline]
fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
fn dot(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = dot(&a, &a).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}

/// The shared icosphere (built once).
pub fn icosphere() -> &'static Icosphere {
    static ICO: OnceLock<Icosphere> = OnceLock::new();
    ICO.get_or_init(Icosphere::build)
}

impl Icosphere {
    fn build() -> Self {
        let t = (1.0 + 5f64.sqrt()) / 2.0;
        let mut vertices: Vec<[f64; 3]> = [
            [-1.0, t, 0.0],
            [1.0, t, 0.0],
            [-1.0, -t, 0.0],
            [1.0, -t, 0.0],
            [0.0, -1.0, t],
            [0.0, 1.0, t],
            [0.0, -1.0, -t],
            [0.0, 1.0, -t],
            [t, 0.0, -1.0],
            [t, 0.0, 1.0],
            [-t, 0.0, -1.0],
            [-t, 0.0, 1.0],
        ]
        .into_iter()
        .map(normalize)
        .collect();
        let mut tris: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        for _ in 0..2 {
            let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
            let mut midpoint = |a: u32, b: u32, v: &mut Vec<[f64; 3]>| -> u32 {
                let key = (a.min(b), a.max(b));
                *mid.entry(key).or_insert_with(|| {
                    let (pa, pb) = (v[a as usize], v[b as usize]);
                    v.push(normalize([pa[0] + pb[0], pa[1] + pb[1], pa[2] + pb[2]]));
                    (v.len() - 1) as u32
                })
            };
            let mut next = Vec::with_capacity(tris.len() * 4);
            for &[a, b, c] in &tris {
                let ab = midpoint(a, b, &mut vertices);
                let bc = midpoint(b, c, &mut vertices);
                let ca = midpoint(c, a, &mut vertices);
                next.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            tris = next;
        }
        let mut normals = Vec::with_capacity(tris.len());
        let mut areas = Vec::with_capacity(tris.len());
        let mut centres = Vec::with_capacity(tris.len());
        for tri in &tris {
            let [a, b, c] = tri.map(|i| vertices[i as usize]);
            // Outward, counter-clockwise orientation.
            debug_assert!(dot(&cross(&a, &b), &c) > 0.0);
            normals.push([cross(&a, &b), cross(&b, &c), cross(&c, &a)]);
            // Van Oosterom & Strackee: tan(E/2) = |a.(b x c)| / (1 + a.b + b.c + c.a).
            let num = dot(&a, &cross(&b, &c)).abs();
            let den = 1.0 + dot(&a, &b) + dot(&b, &c) + dot(&c, &a);
            areas.push(2.0 * libm::atan2(num, den));
            centres.push(normalize([
                a[0] + b[0] + c[0],
                a[1] + b[1] + c[1],
                a[2] + b[2] + c[2],
            ]));
        }
        let mut ico = Self {
            vertices,
            triangles: tris,
            normals,
            areas,
            centres,
            cells: Vec::new(),
        };
        ico.cells = ico.build_cells();
        ico
    }

    /// Candidate lists: a triangle is listed in a cell when their bounding caps (smallest caps
    /// about the centroid / cell centre containing all corners) overlap, with a margin. A
    /// spherical triangle and a cube-map cell are both spherically convex, so each lies inside
    /// its cap and no containing triangle can be missing from the list.
    fn build_cells(&self) -> Vec<Vec<u16>> {
        let tri_caps: Vec<([f64; 3], f64)> = (0..TRIANGLES)
            .map(|t| {
                let c = self.centres[t];
                let r = self.triangles[t]
                    .iter()
                    .map(|&v| libm::acos(dot(&c, &self.vertices[v as usize]).min(1.0)))
                    .fold(0.0, f64::max);
                (c, r)
            })
            .collect();
        let mut cells = Vec::with_capacity(6 * GRID * GRID);
        for face in 0..6 {
            for i in 0..GRID {
                for j in 0..GRID {
                    let corner = |u: f64, v: f64| normalize(face_point(face, u, v));
                    let g = GRID as f64;
                    let (u0, u1) = (-1.0 + 2.0 * i as f64 / g, -1.0 + 2.0 * (i + 1) as f64 / g);
                    let (v0, v1) = (-1.0 + 2.0 * j as f64 / g, -1.0 + 2.0 * (j + 1) as f64 / g);
                    let centre = corner(0.5 * (u0 + u1), 0.5 * (v0 + v1));
                    let r = [(u0, v0), (u0, v1), (u1, v0), (u1, v1)]
                        .iter()
                        .map(|&(u, v)| libm::acos(dot(&centre, &corner(u, v)).min(1.0)))
                        .fold(0.0, f64::max);
                    let list: Vec<u16> = (0..TRIANGLES)
                        .filter(|&t| {
                            let (c, rt) = tri_caps[t];
                            libm::acos(dot(&c, &centre).clamp(-1.0, 1.0)) <= r + rt + 1e-6
                        })
                        .map(|t| t as u16)
                        .collect();
                    cells.push(list);
                }
            }
        }
        cells
    }

    #[inline]
    fn contains(&self, t: usize, d: &[f64; 3]) -> bool {
        let n = &self.normals[t];
        dot(d, &n[0]) >= 0.0 && dot(d, &n[1]) >= 0.0 && dot(d, &n[2]) >= 0.0
    }

    /// The triangle of direction `d` (need not be unit length, must be non-zero), by
    /// scanning all triangles. The reference the fast lookup is tested against.
    pub fn lookup_brute_force(&self, d: &[f64; 3]) -> usize {
        if let Some(t) = (0..TRIANGLES).find(|&t| self.contains(t, d)) {
            return t;
        }
        // Unreachable in exact arithmetic; within rounding of a vertex, take the triangle with
        // the largest smallest edge margin (lowest index on ties).
        let margin = |t: usize| {
            self.normals[t]
                .iter()
                .map(|n| dot(d, n) / dot(n, n).sqrt())
                .fold(f64::INFINITY, f64::min)
        };
        let mut best = 0;
        for t in 1..TRIANGLES {
            if margin(t) > margin(best) {
                best = t;
            }
        }
        best
    }

    /// The triangle of direction `d` (non-zero): identical to [`Self::lookup_brute_force`].
    #[inline]
    pub fn lookup(&self, d: &[f64; 3]) -> usize {
        let cell = cell_of(d);
        for &t in &self.cells[cell] {
            if self.contains(t as usize, d) {
                return t as usize;
            }
        }
        self.lookup_brute_force(d)
    }

    /// Largest candidate list (for tests and benchmarks).
    pub fn max_candidates(&self) -> usize {
        self.cells.iter().map(Vec::len).max().unwrap_or(0)
    }
}

/// Point on cube face `face` (0..6: +x, -x, +y, -y, +z, -z) at face coordinates `(u, v)`.
fn face_point(face: usize, u: f64, v: f64) -> [f64; 3] {
    match face {
        0 => [1.0, u, v],
        1 => [-1.0, u, v],
        2 => [u, 1.0, v],
        3 => [u, -1.0, v],
        4 => [u, v, 1.0],
        _ => [u, v, -1.0],
    }
}

#[inline]
fn cell_of(d: &[f64; 3]) -> usize {
    let (ax, ay, az) = (d[0].abs(), d[1].abs(), d[2].abs());
    let (face, m, u, v) = if ax >= ay && ax >= az {
        (if d[0] >= 0.0 { 0 } else { 1 }, ax, d[1], d[2])
    } else if ay >= az {
        (if d[1] >= 0.0 { 2 } else { 3 }, ay, d[0], d[2])
    } else {
        (if d[2] >= 0.0 { 4 } else { 5 }, az, d[0], d[1])
    };
    let g = GRID as f64;
    let i = (((u / m + 1.0) * 0.5 * g) as usize).min(GRID - 1);
    let j = (((v / m + 1.0) * 0.5 * g) as usize).min(GRID - 1);
    (face * GRID + i) * GRID + j
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;
    use std::f64::consts::PI;

    #[test]
    fn counts_and_areas() {
        let ico = icosphere();
        assert_eq!(ico.triangles.len(), 320);
        assert_eq!(ico.vertices.len(), 162);
        let total: f64 = ico.areas.iter().sum();
        assert!((total - 4.0 * PI).abs() < 1e-12, "{total}");
        let (lo, hi) = ico
            .areas
            .iter()
            .fold((f64::MAX, 0.0f64), |(l, h), &a| (l.min(a), h.max(a)));
        assert!(hi / lo < 1.5, "areas from {lo} to {hi}");
        assert!(ico.max_candidates() < 40, "{}", ico.max_candidates());
    }

    #[test]
    fn area_by_monte_carlo() {
        // Independent oracle for the areas: uniform directions counted per triangle.
        let ico = icosphere();
        let mut rng = Stream::new(&[31]);
        let n = 2_000_000;
        let mut counts = vec![0u32; TRIANGLES];
        let mut d = [0.0; 3];
        for _ in 0..n {
            rng.unit_vector(&mut d);
            counts[ico.lookup(&d)] += 1;
        }
        for t in 0..TRIANGLES {
            let est = 4.0 * PI * counts[t] as f64 / n as f64;
            assert!(
                (est - ico.areas[t]).abs() < 0.1 * ico.areas[t],
                "triangle {t}"
            );
        }
    }

    #[test]
    fn fast_lookup_equals_brute_force_on_random_directions() {
        let ico = icosphere();
        let mut rng = Stream::new(&[32]);
        let mut d = [0.0; 3];
        for _ in 0..300_000 {
            rng.unit_vector(&mut d);
            assert_eq!(
                ico.lookup(&d),
                ico.lookup_brute_force(&d),
                "seed 32, d={d:?}"
            );
        }
    }

    #[test]
    fn fast_lookup_equals_brute_force_on_vertices_and_edges() {
        let ico = icosphere();
        let mut rng = Stream::new(&[33]);
        let mut dirs: Vec<[f64; 3]> = ico.vertices.clone();
        for tri in &ico.triangles {
            for e in 0..3 {
                let a = ico.vertices[tri[e] as usize];
                let b = ico.vertices[tri[(e + 1) % 3] as usize];
                for _ in 0..20 {
                    let t = rng.uniform();
                    // On the great circle through a and b: exactly on the edge up to rounding.
                    dirs.push(normalize([
                        a[0] * (1.0 - t) + b[0] * t,
                        a[1] * (1.0 - t) + b[1] * t,
                        a[2] * (1.0 - t) + b[2] * t,
                    ]));
                }
                dirs.push([a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
            }
        }
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let mut d = [0.0; 3];
                d[axis] = sign;
                dirs.push(d);
            }
        }
        for d in &dirs {
            let fast = ico.lookup(d);
            assert_eq!(fast, ico.lookup_brute_force(d), "d={d:?}");
            assert!(ico.contains(fast, d), "no triangle contains {d:?}");
        }
        // A vertex is shared by 5 or 6 triangles; it must land in one of them.
        for (vi, v) in ico.vertices.iter().enumerate() {
            let t = ico.lookup(v);
            assert!(
                ico.triangles[t].contains(&(vi as u32)),
                "vertex {vi} -> {t}"
            );
        }
    }

    #[test]
    fn centres_map_to_their_own_triangle() {
        let ico = icosphere();
        for t in 0..TRIANGLES {
            assert_eq!(ico.lookup(&ico.centres[t]), t);
        }
    }
}
