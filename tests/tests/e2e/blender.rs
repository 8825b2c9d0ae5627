//! The live path into Blender, all real: sou-sim → sou-bridge → mocap-process stream → the add-on in
//! headless Blender (PyPI bpy), which poses the demo rig from the frames it receives. Also measures
//! the end-to-end latency from the bridge's arrival stamp to the bone update.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use mocap_tests::{bin, collect, eventually, loopback_session, query_json, workspace, Proc};
use mocap_wire::{keys, PoseFrame};

/// A Python that imports bpy and zenoh: $MOCAP_BPY_PYTHON, else <workspace>/.venv-bpy/bin/python.
fn bpy_python() -> Option<PathBuf> {
    let p = std::env::var_os("MOCAP_BPY_PYTHON").map(PathBuf::from).unwrap_or_else(|| workspace().join(".venv-bpy/bin/python"));
    let ok = Command::new(&p).args(["-c", "import bpy, zenoh"]).output().map(|o| o.status.success()).unwrap_or(false);
    ok.then_some(p)
}

fn sandboxed<'a>(cmd: &'a mut Command, home: &Path) -> &'a mut Command {
    std::fs::create_dir_all(home).unwrap();
    for v in ["HOME", "XDG_CONFIG_HOME", "XDG_CACHE_HOME", "XDG_DATA_HOME", "TMPDIR", "MESA_SHADER_CACHE_DIR"] {
        cmd.env(v, home);
    }
    cmd
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn addon_follows_a_live_stream_processor() {
    let Some(py) = bpy_python() else {
        println!("SKIP addon_follows_a_live_stream_processor: no Python with bpy and zenoh (set MOCAP_BPY_PYTHON; deploy/install-test-deps.sh makes one)");
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let home = d.join("home");
    // The demo rig and the add-on, as a user would get them.
    let rig_dir = d.join("rig");
    assert!(Command::new(bin("mocap-export")).args(["demo-rig", "-o", rig_dir.to_str().unwrap()]).status().unwrap().success());
    let o =
        sandboxed(Command::new("timeout").arg("300").arg(&py).arg("make_demo_rig.py").arg("demo_rig.blend").current_dir(&rig_dir), &home)
            .output()
            .unwrap();
    assert!(o.status.success(), "demo rig: {}", String::from_utf8_lossy(&o.stderr));
    let zip = d.join("mocap_live.zip");
    assert!(Command::new(bin("mocap-export")).args(["addon-zip", "-o", zip.to_str().unwrap()]).status().unwrap().success());
    let addons = d.join("addons");
    assert!(Command::new(&py).args(["-m", "zipfile", "-e"]).arg(&zip).arg(&addons).status().unwrap().success());
    let body = mocap_body::Body::table1();
    let parents: BTreeMap<String, Option<String>> = body.nodes().iter().map(|n| (n.id.clone(), n.parent.clone())).collect();
    let parents_json = d.join("parents.json");
    std::fs::write(&parents_json, serde_json::to_string(&parents).unwrap()).unwrap();

    let (session, loc) = loopback_session().await;
    let rig = "blend1";
    let frames = collect::<PoseFrame>(&session, &keys::pose(rig)).await;
    let z = ["--connect", loc.as_str(), "--listen", "tcp/127.0.0.1:0", "--no-multicast-scouting"];
    let glob = format!("{}/ttySOU*", d.display());
    let mut a = vec!["--rig", rig, "--port", &glob, "--rescan", "0.2"];
    a.extend_from_slice(&z);
    let _bridge = Proc::start("sou-bridge", &a, d);
    let mut s = vec!["stream", "--rig", rig, "--rate", "60", "--delay-ms", "0", "--smooth", "none", "--no-joints"];
    s.extend_from_slice(&z);
    let _stream = Proc::start("mocap-process", &s, d);
    let ck = keys::processor_control(&keys::rig_prefix(rig), "stream");
    assert!(eventually(Duration::from_secs(20), || query_json(&session, &ck, Some("status"))).await.is_some(), "stream never answered");
    let _sim = Proc::start("sou-sim", &["--count", "6", "--dir", d.to_str().unwrap(), "--duration", "60", "--boot", "0.1"], d);
    let n = 300;
    let out = tokio::task::spawn_blocking({
        let (py, addons, blend, parents_json, home, loc) =
            (py.clone(), addons.clone(), rig_dir.join("demo_rig.blend"), parents_json.clone(), home.clone(), loc.clone());
        move || {
            sandboxed(Command::new("timeout").arg("180").arg(&py), &home)
                .arg(workspace().join("exporter/tests/py/addon_stream.py"))
                .arg(&addons)
                .arg(&blend)
                .arg(&loc)
                .arg(rig)
                .arg(n.to_string())
                .arg(&parents_json)
                .output()
                .unwrap()
        }
    })
    .await
    .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or_else(|| panic!("add-on script printed no result:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr)));
    let r: serde_json::Value = serde_json::from_str(line).unwrap();
    println!("add-on live: {r}");
    assert!(out.status.success(), "add-on check failed: {r}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(r["applied"].as_u64().unwrap() >= n, "{r}");
    assert_eq!(r["bad"], 0);
    assert!(r["pose_error_deg"].as_f64().unwrap() < 0.01, "{r}");
    // The frame the add-on posed is one the processor published, decoded identically.
    let frames = frames.lock().unwrap();
    let seq = r["seq"].as_u64().unwrap();
    let f = frames.iter().find(|f| f.seq == seq && Some(f.epoch) == r["epoch"].as_u64()).expect("the add-on's frame was published");
    for (j, pj) in f.joints.iter().zip(r["joints"].as_array().unwrap()) {
        assert_eq!(pj[0].as_str().unwrap(), j.node);
        let q: Vec<f64> = pj[1].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        // (JSON text in between: serde_json's float parsing is within an ulp, not exact.)
        assert!(q.iter().zip(&j.q).all(|(a, b)| (a - b).abs() < 1e-12), "{}: {q:?} vs {:?}", j.node, j.q);
    }
    let lat = &r["latency_ms"];
    assert!(lat["n"].as_u64().unwrap() >= n);
    assert!(lat["p50"].as_f64().unwrap() < 100.0, "{lat}");
}
