//! The coordinator as a real child process, killed with SIGKILL mid-run and restarted, with
//! real worker processes over real sockets: the trajectory equals an uninterrupted run's and
//! no evaluation is missing or duplicated.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const TOKEN: &str = "crash-test-token";

fn run_flags(db: &str) -> Vec<String> {
    [
        "--db",
        db,
        "--run",
        "t",
        "--anatomies",
        "synthetic-3,synthetic-1",
        "--iterations",
        "10",
        "--seed",
        "17",
        "--initial-budget",
        "1500",
        "--budget-step",
        "100",
        "--batch-size",
        "32",
        "--anneal-iterations",
        "40",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

fn dexopt() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_dexopt"));
    c.env("DEXOPT_TOKEN", TOKEN);
    c
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn start_coordinator(db: &str, port: u16) -> Child {
    let mut c = dexopt()
        .arg("coordinator")
        .args(run_flags(db))
        .args([
            "--listen",
            &format!("127.0.0.1:{port}"),
            "--heartbeat-ms",
            "200",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    // Wait for "listening on".
    let out = c.stdout.take().unwrap();
    let mut lines = BufReader::new(out).lines();
    let first = lines.next().unwrap().unwrap();
    assert!(first.starts_with("listening on"), "{first}");
    std::thread::spawn(move || for _ in lines {});
    c
}

fn start_worker(port: u16, i: usize) -> Child {
    dexopt()
        .args([
            "worker",
            "--coordinator",
            &format!("http://127.0.0.1:{port}"),
            "--threads",
            "1",
        ])
        .args(["--name", &format!("crash{i}")])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn export(db: &str) -> serde_json::Value {
    let out = dexopt()
        .args(["runs", "export", "t", "--db", db, "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn trajectory(e: &serde_json::Value) -> Vec<(Vec<f64>, u64, bool)> {
    e["iterations"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| {
            (
                serde_json::from_value(i["design"].clone()).unwrap(),
                i["objective"].as_f64().unwrap().to_bits(),
                i["accepted"].as_bool().unwrap(),
            )
        })
        .collect()
}

fn wait(mut c: Child, limit: Duration) -> std::process::ExitStatus {
    let t = Instant::now();
    loop {
        if let Some(s) = c.try_wait().unwrap() {
            return s;
        }
        if t.elapsed() > limit {
            let _ = c.kill();
            panic!("process did not finish within {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn sigkilled_coordinator_resumes_the_same_trajectory() {
    let dir = std::env::temp_dir().join(format!("dexopt-crash-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let reference_db = dir.join("ref.db").display().to_string();
    let crash_db = dir.join("crash.db").display().to_string();

    // Uninterrupted reference, in one process.
    let out = dexopt()
        .arg("optimize")
        .args(run_flags(&reference_db))
        .args(["--local-workers", "2", "--quiet"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want = export(&reference_db);
    assert_eq!(want["iterations"].as_array().unwrap().len(), 11);

    // The same run served to two worker processes; the coordinator is killed mid-run.
    let port = free_port();
    let coord = start_coordinator(&crash_db, port);
    let workers: Vec<Child> = (0..2).map(|i| start_worker(port, i)).collect();
    let t = Instant::now();
    loop {
        let done = export(&crash_db)["iterations"]
            .as_array()
            .map_or(0, |a| a.len());
        if done >= 4 {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut coord = coord;
    coord.kill().unwrap(); // SIGKILL
    coord.wait().unwrap();
    let before = export(&crash_db);
    let n_before = before["iterations"].as_array().unwrap().len();
    assert!(n_before < 11, "the run finished before the kill");
    std::thread::sleep(Duration::from_millis(500));
    let coord = start_coordinator(&crash_db, port);
    assert!(wait(coord, Duration::from_secs(300)).success());
    for w in workers {
        assert!(
            wait(w, Duration::from_secs(60)).success(),
            "a worker did not exit cleanly"
        );
    }
    let got = export(&crash_db);
    assert_eq!(trajectory(&got), trajectory(&want));
    // Everything stored before the kill is still there.
    let evs = got["evaluations"].as_array().unwrap();
    for e in before["evaluations"].as_array().unwrap() {
        assert!(
            evs.iter().any(|x| x["iteration"] == e["iteration"]
                && x["design"] == e["design"]
                && x["anatomy"] == e["anatomy"]
                && x["rvdsa_sr"] == e["rvdsa_sr"]),
            "lost {e}"
        );
    }
    // One non-speculative evaluation per anatomy per iteration, no duplicates.
    for it in got["iterations"].as_array().unwrap() {
        let mine: Vec<_> = evs
            .iter()
            .filter(|e| e["iteration"] == it["iteration"] && e["speculative"] == false)
            .collect();
        assert_eq!(mine.len(), 2, "iteration {}", it["iteration"]);
        assert!(mine.iter().all(|e| e["design"] == it["design"]));
    }
    let mut keys: Vec<String> = evs
        .iter()
        .map(|e| format!("{}/{}/{}", e["iteration"], e["design"], e["anatomy"]))
        .collect();
    let n = keys.len();
    keys.sort();
    keys.dedup();
    assert_eq!(keys.len(), n);
}

#[test]
fn a_second_coordinator_on_a_live_run_is_refused_and_a_killed_ones_run_resumes_at_once() {
    let dir = std::env::temp_dir().join(format!("dexopt-lock-{}", std::process::id()));
    // (A reused pid must not find an old run here.)
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("live.db").display().to_string();
    // No workers: the first coordinator holds the run without deciding anything.
    let mut first = KillOnDrop(start_coordinator(&db, free_port()));
    let mut second = dexopt()
        .arg("coordinator")
        .args(run_flags(&db))
        .args(["--listen", &format!("127.0.0.1:{}", free_port())])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (mut stdout, mut stderr) = (second.stdout.take().unwrap(), second.stderr.take().unwrap());
    // (`wait` kills it and fails if it serves the run instead of exiting.)
    let status = wait(second, Duration::from_secs(60));
    let (mut out, mut err) = (String::new(), String::new());
    std::io::Read::read_to_string(&mut stdout, &mut out).unwrap();
    std::io::Read::read_to_string(&mut stderr, &mut err).unwrap();
    assert!(!status.success(), "a second coordinator ran: {err}");
    assert!(
        err.contains("is being driven by another coordinator"),
        "unclear refusal: {err}"
    );
    assert!(out.is_empty(), "the refused one must not listen: {out}");
    // SIGKILL frees the run for the next coordinator at once: no lease to wait out.
    first.0.kill().unwrap();
    first.0.wait().unwrap();
    let t = Instant::now();
    let mut next = KillOnDrop(start_coordinator(&db, free_port()));
    assert!(
        t.elapsed() < Duration::from_secs(30),
        "the resume waited {:?}",
        t.elapsed()
    );
    next.0.kill().unwrap();
    next.0.wait().unwrap();
}

/// A child process that a failing test does not leave running (it would hold the test
/// harness's output pipe open).
struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}
