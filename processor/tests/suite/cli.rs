//! The real binary: subcommands, files, session directories, and bad input (never a panic).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use mocap_body::Body;
use mocap_process::synth::{Synth, SynthConfig};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mocap-process"))
}

/// A scratch directory removed when the test ends (pass or fail).
struct Tmp(PathBuf);

impl Drop for Tmp {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

impl std::ops::Deref for Tmp {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

fn tmp(name: &str) -> Tmp {
    let d = std::env::temp_dir().join(format!("mocap-process-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Tmp(d)
}

fn run(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn assert_clean_failure(o: &Output, needles: &[&str]) {
    let e = stderr(o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    for n in needles {
        assert!(e.contains(n), "missing {n:?} in {e}");
    }
}

fn synth_file(dir: &Path, header: bool) -> PathBuf {
    let s = Synth::new(Body::table1(), SynthConfig { seconds: 20.0, header, ..Default::default() });
    let p = dir.join("raw.csv");
    std::fs::write(&p, s.render()).unwrap();
    p
}

#[test]
fn run_writes_the_contract_csv() {
    let d = tmp("run");
    let raw = synth_file(&d, false);
    let out = d.join("out.csv");
    let o = run(&["run", raw.to_str().unwrap(), "-o", out.to_str().unwrap(), "--tpose", "0.5:2.5"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // Piped: no progress bar.
    assert!(!stderr(&o).contains("[="), "{}", stderr(&o));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll"));
    let mut last_t = f64::NEG_INFINITY;
    let mut rows = 0;
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        assert_eq!(f.len(), 10, "{l}");
        let t: f64 = f[0].parse().unwrap();
        assert!(t >= last_t, "not sorted at {l}");
        last_t = t;
        match f[1] {
            "N0_0" => assert_eq!(f[2], "", "the anchor's parent is empty"),
            "N1_1" => assert_eq!(f[2], "N1_0"),
            "N3_0" => assert_eq!(f[2], "N0_0"),
            _ => assert!(!f[2].is_empty()),
        }
        let q: Vec<f64> = f[3..7].iter().map(|v| v.parse().unwrap()).collect();
        assert!((q.iter().map(|v| v * v).sum::<f64>().sqrt() - 1.0).abs() < 1e-6, "{l}");
        rows += 1;
    }
    // 12 nodes × every SOU sample.
    assert!(rows > 12 * 20 * 25, "{rows}");
}

#[test]
fn session_directory_header_and_stdout() {
    let d = tmp("session");
    synth_file(&d, true);
    let o = run(&["summary", d.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s = String::from_utf8(o.stdout).unwrap();
    assert!(s.starts_with("Time Frame: ") && s.contains("Node Count: 6\n") && s.contains("Node: N5|Data Count: "), "{s}");
    let o = run(&["run", d.to_str().unwrap(), "-o", "-", "--rate", "30", "--smooth", "one-euro:mincutoff=5,beta=2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8(o.stdout).unwrap().starts_with("t_ms,node,parent,"));
}

#[test]
fn report_lists_dropped_lines() {
    let d = tmp("report");
    let p = d.join("log.csv");
    std::fs::write(&p, "boot garbage\n0,N0,1,0,0,0,0,0\n40,N0,1.2.3,0,0,0,0,0\n80,N0,1,0,0,0,0,0\n").unwrap();
    let o = run(&["summary", p.to_str().unwrap(), "--report"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains("log.csv:1: field_count: boot garbage"), "{e}");
    assert!(e.contains("log.csv:3: bad_number: 40,N0,1.2.3,0,0,0,0,0"), "{e}");
    let o = run(&["summary", p.to_str().unwrap(), "--skip-lines", "1"]);
    assert!(String::from_utf8(o.stdout).unwrap().contains("Node: N0|Data Count: 2|MeanDelT: 80.000000|"));
}

#[test]
fn bad_input_fails_clearly() {
    let d = tmp("bad");
    let empty = d.join("empty.csv");
    std::fs::write(&empty, "").unwrap();
    assert_clean_failure(&run(&["summary", empty.to_str().unwrap()]), &["empty.csv", "no clean samples"]);
    let nan = d.join("nan.csv");
    std::fs::write(&nan, "0,N0,NaN,0,0,0,0,0\n").unwrap();
    assert_clean_failure(&run(&["summary", nan.to_str().unwrap()]), &["nan.csv", "no clean samples"]);
    let back = d.join("back.csv");
    std::fs::write(&back, "100,N0,1,0,0,0,0,0\n50,N0,1,0,0,0,0,0\n").unwrap();
    assert_clean_failure(&run(&["summary", back.to_str().unwrap()]), &["back.csv:2", "N0", "backwards"]);
    assert_clean_failure(&run(&["summary", d.join("missing.csv").to_str().unwrap()]), &["missing.csv"]);
    // The data lacks SOUs the body needs.
    let part = d.join("part.csv");
    std::fs::write(&part, "0,N0,1,0,0,0,0,0\n40,N0,1,0,0,0,0,0\n").unwrap();
    assert_clean_failure(&run(&["run", part.to_str().unwrap(), "-o", "-"]), &["part.csv", "N1_0", "SOU N1"]);
    // Body files: duplicate and unknown parent (mocap-body's errors, named by file).
    let body = d.join("dog.json");
    std::fs::write(&body, r#"{"name":"dog","nodes":[{"id":"N0_0","parent":null,"segment":"a","offset":[0,0,0],"direction":[1,0,0],"length":1},{"id":"N0_0","parent":null,"segment":"b","offset":[0,0,0],"direction":[1,0,0],"length":1}]}"#).unwrap();
    assert_clean_failure(
        &run(&["run", part.to_str().unwrap(), "-o", "-", "--body", body.to_str().unwrap()]),
        &["dog.json", "N0_0", "twice"],
    );
    std::fs::write(&body, r#"{"name":"dog","nodes":[{"id":"N0_0","parent":null,"segment":"a","offset":[0,0,0],"direction":[1,0,0],"length":1},{"id":"N0_1","parent":"N7_0","segment":"b","offset":[0,0,0],"direction":[1,0,0],"length":1}]}"#).unwrap();
    assert_clean_failure(&run(&["error-budget", "--body", body.to_str().unwrap()]), &["dog.json", "N7_0"]);
    // A T-pose interval without data, a bad smoothing spec, euler mode with a quaternion smoother.
    assert_clean_failure(&run(&["run", part.to_str().unwrap(), "-o", "-", "--body", "/nonexistent.json"]), &["/nonexistent.json"]);
    let raw = synth_file(&d, false);
    assert_clean_failure(&run(&["run", raw.to_str().unwrap(), "-o", "-", "--tpose", "100:101"]), &["--tpose", "N0_0"]);
    let o = run(&["run", raw.to_str().unwrap(), "-o", "-", "--smooth", "gaussian:sigma=1,2"]);
    assert_eq!(o.status.code(), Some(2), "clap usage error: {}", stderr(&o));
    assert!(stderr(&o).contains("three"), "{}", stderr(&o));
    assert_clean_failure(
        &run(&["run", raw.to_str().unwrap(), "-o", "-", "--relative", "euler", "--smooth", "quat-gaussian:sigma=1"]),
        &["--relative euler"],
    );
}

#[test]
fn a_small_custom_body_runs() {
    let d = tmp("custom");
    let body = d.join("arm.json");
    std::fs::write(&body, r#"{"name":"arm","nodes":[{"id":"A0_0","parent":null,"segment":"base","offset":[0,0,0],"direction":[1,0,0],"length":1},{"id":"A0_1","parent":"A0_0","segment":"link","offset":[1,0,0],"direction":[1,0,0],"length":1}]}"#).unwrap();
    let raw = d.join("raw.csv");
    std::fs::write(&raw, "0,A0,180,0,0,180,0,10\n40,A0,180,0,0,180,0,20\n80,N9,1,0,0,0,0,0\n").unwrap();
    let o = run(&["run", raw.to_str().unwrap(), "-o", "-", "--body", body.to_str().unwrap(), "--smooth", "none"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8(o.stdout.clone()).unwrap();
    assert_eq!(
        out,
        "t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll\n\
         0.000,A0_0,,1.0000000,0.0000000,0.0000000,0.0000000,0.0000,0.0000,0.0000\n\
         0.000,A0_1,A0_0,0.9961947,0.0871557,0.0000000,0.0000000,0.0000,0.0000,10.0000\n\
         40.000,A0_0,,1.0000000,0.0000000,0.0000000,0.0000000,0.0000,0.0000,0.0000\n\
         40.000,A0_1,A0_0,0.9848078,0.1736482,0.0000000,0.0000000,0.0000,0.0000,20.0000\n"
    );
    assert!(stderr(&o).contains("N9") && stderr(&o).contains("ignored"), "{}", stderr(&o));
}

#[test]
fn error_budget_is_table_7() {
    let o = run(&["error-budget"]);
    assert!(o.status.success());
    let want = "Node\tChain Length\tStatic Error (°)\tDynamic Error (°)\n\
N0_0\t1\t[0.581, 0.502, 1.073]\t[0.625, 0.668, 1.110]\n\
N0_1\t2\t[1.162, 1.004, 2.146]\t[1.250, 1.336, 2.220]\n\
N1_0\t3\t[1.743, 1.506, 3.219]\t[1.875, 2.004, 3.330]\n\
N1_1\t4\t[2.324, 2.008, 4.292]\t[2.500, 2.672, 4.440]\n\
N2_0\t3\t[1.743, 1.506, 3.219]\t[1.875, 2.004, 3.330]\n\
N2_1\t4\t[2.324, 2.008, 4.292]\t[2.500, 2.672, 4.440]\n\
N3_0\t2\t[1.162, 1.004, 2.146]\t[1.250, 1.336, 2.220]\n\
N3_1\t3\t[1.743, 1.506, 3.219]\t[1.875, 2.004, 3.330]\n\
N4_0\t2\t[1.162, 1.004, 2.146]\t[1.250, 1.336, 2.220]\n\
N4_1\t3\t[1.743, 1.506, 3.219]\t[1.875, 2.004, 3.330]\n\
N5_0\t3\t[1.743, 1.506, 3.219]\t[1.875, 2.004, 3.330]\n\
N5_1\t4\t[2.324, 2.008, 4.292]\t[2.500, 2.672, 4.440]\n";
    assert_eq!(String::from_utf8(o.stdout).unwrap(), want);
    let o = run(&["error-budget", "--static", "1,2,3", "--dynamic", "0.5,0.5,0.5"]);
    assert!(String::from_utf8(o.stdout).unwrap().contains("N1_1\t4\t[4.000, 8.000, 12.000]\t[2.000, 2.000, 2.000]"));
}

#[test]
fn plot_writes_svgs() {
    let d = tmp("plot");
    let raw = synth_file(&d, false);
    let out = d.join("plots");
    let o = run(&["plot", raw.to_str().unwrap(), "-o", out.to_str().unwrap(), "--tpose", "0.5:2.5"]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in ["rates.svg", "N1_0_yaw.svg", "N5_1_roll.svg", "N0_0_spectrum.svg", "index.html"] {
        let t = std::fs::read_to_string(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        assert!(t.contains("<svg") || f.ends_with(".html"), "{f}");
    }
    let n = std::fs::read_dir(&out).unwrap().count();
    assert_eq!(n, 1 + 12 * 3 + 12 + 1);
}

/// A synthetic log with some garbage, a gap and a late unit, for comparing `--memory` modes.
fn uneven_file(dir: &Path) -> PathBuf {
    let s = Synth::new(Body::table1(), SynthConfig { seconds: 20.0, header: true, ..Default::default() });
    let mut text = String::new();
    for (k, l) in s.render().lines().enumerate() {
        let late = l.contains(",N5,") && k < 200;
        let gap = l.contains(",N3,") && (1000..1600).contains(&k);
        if !(late || gap) {
            text.push_str(l);
            text.push('\n');
        }
        if k % 211 == 7 {
            text.push_str("not a sample\n");
        }
    }
    let p = dir.join("raw.csv");
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn memory_modes_write_the_same_bytes() {
    let d = tmp("memory");
    let raw = uneven_file(&d);
    let raw = raw.to_str().unwrap();
    for args in [
        &["run", raw, "-o", "-"][..],
        &["run", raw, "-o", "-", "--tpose", "0.5:2.5", "--rate", "60"][..],
        &["run", raw, "-o", "-", "--smooth", "gaussian:sigma=1,2,3", "--skip-seconds", "1.5", "--report"][..],
        &["summary", raw, "--report"][..],
        &["summary", raw, "--skip-lines", "40"][..],
    ] {
        let whole = run(&[args, &["--memory", "whole"]].concat());
        let bounded = run(&[args, &["--memory", "bounded"]].concat());
        assert!(whole.status.success(), "{}", stderr(&whole));
        assert!(bounded.status.success(), "{}", stderr(&bounded));
        assert!(whole.stdout.len() > 200, "{args:?}");
        assert!(whole.stdout == bounded.stdout, "{args:?}: stdout differs");
        assert_eq!(stderr(&whole), stderr(&bounded), "{args:?}");
    }
    // Into a file too, and `auto` (a small log: held whole) writes the same.
    let (a, b) = (d.join("a.csv"), d.join("b.csv"));
    let o = run(&["run", raw, "-o", a.to_str().unwrap(), "--memory", "bounded", "--tpose", "1:2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = run(&["run", raw, "-o", b.to_str().unwrap(), "--tpose", "1:2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(std::fs::read(&a).unwrap() == std::fs::read(&b).unwrap());
    // The same errors.
    for args in [&["run", raw, "-o", "-", "--tpose", "300:301"][..], &["run", raw, "-o", "-", "--rate", "0"][..]] {
        let whole = run(&[args, &["--memory", "whole"]].concat());
        let bounded = run(&[args, &["--memory", "bounded"]].concat());
        assert_clean_failure(&bounded, &[]);
        assert_eq!(stderr(&whole), stderr(&bounded), "{args:?}");
    }
}

#[test]
fn bounded_memory_refusals_are_clear() {
    let d = tmp("refusals");
    let raw = synth_file(&d, true);
    let raw = raw.to_str().unwrap();
    // Stages that need a whole series.
    assert_clean_failure(
        &run(&["run", raw, "-o", "-", "--smooth", "fft:threshold=0.5", "--memory", "bounded"]),
        &["--memory bounded", "fft", "whole series"],
    );
    assert_clean_failure(
        &run(&["run", raw, "-o", "-", "--relative", "euler", "--memory", "bounded"]),
        &["--relative euler", "whole series"],
    );
    let plots = d.join("plots");
    assert_clean_failure(&run(&["plot", raw, "-o", plots.to_str().unwrap(), "--memory", "bounded"]), &["whole series"]);
    // A pipe cannot be read twice.
    let mut c = bin();
    c.args(["run", "/dev/stdin", "-o", "-", "--memory", "bounded"]);
    c.stdin(std::process::Stdio::piped()).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
    let mut child = c.spawn().unwrap();
    drop(child.stdin.take());
    let o = child.wait_with_output().unwrap();
    assert_clean_failure(&o, &["/dev/stdin", "regular file"]);
    // `auto` holds a large log whole only for what the passes cannot do, and refuses above the
    // stated size (a sparse file: the size is all that is looked at before refusing).
    let big = d.join("big.csv");
    std::fs::File::create(&big).unwrap().set_len(300_000_000).unwrap();
    let big = big.to_str().unwrap();
    assert_clean_failure(
        &run(&["run", big, "-o", "-", "--smooth", "fft:threshold=0.5"]),
        &["big.csv", "300 MB", "fft", "256 MB", "--memory whole"],
    );
    assert_clean_failure(&run(&["plot", big, "-o", plots.to_str().unwrap()]), &["big.csv", "--memory whole"]);
}
