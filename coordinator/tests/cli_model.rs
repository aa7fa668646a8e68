//! The `dexopt` binary's model commands, run as a real process.

use std::process::Command;

fn dexopt(args: &[&str]) -> (i32, String, String) {
    dexopt_with_env(args, &[])
}

/// `dexopt` with `base` then `extra` as its arguments.
fn dexopt_plus(base: &[&str], extra: &[&str]) -> (i32, String, String) {
    dexopt(&[base, extra].concat())
}

fn dexopt_with_env(args: &[&str], env: &[(&str, &str)]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_dexopt"))
        .args(args)
        .envs(env.iter().copied())
        .output()
        .expect("run dexopt");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A one-iteration optimisation on synthetic-1 at 200 nodes per arm, with `extra` flags.
fn small_optimize(db: &str, run: &str, extra: &[&str]) -> (i32, String, String) {
    let optimize = [
        "optimize",
        "--db",
        db,
        "--run",
        run,
        "--anatomies",
        "synthetic-1",
        "--iterations",
        "1",
        "--initial-budget",
        "200",
        "--budget-step",
        "0",
        "--batch-size",
        "16",
        "--local-workers",
        "1",
        "--quiet",
    ];
    dexopt_plus(&optimize, extra)
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("dexopt-cli-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn fk_prints_the_tip_ray() {
    let (code, out, err) = dexopt(&[
        "fk",
        "--arm",
        "right",
        "--design",
        "20,30,40",
        "--q",
        "28,0,0,30,0,0",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let tip: Vec<f64> = serde_json::from_value(v["tip"].clone()).unwrap();
    let tangent: Vec<f64> = serde_json::from_value(v["tangent"].clone()).unwrap();
    assert_eq!(tip, vec![3.5, 0.0, 90.0]);
    assert_eq!(tangent, vec![0.0, 0.0, 1.0]);
    // Negative values and extras.
    let (code, out, _) = dexopt(&[
        "fk",
        "--arm",
        "left",
        "--design",
        "20,30,40",
        "--q",
        "10,-3.5,-0.05,5,7,0.1",
        "--jacobian",
        "--centerline",
        "1",
    ]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["jacobian"].as_array().unwrap().len(), 3);
    assert!(v["centerline"].as_array().unwrap().len() > 10);
}

#[test]
fn fk_rejects_bad_input_with_one_line() {
    for args in [
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30",
            "--q",
            "0,0,0,0,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30,NaN",
            "--q",
            "0,0,0,0,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30,51",
            "--q",
            "0,0,0,0,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30,40",
            "--q",
            "0,0,0,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30,40",
            "--q",
            "0,0,0,31,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30,40",
            "--q",
            "0,0,0.5,0,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "middle",
            "--design",
            "20,30,40",
            "--q",
            "0,0,0,0,0,0",
        ],
        vec![
            "fk",
            "--arm",
            "left",
            "--design",
            "20,30,40",
            "--q",
            "0,0,0,0,0,0",
            "--centerline",
            "1e-9",
        ],
    ] {
        let (code, out, err) = dexopt(&args);
        assert_ne!(code, 0, "{args:?} succeeded: {out}");
        assert!(out.is_empty());
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
    }
}

#[test]
fn anatomy_info_generate_render_round_trip() {
    let (code, out, err) = dexopt(&["anatomy", "info", "synthetic-2", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    for key in ["hash", "goal_voxels", "dims", "spacing", "affine"] {
        assert!(v.get(key).is_some(), "missing {key}");
    }
    assert_eq!(v["affine"].as_array().unwrap().len(), 4);
    let rot = v["scope"]["rotation"].as_array().unwrap();
    assert_eq!(rot.len(), 3);
    assert_eq!(v["scope"]["position"].as_array().unwrap().len(), 3);
    assert_eq!(v["scope"]["direction"].as_array().unwrap().len(), 3);
    // The direction is the rotation's third column.
    for (i, row) in rot.iter().enumerate() {
        assert_eq!(row[2], v["scope"]["direction"][i]);
    }
    // Which robots it admits: the preprocessing's reach and crop margin.
    assert_eq!(v["preprocess"]["reach"], 153.5);
    assert_eq!(v["preprocess"]["crop_margin"], 10.0);
    let (code, text, err) = dexopt(&["anatomy", "info", "synthetic-2"]);
    assert_eq!(code, 0, "{err}");
    assert!(text.contains("reaching up to 153.5 mm"), "{text}");

    let d = tmp("gen");
    let nii = d.join("s2.nii.gz");
    let (code, _, err) = dexopt(&[
        "anatomy",
        "generate",
        "synthetic-2",
        "--out",
        nii.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let manifest = d.join("s2.toml");
    assert!(manifest.exists());
    let (code, out2, _) = dexopt(&["anatomy", "info", manifest.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0);
    let v2: serde_json::Value = serde_json::from_str(&out2).unwrap();
    assert_eq!(v2["hash"], v["hash"]);

    let png = d.join("s2.png");
    let (code, _, err) = dexopt(&[
        "anatomy",
        "render",
        manifest.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");

    let (code, _, err) = dexopt(&["anatomy", "info", "no-such-anatomy"]);
    assert_ne!(code, 0);
    assert!(err.contains("unknown anatomy"), "{err}");
}

#[test]
fn evaluate_prints_json_and_witnesses_and_refuses_bad_input() {
    let d = tmp("eval");
    let w = d.join("w.jsonl");
    let (code, out, err) = dexopt(&[
        "evaluate",
        "--design",
        "20,20,30",
        "--anatomy",
        "synthetic-3",
        "--budget",
        "3000",
        "--json",
        "--threads",
        "2",
        "--witnesses",
        w.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["rvdsa_sr"].as_f64().unwrap() >= 0.0);
    let arms = v["arms"].as_array().unwrap();
    assert_eq!(arms.len(), 2);
    for a in arms {
        assert!(a["arm"].is_string() && a["rvdsa_sr"].is_number());
        assert_eq!(a["triangle_coverage"].as_array().unwrap().len(), 320);
        assert!(!a["convergence"].as_array().unwrap().is_empty());
    }
    let cells: u64 = arms
        .iter()
        .map(|a| a["reached_cells"].as_u64().unwrap())
        .sum();
    let lines = std::fs::read_to_string(&w).unwrap();
    assert_eq!(lines.lines().count() as u64, cells);
    if let Some(first) = lines.lines().next() {
        let x: serde_json::Value = serde_json::from_str(first).unwrap();
        for key in ["arm", "voxel", "triangle", "q", "direction"] {
            assert!(x.get(key).is_some(), "witness lacks {key}");
        }
        assert_eq!(x["q"].as_array().unwrap().len(), 6);
    }
    // The table form.
    let (code, out, _) = dexopt(&[
        "evaluate",
        "--design",
        "20,20,30",
        "--anatomy",
        "synthetic-3",
        "--budget",
        "500",
    ]);
    assert_eq!(code, 0);
    assert!(out.contains("RVDSA"));
    // (design, anatomy, budget, extra flags): each one bad input.
    let bad: [(&str, &str, &str, &[&str]); 18] = [
        ("20,20,30", "nowhere", "10", &[]),
        ("20,NaN,30", "synthetic-0", "10", &[]),
        ("20,20,60", "synthetic-0", "10", &[]),
        ("20,20,30", "synthetic-0", "0", &[]),
        // Negative numbers are values refused with their reason, not unknown flags.
        ("20,20,30", "synthetic-0", "-5", &[]),
        ("20,20,30", "synthetic-0", "10", &["--seed", "-1"]),
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--edge-resolution", "-1"],
        ),
        ("20,20,30", "synthetic-0", "10", &["--threads", "0"]),
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--span", "--threads", "2"],
        ),
        ("20,20,30", "synthetic-0", "10", &["--strategy", "magic"]),
        ("20,20,30", "synthetic-0", "10", &["--edge-resolution", "0"]),
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--edge-resolution", "NaN"],
        ),
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--edge-resolution", "50"],
        ),
        ("20,20,30", "synthetic-0", "10", &["--threads", "5000"]),
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--batch-size", "1048576"],
        ),
        // A million walk steps per batch would take gigabytes before the first sample.
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--batch-size", "65536", "--walk-length", "16"],
        ),
        // A missing file and an unwritable witness path: one line each, and the latter
        // before any evaluation.
        ("20,20,30", "/nonexistent/a.toml", "10", &[]),
        (
            "20,20,30",
            "synthetic-0",
            "10",
            &["--witnesses", "/nonexistent/dir/w.jsonl"],
        ),
    ];
    for (design, anatomy, budget, extra) in bad {
        let mut args = vec![
            "evaluate",
            "--design",
            design,
            "--anatomy",
            anatomy,
            "--budget",
            budget,
        ];
        args.extend_from_slice(extra);
        let (code, out, err) = dexopt(&args);
        assert_ne!(code, 0, "{args:?}");
        assert!(out.is_empty(), "{args:?}: {out}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(!err.contains("unexpected argument"), "{args:?}: {err}");
        // An I/O error is stated once, not once per level of the error chain.
        if let Some(at) = err.find("(os error") {
            assert!(!err[at + 1..].contains("(os error"), "{args:?}: {err}");
        }
    }
}

#[test]
fn boolean_flags_from_the_environment_accept_one_and_zero() {
    let run = |value: &str| {
        dexopt_with_env(
            &[
                "evaluate",
                "--design",
                "20,20,30",
                "--anatomy",
                "synthetic-0",
                "--budget",
                "3",
                "--json",
            ],
            &[("DEXOPT_PAPER", value)],
        )
    };
    let batch = |out: &str| -> u64 {
        let v: serde_json::Value = serde_json::from_str(out).unwrap();
        v["planner"]["batch_size"].as_u64().unwrap()
    };
    let (code, on, err) = run("1");
    assert_eq!(code, 0, "{err}");
    assert_eq!(batch(&on), 1, "DEXOPT_PAPER=1 is the paper's batch of one");
    let (code, off, err) = run("0");
    assert_eq!(code, 0, "{err}");
    assert!(batch(&off) > 1, "DEXOPT_PAPER=0 keeps the defaults");
    let (code, out, err) = run("maybe");
    assert_ne!(code, 0);
    assert!(out.is_empty());
    assert_eq!(err.trim().lines().count(), 1, "{err}");
}

#[test]
fn report_writes_plots_and_tables_of_an_evaluation_and_refuses_bad_input() {
    let d = tmp("report");
    let (code, out, err) = dexopt(&[
        "evaluate",
        "--design",
        "20,20,30",
        "--anatomy",
        "synthetic-1",
        "--budget",
        "600",
        "--json",
        "--quiet",
    ]);
    assert_eq!(code, 0, "{err}");
    let file = d.join("ev.json");
    std::fs::write(&file, &out).unwrap();
    let dir = d.join("out");
    let (code, listed, err) = dexopt(&[
        "report",
        "evaluation",
        file.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    for name in [
        "convergence.svg",
        "voxel-coverage.svg",
        "coverage-left.svg",
        "coverage-right.svg",
        "convergence.csv",
        "triangles.csv",
    ] {
        assert!(listed.contains(name), "{name} not listed: {listed}");
        let text = std::fs::read_to_string(dir.join(name)).unwrap();
        assert!(!text.is_empty(), "{name}");
        if name.ends_with(".svg") {
            assert!(text.starts_with("<svg") && text.trim_end().ends_with("</svg>"));
        }
    }
    // The tables hold the evaluation's own numbers: 20 checkpoints and 320 triangles per arm.
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let conv = std::fs::read_to_string(dir.join("convergence.csv")).unwrap();
    assert_eq!(conv.lines().count(), 1 + 2 * 20);
    let last = v["arms"][0]["convergence"][19]["rvdsa_sr"]
        .as_f64()
        .unwrap();
    let row: Vec<&str> = conv.lines().nth(20).unwrap().split(',').collect();
    assert_eq!((row[0], row[1]), ("left", "600"));
    assert_eq!(row[2].parse::<f64>().unwrap(), last);
    let tri = std::fs::read_to_string(dir.join("triangles.csv")).unwrap();
    assert_eq!(tri.lines().count(), 1 + 2 * 320);
    // Bad input: one line, non-zero.
    std::fs::write(d.join("bad.json"), "{\"design\": 3}").unwrap();
    let mut v2 = v.clone();
    v2["arms"][1]["triangle_coverage"]
        .as_array_mut()
        .unwrap()
        .push(serde_json::json!(0.5));
    std::fs::write(d.join("extra.json"), v2.to_string()).unwrap();
    for bad in [
        d.join("bad.json"),
        d.join("missing.json"),
        d.join("extra.json"),
    ] {
        let (code, _, err) = dexopt(&["report", "evaluation", bad.to_str().unwrap()]);
        assert_ne!(code, 0);
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
    // A database that does not exist is reported, not created empty by a command that reads.
    let db = d.join("none.db");
    for args in [
        &["report", "run", "nope", "--db"][..],
        &["runs", "list", "--db"][..],
        &["runs", "show", "nope", "--db"][..],
    ] {
        let args: Vec<&str> = args.iter().copied().chain([db.to_str().unwrap()]).collect();
        let (code, _, err) = dexopt(&args);
        assert_ne!(code, 0, "{args:?}");
        assert!(err.contains("no database at"), "{args:?}: {err}");
        assert!(!db.exists(), "{args:?} created the database");
    }
    let url = format!("sqlite://{}", db.display());
    tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(dexopt_coordinator::storage::SqliteStore::connect(&url))
        .unwrap();
    let (code, _, err) = dexopt(&["report", "run", "nope", "--db", db.to_str().unwrap()]);
    assert_ne!(code, 0);
    assert!(err.contains("no run named 'nope'"), "{err}");
}

#[test]
fn evaluate_measures_work_and_span_on_one_thread() {
    let args = [
        "evaluate",
        "--design",
        "20,20,30",
        "--anatomy",
        "synthetic-1",
        "--budget",
        "3000",
        "--seed",
        "4",
    ];
    let with = |extra: &[&str]| {
        let mut v: Vec<&str> = args.to_vec();
        v.extend_from_slice(extra);
        let (code, out, err) = dexopt(&v);
        assert_eq!(code, 0, "{err}");
        out
    };
    let plain: serde_json::Value = serde_json::from_str(&with(&["--json"])).unwrap();
    let spanned: serde_json::Value = serde_json::from_str(&with(&["--json", "--span"])).unwrap();
    for (p, s) in plain["arms"]
        .as_array()
        .unwrap()
        .iter()
        .zip(spanned["arms"].as_array().unwrap())
    {
        assert!(p["timings"].get("span").is_none());
        let span = &s["timings"]["span"];
        let (w, c) = (
            span["work_s"].as_f64().unwrap(),
            span["span_s"].as_f64().unwrap(),
        );
        assert!(c > 0.0 && c <= w, "{span}");
        assert!(span["batches"].as_u64().unwrap() >= 1);
        assert_eq!(p["rvdsa_sr"], s["rvdsa_sr"]);
        assert_eq!(p["edges_checked"], s["edges_checked"]);
    }
    assert_eq!(plain["rvdsa_sr"], spanned["rvdsa_sr"]);
    let table = with(&["--span"]);
    assert!(table.contains("critical path"), "{table}");
    assert!(table.contains("128 threads"), "{table}");
}

/// The annealing settings are flags: the acceptance temperature defaults to the objective's
/// units, a bad value is refused naming the setting, and a resume with another value is a
/// settings conflict.
#[test]
fn annealing_settings_are_flags_and_part_of_the_run() {
    let dir = tmp("asa");
    let db = dir.join("asa.db");
    let db = db.to_str().unwrap();
    let run = |run: &str, extra: &[&str]| small_optimize(db, run, extra);
    let stored = |run: &str| {
        let (code, out, err) = dexopt(&["runs", "export", run, "--db", db, "--json"]);
        assert_eq!(code, 0, "{err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["summary"]["settings"]["asa"].clone()
    };
    let (code, out, err) = run("voxel", &["--objective", "voxel"]);
    assert_eq!(code, 0, "{err}");
    // One iteration of a 4,000-iteration schedule: the summary says the annealing is unfinished.
    assert!(out.contains("annealing: unfinished"), "{out}");
    assert_eq!(stored("voxel")["acceptance_t0"], 0.9);
    let (code, _, err) = run(
        "rvdsa",
        &[
            "--generating-t0",
            "0.5",
            "--generating-final-ratio",
            "0.01",
            "--acceptance-final-ratio",
            "0.05",
            "--uniform-probability",
            "0.1",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let asa = stored("rvdsa");
    assert_eq!(asa["acceptance_t0"], 0.2);
    assert_eq!(asa["t0"], 0.5);
    assert_eq!(asa["final_ratio"], 0.01);
    assert_eq!(asa["acceptance_final_ratio"], 0.05);
    assert_eq!(asa["uniform_probability"], 0.1);
    // Exports leave each evaluation's stored result out unless asked for.
    let (code, out, err) = dexopt(&["runs", "export", "voxel", "--db", db, "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(v["evaluations"][0].get("result").is_none());
    let (code, out, err) = dexopt(&["runs", "export", "voxel", "--db", db, "--json", "--results"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let e = &v["evaluations"][0];
    assert_eq!(e["result"]["arms"].as_array().unwrap().len(), 2);
    assert_eq!(e["result"]["voxel_coverage"], e["voxel_coverage"]);
    let (code, _, _) = dexopt(&["runs", "export", "voxel", "--db", db, "--results"]);
    assert_ne!(code, 0, "--results needs --json");
    // A resume with another acceptance temperature is refused and names it.
    let (code, _, err) = run("voxel", &["--objective", "voxel", "--acceptance-t0", "0.2"]);
    assert_ne!(code, 0);
    assert!(err.contains("asa") && err.contains("0.9"), "{err}");
    for (flag, value, field) in [
        ("--acceptance-t0", "-1", "acceptance_t0"),
        ("--acceptance-t0", "NaN", "acceptance_t0"),
        ("--generating-t0", "0", "generating_t0"),
        ("--generating-final-ratio", "1", "generating_final_ratio"),
        ("--acceptance-final-ratio", "0", "acceptance_final_ratio"),
        ("--uniform-probability", "1.5", "uniform_probability"),
    ] {
        let (code, _, err) = run("bad", &[flag, value]);
        assert_ne!(code, 0, "{flag} {value}");
        assert!(err.contains(field), "{flag} {value}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{flag} {value}: {err}");
    }
}

#[test]
fn bench_evaluate_rejects_a_bad_throughput_budget_before_running() {
    let out = tmp("bench-bad");
    let out = out.to_str().unwrap();
    for budget in ["0", "-3", "1e5", "100000001"] {
        let args = [
            "bench",
            "evaluate",
            "--throughput-only",
            "--throughput-budget",
            budget,
            "--out",
            out,
        ];
        let (code, stdout, err) = dexopt(&args);
        assert_ne!(code, 0, "{args:?}");
        assert!(stdout.is_empty(), "{args:?}: {stdout}");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains("throughput-budget"), "{args:?}: {err}");
    }
}

/// `--robot FILE` sets the robot of `fk`, `evaluate` and `optimize`: another robot moves the
/// tip and the score, is reported with the evaluation and stored with the run (the SPEC's
/// robot is neither), a resume with another robot is refused naming the field, and a bad file
/// or a robot the anatomy was not preprocessed for is a one-line error.
#[test]
fn robot_files_set_the_robot_everywhere() {
    let dir = tmp("robot");
    let slim = dir.join("slim.toml");
    std::fs::write(&slim, "insertion_max = 24\n[right]\ninner_radius = 0.9\n").unwrap();
    let slim = slim.to_str().unwrap();
    let tip = |extra: &[&str]| {
        let fk = [
            "fk",
            "--arm",
            "right",
            "--design",
            "20,30,40",
            "--q",
            "24,0,0,30,0,0",
        ];
        let (code, out, err) = dexopt_plus(&fk, extra);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str::<serde_json::Value>(&out).unwrap()["tip"].clone()
    };
    // q1 = 24 retracts the outer pair fully only when the insertion range is 24 mm.
    assert_ne!(tip(&[]), tip(&["--robot", slim]));
    let eval = |extra: &[&str]| {
        let evaluate = [
            "evaluate",
            "--design",
            "20,20,30",
            "--anatomy",
            "synthetic-1",
            "--budget",
            "2000",
            "--json",
        ];
        dexopt_plus(&evaluate, extra)
    };
    let (code, out, err) = eval(&[]);
    assert_eq!(code, 0, "{err}");
    let spec: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert!(spec.get("robot").is_none());
    let (code, out, err) = eval(&["--robot", slim]);
    assert_eq!(code, 0, "{err}");
    let other: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(other["robot"]["insertion_max"], 24.0);
    assert_eq!(other["robot"]["right"]["inner_radius"], 0.9);
    assert_ne!(other["rvdsa_sr"], spec["rvdsa_sr"]);
    // Bad files, and a robot that reaches past the anatomy's crop.
    let far = dir.join("far.toml");
    std::fs::write(&far, "[left]\nchannel = [-6, 0]\n").unwrap();
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, "[left]\nouter_radius = -1\n").unwrap();
    let typo = dir.join("typo.toml");
    std::fs::write(&typo, "[left]\nouter_radus = 1\n").unwrap();
    for (file, want) in [
        (far.to_str().unwrap(), "reach = 156"),
        (bad.to_str().unwrap(), "left.outer_radius"),
        (typo.to_str().unwrap(), "unknown field"),
        ("/nonexistent/robot.toml", "cannot read"),
    ] {
        let (code, out, err) = eval(&["--robot", file]);
        assert_ne!(code, 0, "{file}");
        assert!(out.is_empty() && err.contains(want), "{file}: {err}");
        assert_eq!(err.trim().lines().count(), 1, "{file}: {err}");
    }
    // Stored with the run; a resume with another robot is refused and names the field.
    let db = dir.join("robot.db");
    let db = db.to_str().unwrap();
    let optimize = |extra: &[&str]| small_optimize(db, "slim", extra);
    let (code, _, err) = optimize(&["--robot", slim]);
    assert_eq!(code, 0, "{err}");
    let (code, out, err) = dexopt(&["runs", "export", "slim", "--db", db, "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["summary"]["settings"]["robot"]["insertion_max"], 24.0);
    let (code, _, err) = optimize(&[]);
    assert_ne!(code, 0);
    assert!(
        err.contains("robot.insertion_max: stored 24.0, requested 28.0"),
        "{err}"
    );
    let (code, _, err) = optimize(&["--robot", far.to_str().unwrap()]);
    assert_ne!(code, 0);
    assert!(err.contains("reach = 156"), "{err}");
}
