use dexopt_common::rng::Stream;
use dexopt_worker::forest::{Forest, Neighbours};
use std::time::Instant;
fn main() {
    let mut rng = Stream::new(&[1]);
    let mut f: Forest<8> = Forest::new(128);
    let mut id = 0u32;
    while id < 50_000 {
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
    for nq in [1usize, 10, 50, 500] {
        let qs: Vec<[f64; 8]> = (0..nq)
            .map(|_| {
                let mut p = [0.0; 8];
                for c in p.iter_mut() {
                    *c = rng.range(0.0, 20.0);
                }
                p
            })
            .collect();
        let mut out = vec![Neighbours::default(); qs.len()];
        let t = Instant::now();
        let reps = 2000 / nq.max(1) + 1;
        for _ in 0..reps {
            f.nearest_n_batch(&qs, 32, &mut out);
        }
        let el = t.elapsed().as_secs_f64();
        println!(
            "trees {} batch of {nq}: {:.1} us per call, {:.2} us per query",
            f.tree_count(),
            el * 1e6 / reps as f64,
            el * 1e6 / (reps * nq) as f64
        );
    }
    // Build cost
    let pts: Vec<(u32, [f64; 8])> = (0..50_000u32)
        .map(|i| {
            let mut p = [0.0; 8];
            for c in p.iter_mut() {
                *c = rng.range(0.0, 20.0);
            }
            (i, p)
        })
        .collect();
    let t = Instant::now();
    let mut g: Forest<8> = Forest::new(128);
    g.insert(&pts);
    println!("build 50k: {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
}
