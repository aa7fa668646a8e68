use dexopt_common::rng::Stream;
use dexopt_worker::forest::{Forest, Neighbours};
use std::time::Instant;
fn main() {
    let mut rng = Stream::new(&[1]);
    for &(n, buf) in &[(25_000usize, 128usize), (200_000, 128)] {
        let mut f: Forest<8> = Forest::new(buf);
        let mut id = 0u32;
        while (id as usize) < n {
            let pts: Vec<(u32, [f64; 8])> = (0..2000)
                .map(|_| {
                    id += 1;
                    let mut p = [0.0; 8];
                    for c in p.iter_mut() {
                        *c = rng.range(0.0, 20.0);
                    }
                    (id, p)
                })
                .collect();
            f.insert(&pts);
        }
        let qs: Vec<[f64; 8]> = (0..4000)
            .map(|_| {
                let mut p = [0.0; 8];
                for c in p.iter_mut() {
                    *c = rng.range(0.0, 20.0);
                }
                p
            })
            .collect();
        let mut out = vec![Neighbours::default(); qs.len()];
        for k in [1usize, 8, 32] {
            let t = Instant::now();
            f.nearest_n_batch(&qs, k, &mut out);
            println!(
                "n={n} trees={} k={k}: {:.2} us/query",
                f.tree_count(),
                t.elapsed().as_secs_f64() * 1e6 / qs.len() as f64
            );
        }
        let t = Instant::now();
        for q in &qs[..1000] {
            std::hint::black_box(f.nearest_one(q));
        }
        println!(
            "  nearest_one {:.2} us",
            t.elapsed().as_secs_f64() * 1e6 / 1000.0
        );
        let mut f3: Forest<3> = Forest::new(buf);
        let pts: Vec<(u32, [f64; 3])> = (0..n as u32)
            .map(|i| {
                (
                    i,
                    [
                        rng.range(-50.0, 50.0),
                        rng.range(-50.0, 50.0),
                        rng.range(0.0, 100.0),
                    ],
                )
            })
            .collect();
        for c in pts.chunks(2000) {
            f3.insert(c);
        }
        let t = Instant::now();
        for _ in 0..10000 {
            std::hint::black_box(f3.nearest_one(&[
                rng.range(-50.0, 50.0),
                rng.range(-50.0, 50.0),
                rng.range(0.0, 100.0),
            ]));
        }
        println!(
            "  3D nearest_one {:.2} us ({} trees)",
            t.elapsed().as_secs_f64() * 1e6 / 10000.0,
            f3.tree_count()
        );
    }
}
#[allow(dead_code)]
fn unused() {}
