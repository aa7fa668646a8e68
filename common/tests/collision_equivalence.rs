//! The accelerated collision check must return exactly the plain point-by-point verdict.
//! Over a million random configurations across the five synthetic anatomies, both arms,
//! random designs, several tip-contact settings, plus an anisotropic-voxel anatomy.

use dexopt_common::anatomy::{self, PreprocessSettings, classify, preprocess, synthetic};
use dexopt_common::collision::{ClearanceGrid, CollisionRule};
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::rng::Stream;
use dexopt_common::robot::{Arm, Design, RobotModel};

fn check(grid: &ClearanceGrid, n: usize, seed: u64) -> (usize, usize) {
    let model = RobotModel::default();
    let mut rng = Stream::new(&[seed]);
    let mut free = 0;
    let mut kin = ArmKinematics::new(&model, Arm::Left, Design::new([30.0; 3]).unwrap());
    for i in 0..n {
        if i % 500 == 0 {
            let d = Design::new([
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
            ])
            .unwrap();
            kin = ArmKinematics::new(
                &model,
                if rng.uniform() < 0.5 {
                    Arm::Left
                } else {
                    Arm::Right
                },
                d,
            );
        }
        let mut q = kin.limits.sample(&mut rng);
        // Exercise the clamped limits that joint steps produce all the time.
        match rng.below(8) {
            0 => q[0] = 0.0,
            1 => q[0] = 28.0,
            2 => q[3] = 0.0,
            3 => q[3] = kin.limits.hi[3],
            4 => q[2] = kin.limits.hi[2],
            _ => {}
        }
        let shape = kin.shape(&q);
        let rule = CollisionRule {
            tip_contact: match i % 4 {
                0 => Some(0.0),
                1 => Some(5.0),
                _ => None,
            },
        };
        let plain = grid.collides_plain(&shape, &rule);
        let fast = grid.collides(&shape, &rule);
        assert_eq!(
            plain, fast,
            "seed {seed} sample {i}: q={q:?} design={:?}",
            kin.design
        );
        free += usize::from(!plain);
    }
    (free, n)
}

#[test]
fn accelerated_equals_plain_on_a_million_configurations() {
    let mut total = 0;
    for n in 0..5u64 {
        let a = anatomy::load(&synthetic::name(n)).unwrap();
        let grid = ClearanceGrid::new(&a);
        let (free, count) = check(&grid, 210_000, 1000 + n);
        total += count;
        // Both outcomes must be well represented for the comparison to mean anything.
        assert!(
            free > count / 10 && free < count * 9 / 10,
            "{}: {free}/{count}",
            a.name
        );
    }
    assert!(total >= 1_000_000);
}

#[test]
fn accelerated_equals_plain_with_anisotropic_voxels() {
    // The synthetic label map reinterpreted with CT-like anisotropic spacing.
    let (mut vol, spec, entry) = synthetic::SyntheticParams::for_index(2).generate();
    vol.grid.spacing = [0.8, 0.7, 1.25];
    for a in 0..3 {
        vol.grid.affine[(a, a)] = vol.grid.spacing[a];
    }
    let classes = classify(&vol, &spec, entry).unwrap();
    let a = preprocess(
        "aniso",
        &classes,
        entry,
        None,
        &PreprocessSettings::default(),
    )
    .unwrap();
    let grid = ClearanceGrid::new(&a);
    assert_eq!(grid.step, 0.35);
    let (free, count) = check(&grid, 100_000, 77);
    assert!(free > count / 20, "{free}/{count}");
}
