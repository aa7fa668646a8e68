//! Anatomy import, preprocessing and shipping: synthetic anatomies round-trip through NIfTI
//! and NRRD with the same hash, the region-of-interest crop never changes a verdict, blobs
//! verify their hash, manifests are validated.

use std::path::PathBuf;

use dexopt_common::ModelError;
use dexopt_common::anatomy::manifest::Manifest;
use dexopt_common::anatomy::{
    self, Anatomy, LabelRule, LabelSpec, PreprocessSettings, classify, preprocess, synthetic,
};
use dexopt_common::collision::{ClearanceGrid, CollisionRule};
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::rng::Stream;
use dexopt_common::robot::{Arm, Design, RobotModel};
use dexopt_common::volume::{ClassVolume, LUMEN};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dexopt-anat-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn the_five_synthetic_anatomies_are_varied_and_sane() {
    let mut hashes = Vec::new();
    for n in 0..5 {
        let a = anatomy::load(&synthetic::name(n)).unwrap();
        let g = a.goals.len();
        assert!((300..5000).contains(&g), "{}: {g} goal voxels", a.name);
        // Goal voxels are lumen; the scope sits in the lumen within 50 mm of the polyp.
        for v in &a.goals {
            let i = a.to_crop(*v).unwrap();
            assert_eq!(a.crop.classes[i], LUMEN);
        }
        let grid = ClearanceGrid::new(&a);
        assert!(
            grid.clearance(&nalgebra::Vector3::zeros()) > 5.0,
            "{}",
            a.name
        );
        assert!(a.scope_auto);
        hashes.push(a.hash.clone());
        // The straight start configuration of a short design is free for both arms.
        let model = RobotModel::default();
        for arm in Arm::BOTH {
            let k = ArmKinematics::new(&model, arm, Design::new([10.0, 20.0, 20.0]).unwrap());
            assert!(
                !grid.collides(&k.shape(&[0.0; 6]), &CollisionRule::default()),
                "{} {arm}",
                a.name
            );
        }
    }
    // The anatomies' identities, which stored runs and jobs refer to: any change to the
    // generator or the preprocessing that moves one must be intended, and update them here.
    let golden = [
        "b9e8383c4732a8ab74951e93c55002b8da600fe93ff7e69073d206170f27f63f",
        "dcd8af6a7991f58e6f77f87abdc64bb29b0c1370c338fd9bb6a956f9be9bbf72",
        "403efff35f494e226c3544d3e24d40e5321a2c01daca0479d1632b6b1a7c191a",
        "140959c9ce022379cf72c9e2aba61a76c762acbedd99bd66979cb5630c18abc8",
        "c4b7337bd80d2b3be1b82a79e78c91188ff32b79a77fb06430fbc38b0251c3d6",
    ];
    assert_eq!(hashes, golden, "synthetic-0 .. synthetic-4 hashes");
    hashes.sort();
    hashes.dedup();
    assert_eq!(hashes.len(), 5);
}

#[test]
fn synthetic_round_trips_through_nifti_and_nrrd_with_the_same_hash() {
    let d = tmp("roundtrip");
    for (n, file) in [(0u64, "s0.nii.gz"), (3, "s3.nii"), (1, "s1.nrrd")] {
        let direct = synthetic::build(n).unwrap();
        let manifest = synthetic::export(n, &d.join(file)).unwrap();
        let imported = anatomy::load(manifest.to_str().unwrap()).unwrap();
        assert_eq!(imported.hash, direct.hash, "{file}");
        assert_eq!(imported, direct);
    }
    // Names the manifest could not load are refused before anything is written.
    for file in ["s.nhdr", "s.gz", "s", "s.NII.GZ"] {
        let e = synthetic::export(0, &d.join(file)).unwrap_err().to_string();
        assert!(e.contains(".nii, .nii.gz or .nrrd"), "{file}: {e}");
        assert!(!d.join(file).exists(), "{file}");
    }
}

