//! Benchmark tables (`dexopt bench ...`). Targets live here, never in timed unit tests.

use std::hint::black_box;
use std::io::Write;
use std::time::Instant;

use dexopt_common::anatomy::{self, synthetic};
use dexopt_common::collision::{ClearanceGrid, CollisionRule};
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::rng::Stream;
use dexopt_common::robot::{Arm, Config, Design, RobotModel};

/// Random (design, arm, configuration) triples, one design per 256 configurations.
fn workload(n: usize, seed: u64) -> Vec<(ArmKinematics, Config)> {
    let model = RobotModel::default();
    let mut rng = Stream::new(&[seed]);
    let mut out = Vec::with_capacity(n);
    let mut kin = ArmKinematics::new(&model, Arm::Left, Design::new([30.0; 3]).unwrap());
    for i in 0..n {
        if i % 256 == 0 {
            let d = Design::new([
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
            ])
            .unwrap();
            let arm = if (i / 256) % 2 == 0 {
                Arm::Left
            } else {
                Arm::Right
            };
            kin = ArmKinematics::new(&model, arm, d);
        }
        out.push((kin, kin.limits.sample(&mut rng)));
    }
    out
}

fn ns_per(start: Instant, n: usize) -> f64 {
    start.elapsed().as_secs_f64() * 1e9 / n as f64
}

/// `dexopt bench model`: ns per call of tip FK, centerline sampling and collision checks.
pub fn model_table(samples: usize, out: &mut dyn Write) -> std::io::Result<()> {
    let samples = samples.max(1000);
    let work = workload(samples, 0xbe4c);
    let start = Instant::now();
    for (k, q) in &work {
        black_box(k.shape(black_box(q)).tip);
    }
    let fk = ns_per(start, work.len());
    let start = Instant::now();
    for (k, q) in &work {
        black_box(k.jacobian(black_box(q)));
    }
    let jac = ns_per(start, work.len());
    writeln!(
        out,
        "forward kinematics (tip)      {fk:8.1} ns/call   (target < 100 ns)"
    )?;
    writeln!(out, "analytic Jacobian             {jac:8.1} ns/call")?;
    writeln!(out)?;
    writeln!(
        out,
        "{:<12} {:>10} {:>12} {:>13} {:>13} {:>13} {:>9}",
        "anatomy", "points", "centerline", "collide", "collide", "speedup", "free"
    )?;
    writeln!(
        out,
        "{:<12} {:>10} {:>12} {:>13} {:>13} {:>13} {:>9}",
        "", "per call", "ns/call", "plain ns", "accel ns", "", "fraction"
    )?;
    let rule = CollisionRule::default();
    let mut buf = Vec::with_capacity(1024);
    for n in 0..5 {
        let a = anatomy::load(&synthetic::name(n)).map_err(std::io::Error::other)?;
        let grid = ClearanceGrid::new(&a);
        let shapes: Vec<_> = work.iter().map(|(k, q)| k.shape(q)).collect();
        let start = Instant::now();
        let mut points = 0usize;
        for s in &shapes {
            s.centerline(grid.step, &mut buf);
            points += buf.len();
        }
        let cl = ns_per(start, shapes.len());
        let start = Instant::now();
        let mut free_plain = 0usize;
        for s in &shapes {
            free_plain += usize::from(!grid.collides_plain(black_box(s), &rule));
        }
        let plain = ns_per(start, shapes.len());
        let start = Instant::now();
        let mut free = 0usize;
        for s in &shapes {
            free += usize::from(!grid.collides(black_box(s), &rule));
        }
        let accel = ns_per(start, shapes.len());
        assert_eq!(
            free, free_plain,
            "accelerated and plain collision checks disagree"
        );
        writeln!(
            out,
            "{:<12} {:>10.1} {:>12.1} {:>13.1} {:>13.1} {:>12.1}x {:>9.3}",
            a.name,
            points as f64 / shapes.len() as f64,
            cl,
            plain,
            accel,
            plain / accel,
            free as f64 / shapes.len() as f64
        )?;
    }
    writeln!(
        out,
        "\ncollision check target: < 1000 ns per random configuration (accelerated)"
    )?;
    Ok(())
}
