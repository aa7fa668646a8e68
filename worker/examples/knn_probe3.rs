use dexopt_common::rng::Stream;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZeroUsize;
use std::time::Instant;
fn main() {
    let mut rng = Stream::new(&[1]);
    let n = 80_000;
    // Clustered data: random walks in 8D like roadmap nodes.
    let mut pts64 = Vec::with_capacity(n);
    let mut cur = [10.0f64; 8];
    for i in 0..n {
        if i % 16 == 0 {
            for c in cur.iter_mut() {
                *c = rng.range(0.0, 20.0);
            }
        }
        for c in cur.iter_mut() {
            *c += rng.range(-0.5, 0.5);
        }
        pts64.push((i as u32, cur));
    }
    let pts32: Vec<(u32, [f32; 8])> = pts64
        .iter()
        .map(|(i, p)| (*i, p.map(|x| x as f32)))
        .collect();
    let t64: ImmutableKdTree<f64, 8> = ImmutableKdTree::new_from_entries(&pts64).unwrap();
    let t32: ImmutableKdTree<f32, 8> = ImmutableKdTree::new_from_entries(&pts32).unwrap();
    let qs: Vec<[f64; 8]> = (0..2000)
        .map(|i| pts64[(i * 37) % n].1.map(|x| x + 0.3))
        .collect();
    let qs32: Vec<[f32; 8]> = qs.iter().map(|q| q.map(|x| x as f32)).collect();
    for k in [1usize, 8, 32] {
        let kk = NonZeroUsize::new(k).unwrap();
        let t = Instant::now();
        for q in &qs {
            std::hint::black_box(
                t64.query(q)
                    .nearest_n::<SquaredEuclidean<f64>>(kk)
                    .execute(),
            );
        }
        let a = t.elapsed().as_secs_f64() * 1e6 / qs.len() as f64;
        let t = Instant::now();
        for q in &qs32 {
            std::hint::black_box(
                t32.query(q)
                    .nearest_n::<SquaredEuclidean<f32>>(kk)
                    .execute(),
            );
        }
        let b = t.elapsed().as_secs_f64() * 1e6 / qs.len() as f64;
        let t = Instant::now();
        for q in &qs {
            let mut best = [(f64::MAX, 0u32); 32];
            for (id, p) in &pts64 {
                let mut d = 0.0;
                for j in 0..8 {
                    let x = p[j] - q[j];
                    d += x * x;
                }
                if d < best[k - 1].0 {
                    let mut i = k - 1;
                    while i > 0 && best[i - 1].0 > d {
                        best[i] = best[i - 1];
                        i -= 1;
                    }
                    best[i] = (d, *id);
                }
            }
            std::hint::black_box(best);
        }
        let c = t.elapsed().as_secs_f64() * 1e6 / qs.len() as f64;
        println!("k={k}: f64 {a:.1} us, f32 {b:.1} us, linear {c:.1} us");
    }
}