#[test]
fn a_free_label_segmentation_gives_the_same_anatomy() {
    // Relabel as an air segmentation: lumen 7, everything else 0, polyp 9.
    let (vol, spec, entry) = synthetic::SyntheticParams::for_index(4).generate();
    let classes = classify(&vol, &spec, entry).unwrap();
    let mut air = vol.clone();
    for (i, l) in air.labels.iter_mut().enumerate() {
        *l = match classes.classes[i] {
            0 => 7,
            2 => 9,
            _ => 0,
        };
    }
    let spec2 = LabelSpec {
        rule: LabelRule::Free(vec![7]),
        polyp: 9,
    };
    let c2 = classify(&air, &spec2, entry).unwrap();
    assert_eq!(c2, classes);
    let a = preprocess("air", &c2, entry, None, &PreprocessSettings::default()).unwrap();
    assert_eq!(a.hash, synthetic::build(4).unwrap().hash);
}

#[test]
fn the_crop_never_changes_a_verdict() {
    // A long segment, so that the region of interest is a real sub-volume.
    let mut p = synthetic::SyntheticParams::for_index(0);
    p.length = 420.0;
    p.polyp_t = 330.0;
    let (vol, spec, entry) = p.generate();
    let classes = classify(&vol, &spec, entry).unwrap();
    let cropped = preprocess(
        "long",
        &classes,
        entry,
        None,
        &PreprocessSettings::default(),
    )
    .unwrap();
    assert!(
        cropped.crop.grid.dims[2] < vol.grid.dims[2] - 50,
        "{:?}",
        cropped.crop.grid.dims
    );
    let mut full: Anatomy = cropped.clone();
    full.crop = ClassVolume {
        grid: classes.grid,
        classes: classes.classes.clone(),
    };
    full.crop_offset = [0, 0, 0];
    let gc = ClearanceGrid::new(&cropped);
    let gf = ClearanceGrid::new(&full);
    let model = RobotModel::default();
    let mut rng = Stream::new(&[55]);
    let rule = CollisionRule::default();
    let mut free = 0;
    for i in 0..200_000 {
        let d = Design::new([
            rng.range(0.0, 50.0),
            rng.range(0.0, 50.0),
            rng.range(0.0, 50.0),
        ])
        .unwrap();
        let k = ArmKinematics::new(&model, if i % 2 == 0 { Arm::Left } else { Arm::Right }, d);
        let s = k.shape(&k.limits.sample(&mut rng));
        let v = gf.collides_plain(&s, &rule);
        assert_eq!(gc.collides_plain(&s, &rule), v, "seed 55 sample {i}");
        free += usize::from(!v);
    }
    assert!(free > 10_000);
    // The crop must be what ships: smaller blob than the full volume.
    assert!(cropped.crop.classes.len() < classes.classes.len());
}

#[test]
fn blobs_round_trip_and_detect_tampering() {
    let a = synthetic::build(2).unwrap();
    let bytes = a.to_bytes();
    assert!(bytes.len() < 2_000_000, "{} bytes", bytes.len());
    assert_eq!(Anatomy::from_bytes(&bytes).unwrap(), a);
    let mut bad = bytes.clone();
    // Flip a digit of the stored scope position inside the JSON metadata.
    let s = String::from_utf8_lossy(&bad[16..]).to_string();
    let at = s.find("\"position\":[").unwrap() + 13;
    bad[16 + at] = if bad[16 + at] == b'1' { b'2' } else { b'1' };
    assert!(matches!(
        Anatomy::from_bytes(&bad),
        Err(ModelError::Blob { .. })
    ));
    assert!(Anatomy::from_bytes(&bytes[..bytes.len() / 2]).is_err());
    assert!(Anatomy::from_bytes(b"garbage").is_err());
    let f = tmp("blob").join("a.dxa");
    a.save(&f).unwrap();
    assert_eq!(anatomy::load(f.to_str().unwrap()).unwrap().hash, a.hash);
}

#[test]
fn manifests_are_validated_and_a_scope_override_wins() {
    let d = tmp("manifest");
    let mpath = synthetic::export(3, &d.join("m.nii.gz")).unwrap();
    let good = Manifest::parse(&mpath).unwrap();
    let write = |m: &Manifest, name: &str| {
        let p = d.join(name);
        m.write(&p).unwrap();
        p
    };
    let load = |p: &PathBuf| anatomy::load(p.to_str().unwrap());
    let mut m = good.clone();
    m.free_labels = Some(vec![0]);
    assert!(
        load(&write(&m, "both.toml"))
            .unwrap_err()
            .to_string()
            .contains("exactly one")
    );
    // An entry in the body outside the wall is free but does not reach the polyp.
    let mut m = good.clone();
    m.entry_voxel = [0, 0, 0];
    let r = load(&write(&m, "body.toml"));
    assert!(
        matches!(
            r,
            Err(ModelError::PolypUnreachable | ModelError::NoScopePose { .. })
        ),
        "{r:?}"
    );
    let (vol, _, _) = synthetic::SyntheticParams::for_index(3).generate();
    let wall = vol
        .labels
        .iter()
        .position(|&l| l == synthetic::LABEL_WALL)
        .unwrap();
    let c = vol.grid.coords(wall);
    let mut m = good.clone();
    m.entry_voxel = [c[0] as i64, c[1] as i64, c[2] as i64];
    assert!(matches!(
        load(&write(&m, "entry.toml")),
        Err(ModelError::EntryNotFree { label: 1, .. })
    ));
    let mut m = good.clone();
    m.entry_voxel = [0, 0, 100_000];
    assert!(matches!(
        load(&write(&m, "outside.toml")),
        Err(ModelError::EntryOutside { .. })
    ));
    let mut m = good.clone();
    m.polyp_label = 42;
    assert!(matches!(
        load(&write(&m, "polyp.toml")),
        Err(ModelError::PolypMissing { label: 42 })
    ));
    let mut m = good.clone();
    m.label_file = "nope.nii.gz".into();
    assert!(
        load(&write(&m, "file.toml"))
            .unwrap_err()
            .to_string()
            .contains("nope.nii.gz")
    );
    std::fs::write(d.join("typo.toml"), "label_fiel = 'x'\n").unwrap();
    assert!(matches!(
        load(&d.join("typo.toml")),
        Err(ModelError::Manifest { .. })
    ));
    assert!(matches!(
        anatomy::load("synthetic-x"),
        Err(ModelError::UnknownAnatomy { .. })
    ));
    assert!(matches!(
        anatomy::load("colon.nii.gz"),
        Err(ModelError::UnknownAnatomy { .. })
    ));

    let auto = load(&mpath).unwrap();
    let mut m = good.clone();
    let dir = auto.scope.direction();
    m.scope = Some(dexopt_common::anatomy::ScopeOverride {
        position: auto.scope.position,
        direction: [dir[0] + 0.1, dir[1], dir[2]],
        x_axis: None,
    });
    let o = load(&write(&m, "scope.toml")).unwrap();
    assert!(!o.scope_auto);
    assert_ne!(o.hash, auto.hash);
    assert_eq!(o.scope.position, auto.scope.position);
    let mut m = good.clone();
    m.scope = Some(dexopt_common::anatomy::ScopeOverride {
        position: [0.0; 3],
        direction: [0.0; 3],
        x_axis: None,
    });
    assert!(matches!(
        load(&write(&m, "zero.toml")),
        Err(ModelError::BadScopePose { .. })
    ));
    // A position outside the volume, or in free space the entry does not reach (the body
    // around the colon), is a frame mistake: refused, not scored 0.
    let corner = dexopt_common::nifti::read(&d.join("m.nii.gz"))
        .unwrap()
        .grid
        .to_world([0.0; 3]);
    for (position, want) in [
        ([1e4, 1e4, 1e4], "outside"),
        (corner, "not lumen connected"),
    ] {
        let mut m = good.clone();
        m.scope = Some(dexopt_common::anatomy::ScopeOverride {
            position,
            direction: dir,
            x_axis: None,
        });
        let e = load(&write(&m, "away.toml")).unwrap_err();
        assert!(
            matches!(e, ModelError::BadScopePose { .. }) && e.to_string().contains(want),
            "{position:?}: {e}"
        );
    }
}

/// Re-encodes a blob with its metadata JSON edited (the voxel stream kept as is).
fn with_meta(bytes: &[u8], edit: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let len = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    let mut meta: serde_json::Value = serde_json::from_slice(&bytes[16..16 + len]).unwrap();
    edit(&mut meta);
    let json = serde_json::to_vec(&meta).unwrap();
    let mut out = bytes[..8].to_vec();
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[16 + len..]);
    out
}

/// Sizes and offsets in a blob come from a file: ones that overflow are errors, not panics
/// (or, in a release build, wrapped values that pass the checks).
#[test]
fn blobs_with_overflowing_lengths_are_errors() {
    let a = synthetic::build(1).unwrap();
    let bytes = a.to_bytes();
    assert_eq!(Anatomy::from_bytes(&with_meta(&bytes, |_| {})).unwrap(), a);
    let blob_err = |b: &[u8]| match Anatomy::from_bytes(b) {
        Err(ModelError::Blob { reason }) => reason,
        other => panic!("expected a blob error, got {other:?}"),
    };
    // A metadata length of u64::MAX: `16 + len` would wrap to 15.
    let mut huge = bytes.clone();
    huge[8..16].copy_from_slice(&u64::MAX.to_le_bytes());
    assert!(blob_err(&huge).contains("truncated metadata"));
    let mut past = bytes.clone();
    past[8..16].copy_from_slice(&(bytes.len() as u64).to_le_bytes());
    assert!(blob_err(&past).contains("truncated metadata"));
    // A crop offset whose sum with the crop's size wraps.
    let off = with_meta(&bytes, |m| m["crop_offset"][0] = u64::MAX.into());
    assert!(blob_err(&off).contains("outside the source volume"));
    // Dimensions whose product wraps (to 0 and to 2 voxels).
    for dims in [[1u64 << 32, 1 << 32, 1], [(1 << 63) + 1, 2, 1]] {
        for field in ["crop_dims", "source_dims"] {
            let b = with_meta(&bytes, |m| m[field] = serde_json::json!(dims));
            assert!(blob_err(&b).contains("too large"), "{field} {dims:?}");
        }
    }
    // A voxel stream that inflates far past the crop is refused after one byte more.
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::new(6));
    std::io::Write::write_all(&mut enc, &vec![0u8; 16 << 20]).unwrap();
    let bomb = enc.finish().unwrap();
    let len = u64::from_le_bytes(bytes[8..16].try_into().unwrap()) as usize;
    let mut b = bytes[..16 + len].to_vec();
    b.extend_from_slice(&bomb);
    assert!(blob_err(&b).contains("does not match the crop"));
    // No goal voxels: a score would divide by zero. (More than `MAX_GOALS`, which cells
    // cannot number, meets the same check; a compile-time assertion proves the bound.)
    let none = with_meta(&bytes, |m| m["goals"] = serde_json::json!([]));
    assert!(
        blob_err(&none).contains("0 goal voxels (1 to"),
        "{}",
        blob_err(&none)
    );
}

/// The content hash proves integrity, not meaning: a blob rewritten with a valid hash but a
/// repeated or unordered goal, or a scope frame that is not a rotation, is refused.
#[test]
fn blobs_whose_hash_matches_are_still_checked_for_meaning() {
    let a = synthetic::build(1).unwrap();
    assert!(a.goals.len() >= 3);
    let rehashed = |edit: &dyn Fn(&mut Anatomy)| {
        let mut b = a.clone();
        edit(&mut b);
        b.hash = b.compute_hash();
        match Anatomy::from_bytes(&b.to_bytes()) {
            Err(ModelError::Blob { reason }) => reason,
            other => panic!("expected a blob error, got {other:?}"),
        }
    };
    assert_eq!(Anatomy::from_bytes(&a.to_bytes()).unwrap(), a);
    let repeated = rehashed(&|b| b.goals[1] = b.goals[0]);
    assert!(
        repeated.contains("ascending order without repeats"),
        "{repeated}"
    );
    let swapped = rehashed(&|b| b.goals.swap(1, 2));
    assert!(swapped.contains("ascending order"), "{swapped}");
    // (A NaN or infinite value cannot be written: JSON has none, and `null` is refused.)
    for (what, edit) in [
        (
            "scaled",
            (|b: &mut Anatomy| b.scope.rotation[0][0] *= 1.5) as fn(&mut Anatomy),
        ),
        ("reflected", |b| {
            b.scope.rotation[2] = b.scope.rotation[2].map(|x| -x)
        }),
    ] {
        let e = rehashed(&edit);
        assert!(e.contains("not a rotation"), "{what}: {e}");
    }
}

/// Preprocessing settings are validated: a crop margin below the tube radius or a reach below
/// the robot's would turn lumen near the crop's border into tissue (silently lower scores).
#[test]
fn preprocessing_settings_are_validated() {
    assert!(PreprocessSettings::default().validate().is_ok());
    let robot = RobotModel::default();
    type Edit = fn(&mut PreprocessSettings);
    let cases: [(&str, Edit); 10] = [
        ("crop_margin", |s| s.crop_margin = f64::NAN),
        ("crop_margin", |s| s.crop_margin = -1.0),
        ("crop_margin", |s| s.crop_margin = 1.0),
        ("crop_margin", |s| s.crop_margin = 1e300),
        ("reach", |s| s.reach = f64::NAN),
        ("reach", |s| s.reach = 10.0),
        ("resection_margin", |s| s.resection_margin = -5.0),
        ("scope_max_distance", |s| {
            s.scope_max_distance = f64::INFINITY
        }),
        ("centerline_power", |s| s.centerline_power = f64::NAN),
        ("centerline_power", |s| s.centerline_power = -1.0),
    ];
    for (field, edit) in cases {
        let mut s = PreprocessSettings::default();
        edit(&mut s);
        let e = s.validate().unwrap_err();
        assert!(e.starts_with(field), "{field}: {e}");
    }
    // The floors are the robot's own figures, which pass.
    let floor = PreprocessSettings {
        crop_margin: robot.left.outer_radius.max(robot.right.outer_radius),
        reach: robot.max_reach(),
        resection_margin: 0.0,
        ..PreprocessSettings::default()
    };
    assert!(floor.validate().is_ok());

    // Through a manifest: a clear error naming the section and field, before any work.
    let d = tmp("preprocess");
    let mpath = synthetic::export(0, &d.join("m.nrrd")).unwrap();
    let mut m = Manifest::parse(&mpath).unwrap();
    m.preprocess = Some(PreprocessSettings {
        crop_margin: -3.0,
        ..PreprocessSettings::default()
    });
    let p = d.join("bad.toml");
    m.write(&p).unwrap();
    let e = anatomy::load(p.to_str().unwrap()).unwrap_err().to_string();
    assert!(e.contains("[preprocess] crop_margin = -3"), "{e}");
    // And directly.
    let (vol, spec, entry) = synthetic::SyntheticParams::for_index(0).generate();
    let classes = classify(&vol, &spec, entry).unwrap();
    let bad = PreprocessSettings {
        reach: 1.0,
        ..PreprocessSettings::default()
    };
    assert!(matches!(
        preprocess("x", &classes, entry, None, &bad),
        Err(ModelError::Preprocess { .. })
    ));
}

/// An anatomy holds only what a robot of its preprocessing's reach and tube radii can touch:
/// a robot that reaches farther, or a wider tube than the crop margin, is refused with the
/// setting to change, and one within both is admitted.
#[test]
fn an_anatomy_admits_only_robots_it_was_preprocessed_for() {
    let s = PreprocessSettings::default();
    let spec = RobotModel::default();
    assert!(s.admits(&spec).is_ok());
    let mut slim = spec;
    slim.left.inner_radius = 1.0;
    slim.insertion_max = 20.0;
    assert!(s.admits(&slim).is_ok(), "a thinner robot fits");
    let mut wide = spec;
    wide.left.channel = [-5.0, 0.0];
    let e = s.admits(&wide).unwrap_err();
    assert!(
        e.contains("reaches 155 mm") && e.contains("reach = 155"),
        "{e}"
    );
    let mut fat = spec;
    fat.right.outer_radius = 5.0;
    fat.right.outer_curvature_max = 0.02;
    assert!(fat.validate().is_ok());
    let e = PreprocessSettings {
        crop_margin: 4.0,
        ..s
    }
    .admits(&fat)
    .unwrap_err();
    assert!(e.contains("crop_margin = 5"), "{e}");
    assert!(s.admits(&fat).is_ok(), "the default margin is 10 mm");
}
