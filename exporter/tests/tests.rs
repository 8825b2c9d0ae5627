//! Integration tests of `mocap-export`: the CLI, and real Blender (bpy as a module) for the BVH import,
//! the generated keyframing script, the Euler filter, rendering and the live add-on.
//!
//! Blender tests need a Python that can `import bpy` (PyPI `bpy==4.5.17`, plus `eclipse-zenoh==1.10.2`
//! for the add-on test): `MOCAP_BPY_PYTHON=/path/to/python`, else `<workspace>/.venv-bpy/bin/python`.
//! Without one they print `SKIP …` and pass.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;

use mocap_body::rotation::{from_euler_zyx, to_euler_zyx, EulerZyx, Rot};
use mocap_body::Body;
use serde_json::json;

const EXE: &str = env!("CARGO_BIN_EXE_mocap-export");
const TMP: &str = env!("CARGO_TARGET_TMPDIR");

fn crate_dir() -> PathBuf {
    PathBuf::from(&*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()))
}
fn workspace() -> PathBuf {
    crate_dir().parent().unwrap().to_path_buf()
}
fn py_dir() -> PathBuf {
    crate_dir().join("tests/py")
}

fn work(name: &str) -> PathBuf {
    let d = Path::new(TMP).join("export-tests").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// HOME, XDG_*, TMPDIR and the Mesa cache pointed at a scratch folder (Blender writes there).
fn sandbox(cmd: &mut Command) -> &mut Command {
    let home = Path::new(TMP).join("export-tests/home");
    for d in ["", "xdg", "tmp", "mesa"] {
        std::fs::create_dir_all(home.join(d)).unwrap();
    }
    cmd.env("HOME", &home)
        .env("XDG_CONFIG_HOME", home.join("xdg"))
        .env("XDG_CACHE_HOME", home.join("xdg"))
        .env("XDG_DATA_HOME", home.join("xdg"))
        .env("XDG_RUNTIME_DIR", home.join("xdg"))
        .env("TMPDIR", home.join("tmp"))
        .env("MESA_SHADER_CACHE_DIR", home.join("mesa"))
}

fn imports(py: &Path, module: &str) -> bool {
    let mut c = Command::new("timeout");
    c.arg("120").arg(py).arg("-c").arg(format!("import {module}"));
    sandbox(&mut c).stdout(Stdio::null()).stderr(Stdio::null()).status().map(|s| s.success()).unwrap_or(false)
}

/// The bpy interpreter, if any (checked once).
fn bpy() -> Option<&'static PathBuf> {
    static PY: OnceLock<Option<PathBuf>> = OnceLock::new();
    PY.get_or_init(|| {
        let cands: Vec<PathBuf> = match std::env::var_os("MOCAP_BPY_PYTHON") {
            Some(p) => vec![PathBuf::from(p)],
            None => vec![workspace().join(".venv-bpy/bin/python")],
        };
        cands.into_iter().find(|p| imports(p, "bpy"))
    })
    .as_ref()
}

macro_rules! need_bpy {
    ($test:literal) => {
        match bpy() {
            Some(p) => p,
            None => {
                eprintln!(
                    "SKIP {}: no Python with bpy (set MOCAP_BPY_PYTHON, or create {}/.venv-bpy with bpy==4.5.17)",
                    $test,
                    workspace().display()
                );
                return;
            }
        }
    };
}

fn run(cmd: &mut Command) -> Output {
    let out = sandbox(cmd).output().expect("spawn");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("$ {cmd:?}\n{}", text.lines().filter(|l| !l.starts_with("EGL Error")).collect::<Vec<_>>().join("\n"));
    out
}

fn python(py: &Path, script: &Path, args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new("timeout");
    c.arg("300").arg(py).arg(script);
    for a in args {
        c.arg(a);
    }
    run(&mut c)
}

fn cli(args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let mut c = Command::new(EXE);
    for a in args {
        c.arg(a);
    }
    run(&mut c)
}

/// `mocap-export blender CSV --mapping MAP -o SCRIPT --render PNG --render-frame 60`.
fn blender_script_with_render(csv: &Path, map: &Path, script: &Path, png: &Path) -> Output {
    cli(&[&"blender", &csv, &"--mapping", &map, &"-o", &script, &"--render", &png, &"--render-frame", &"60"])
}

fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}", o.status);
}

/// The demo rig, built once per test run.
fn demo_rig(py: &Path) -> PathBuf {
    static RIG: OnceLock<PathBuf> = OnceLock::new();
    RIG.get_or_init(|| {
        let d = work("rig");
        ok(&cli(&[&"demo-rig", &"-o", &d]));
        let blend = d.join("demo_rig.blend");
        ok(&python(py, &d.join("make_demo_rig.py"), &[&blend]));
        blend
    })
    .clone()
}

// ---- fixtures -----------------------------------------------------------------------------------

/// Known motion of the 12 nodes over `n` frames at 60 fps. The CSV's angle columns are the *principal*
/// ZYX angles of each quaternion (not unwrapped), so they contain a yaw wrap (N0_0 turns through 180°:
/// 179.8 → −179.8, a 350°+ jump) and a gimbal flip (N3_0 pitches through 90°).
fn motion(k: usize, n: usize) -> BTreeMap<&'static str, Rot> {
    let s = k as f64 / (n - 1) as f64;
    let e = |yaw: f64, pitch: f64, roll: f64| from_euler_zyx(EulerZyx { yaw, pitch, roll });
    BTreeMap::from([
        ("N0_0", e(170.0 + 20.0 * s, 5.0, 0.0)),
        ("N0_1", e(10.0 * (std::f64::consts::TAU * s).sin(), 15.0 * s, 5.0)),
        ("N1_0", e(20.0 * s, 10.0, -40.0 - 30.0 * s)),
        ("N1_1", e(45.0 * s, 0.0, 0.0)),
        ("N2_0", e(-10.0, 0.0, 50.0 * s)),
        ("N2_1", e(-30.0 * s, 0.0, 0.0)),
        ("N3_0", e(0.0, 80.0 + 20.0 * s, 0.0)),
        ("N3_1", e(0.0, -30.0 * s, 0.0)),
        ("N4_0", e(0.0, -20.0 * s, 0.0)),
        ("N4_1", e(0.0, 40.0 * s, 0.0)),
        ("N5_0", e(20.0 * s, 0.0, 0.0)),
        ("N5_1", e(0.0, -15.0 * s, 0.0)),
    ])
}

struct Fixture {
    csv: PathBuf,
    json: PathBuf,
}

/// Writes the CSV (processor contract) and the JSON the Python checks read, with t_ms = k·1000/fps.
fn fixture(dir: &Path, n: usize, fps: f64) -> Fixture {
    let body = Body::table1();
    let mut csv = String::from("t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll\n");
    let mut frames = Vec::new();
    for k in 0..n {
        let t = format!("{:.3}", k as f64 * 1000.0 / fps);
        let m = motion(k, n);
        let (mut q, mut ypr) = (serde_json::Map::new(), serde_json::Map::new());
        for node in body.nodes() {
            let r = m[node.id.as_str()];
            let e = to_euler_zyx(&r);
            let qs = [r.w, r.i, r.j, r.k].map(|v| format!("{v:.7}"));
            let ys = [e.yaw, e.pitch, e.roll].map(|v| format!("{v:.4}"));
            csv += &format!("{t},{},{},{},{}\n", node.id, node.parent.as_deref().unwrap_or(""), qs.join(","), ys.join(","));
            // The checks use the values as written (rounded), like the exporter reads them.
            let qv: Vec<f64> = qs.iter().map(|s| s.parse().unwrap()).collect();
            let yv: Vec<f64> = ys.iter().map(|s| s.parse().unwrap()).collect();
            q.insert(node.id.clone(), json!(qv));
            ypr.insert(node.id.clone(), json!(yv));
        }
        frames.push(json!({ "t_ms": t.parse::<f64>().unwrap(), "q": q, "ypr": ypr }));
    }
    let parents: serde_json::Map<String, serde_json::Value> = body.nodes().iter().map(|n| (n.id.clone(), json!(n.parent))).collect();
    let order: Vec<&str> = body.nodes().iter().map(|n| n.id.as_str()).collect();
    let doc = json!({ "fps": fps, "parents": parents, "order": order, "frames": frames });
    let f = Fixture { csv: dir.join("motion.csv"), json: dir.join("fixture.json") };
    std::fs::write(&f.csv, csv).unwrap();
    std::fs::write(&f.json, serde_json::to_string(&doc).unwrap()).unwrap();
    f
}

// ---- CLI (no Blender) ---------------------------------------------------------------------------

#[test]
fn cli_bvh_csv_json() {
    let d = work("cli");
    let f = fixture(&d, 31, 60.0);
    let bvh = d.join("out.bvh");
    ok(&cli(&[&"bvh", &f.csv, &"-o", &bvh]));
    let text = std::fs::read_to_string(&bvh).unwrap();
    assert!(text.ends_with('\n') && text.contains("Frames: 31\nFrame Time: 0.0166666667\n"), "{}", &text[text.len() - 200..]);
    assert!(text.starts_with("HIERARCHY\nROOT pelvis\n{\n\tOFFSET 0.000000 0.000000 0.000000\n"));
    let bvh2 = d.join("nodes.bvh");
    ok(&cli(&[&"bvh", &f.csv, &"-o", &bvh2, &"--fps", &"30", &"--joint-names", &"nodes"]));
    let text = std::fs::read_to_string(&bvh2).unwrap();
    assert!(text.contains("ROOT N0_0") && text.contains("Frames: 16\nFrame Time: 0.0333333333\n"));

    let csv = d.join("out.csv");
    ok(&cli(&[&"csv", &f.csv, &"-o", &csv, &"--fps", &"30"]));
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("frame,t_ms,node,parent,qw,qx,qy,qz,yaw,pitch,roll"));
    assert!(lines.nth(12).unwrap().starts_with("0.500010,16.667,N0_0,,"), "{text:.400}");
    let js = d.join("out.json");
    ok(&cli(&[&"json", &f.csv, &"-o", &js]));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&js).unwrap()).unwrap();
    assert_eq!(v["nodes"][0]["frame"][30], json!(30.0));
    assert_eq!(v["frame_end"], json!(30.0));
}

#[test]
fn cli_mapping_errors_name_the_path() {
    let d = work("cli-map");
    let f = fixture(&d, 3, 60.0);
    let bad = d.join("bad.json");
    std::fs::write(&bad, r#"{ "N1": { "MPU1": { "target": "mixamorig:RightArm", "X": "+yaw1", "Y": "~pitch1", "Z": "+roll1" } } }"#)
        .unwrap();
    let o = cli(&[&"blender", &f.csv, &"--mapping", &bad, &"-o", &d.join("a.py")]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("bad.json: $.N1.MPU1.Y: \"~pitch1\": bad sign"), "{err}");
    std::fs::write(&bad, r#"{ "N1": { "MPU1": { "target": "mixamorig:RightElbow", "X": "+yaw1", "Y": "+pitch1", "Z": "+roll1" } } }"#)
        .unwrap();
    let o = cli(&[&"check-mapping", &bad, &"--demo-bones"]);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("unknown bones (not in the rig): [\"mixamorig:RightElbow\"]")
    );
    for m in ["demo_mapping.json", "demo_mapping_thesis.json"] {
        ok(&cli(&[&"check-mapping", &crate_dir().join("demo").join(m), &"--demo-bones"]));
    }
}

#[test]
fn addon_zip_has_one_top_level_folder() {
    let d = work("zip");
    let z = d.join("mocap_live.zip");
    ok(&cli(&[&"addon-zip", &"-o", &z]));
    // Listed by Python's zipfile (an independent reader).
    let o = run(Command::new("python3")
        .arg("-c")
        .arg("import sys,zipfile; z=zipfile.ZipFile(sys.argv[1]); assert z.testzip() is None; print('\\n'.join(z.namelist()))")
        .arg(&z));
    ok(&o);
    let names = String::from_utf8_lossy(&o.stdout);
    assert!(names.lines().all(|l| l.starts_with("mocap_live/")), "{names}");
    for f in ["__init__.py", "blender_manifest.toml", "open_mocap/__init__.py", "open_mocap/wire.py", "demo_mapping.json"] {
        assert!(names.contains(&format!("mocap_live/{f}")), "{f}");
    }
}

#[test]
fn addon_decoder_is_the_python_package_and_matches_golden_vectors() {
    let d = work("zip-decoder");
    let z = d.join("mocap_live.zip");
    ok(&cli(&[&"addon-zip", &"-o", &z]));
    let addons = d.join("addons");
    ok(&run(Command::new("python3").args(["-m", "zipfile", "-e"]).arg(&z).arg(&addons)));
    // One implementation: the zip's files are python/open_mocap's, byte for byte.
    for f in ["__init__.py", "wire.py"] {
        let ours = std::fs::read(workspace().join("python/open_mocap").join(f)).unwrap();
        let zipped = std::fs::read(addons.join("mocap_live/open_mocap").join(f)).unwrap();
        assert!(ours == zipped, "mocap_live/open_mocap/{f} differs from python/open_mocap/{f}");
    }
    let py = bpy().cloned().unwrap_or_else(|| PathBuf::from("python3"));
    ok(&python(&py, &py_dir().join("test_addon_decoder.py"), &[&workspace(), &addons]));
}

// ---- real Blender -------------------------------------------------------------------------------

#[test]
fn bvh_import_matches_forward_kinematics() {
    let py = need_bpy!("bvh_import_matches_forward_kinematics");
    let d = work("bvh");
    let n = 40;
    let f = fixture(&d, n, 60.0);
    let bvh = d.join("motion.bvh");
    ok(&cli(&[&"bvh", &f.csv, &"-o", &bvh]));
    // Expected: our forward kinematics of the rotations as written in the CSV, in Blender axes
    // (body x forward → −Y, y left → +X, z up → +Z).
    let body = Body::table1();
    let motion = mocap_export::Motion::load(&f.csv).unwrap();
    let mut order = Vec::new();
    fn dfs(b: &Body, i: usize, o: &mut Vec<usize>) {
        o.push(i);
        for c in b.children(i) {
            dfs(b, c, o);
        }
    }
    dfs(&body, 0, &mut order);
    let to_blender = |p: nalgebra::Vector3<f64>| [p.y, -p.x, p.z];
    let mut heads = Vec::new();
    let mut ends: BTreeMap<String, Vec<[f64; 3]>> = BTreeMap::new();
    for k in 0..n {
        let rel: Vec<Rot> = body.nodes().iter().map(|nd| motion.track(&nd.id).unwrap().q[k]).collect();
        let (p, e) = mocap_export::bvh::forward_kinematics(&body, &rel);
        heads.push(order.iter().map(|&i| to_blender(p[i])).collect::<Vec<_>>());
        for &i in &order {
            if body.children(i).is_empty() {
                ends.entry(body.nodes()[i].segment.clone()).or_default().push(to_blender(e[i]));
            }
        }
    }
    let names: Vec<&str> = order.iter().map(|&i| body.nodes()[i].segment.as_str()).collect();
    let exp = d.join("expected.json");
    std::fs::write(&exp, json!({ "names": names, "heads": heads, "ends": ends }).to_string()).unwrap();
    ok(&python(py, &py_dir().join("check_bvh.py"), &[&bvh, &exp]));
}

fn keyed_demo(test: &str, mapping: &str) {
    let py = match bpy() {
        Some(p) => p,
        None => return eprintln!("SKIP {test}: no Python with bpy (set MOCAP_BPY_PYTHON or create .venv-bpy)"),
    };
    let rig = demo_rig(py);
    let d = work(test);
    let f = fixture(&d, 121, 60.0);
    let map = crate_dir().join("demo").join(mapping);
    let script = d.join("anim.py");
    ok(&cli(&[&"blender", &f.csv, &"--mapping", &map, &"-o", &script, &"--demo-bones"]));
    let keyed = d.join("keyed.blend");
    let o = python(py, &script, &[&rig, &"--save", &keyed]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("mocap: keyed 12 bone(s) of 'DemoRig', 1452 keys, frames 0..120 at 60 fps"));
    ok(&python(py, &py_dir().join("check_keys.py"), &[&keyed, &f.json, &map]));
}

/// Native mapping: keys equal the expected bone rotations; the yaw through 180° and the hip's pitch
/// through 90° (gimbal) come out continuous.
#[test]
fn script_keys_demo_rig_native_mapping() {
    keyed_demo("keys-native", "demo_mapping.json");
}

/// Thesis mapping from the raw angle columns: the 350° yaw jump and the gimbal flip in the CSV are gone
/// after the Euler filter, and every key still has the rotation the columns describe.
#[test]
fn script_keys_demo_rig_thesis_mapping_euler_filter() {
    keyed_demo("keys-thesis", "demo_mapping_thesis.json");
}

#[test]
fn script_lists_missing_bones() {
    let py = need_bpy!("script_lists_missing_bones");
    let rig = demo_rig(py);
    let d = work("missing");
    let f = fixture(&d, 5, 60.0);
    let map = d.join("map.json");
    std::fs::write(
        &map,
        r#"{ "format": "mocap-export-mapping/1", "nodes": {
        "N0_0": { "bone": "mixamorig:Hips" }, "N1_0": { "bone": "mixamorig:RightUpperArm" }, "N5_1": { "bone": "Skull" } } }"#,
    )
    .unwrap();
    let script = d.join("anim.py");
    ok(&cli(&[&"blender", &f.csv, &"--mapping", &map, &"-o", &script]));
    let o = python(py, &script, &[&rig]);
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("lacks 2 mapped bone(s), not keyed: mixamorig:RightUpperArm, Skull") && !err.contains("Traceback"), "{err}");
    let o = python(py, &script, &[&rig, &"--strict"]);
    assert_eq!(o.status.code(), Some(3));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("Traceback"));
}

#[test]
fn workbench_render_writes_a_png() {
    let py = need_bpy!("workbench_render_writes_a_png");
    let rig = demo_rig(py);
    let d = work("render");
    let f = fixture(&d, 61, 60.0);
    let png = d.join("pose.png");
    let script = d.join("anim.py");
    let map = crate_dir().join("demo/demo_mapping.json");
    ok(&blender_script_with_render(&f.csv, &map, &script, &png));
    ok(&python(py, &script, &[&rig]));
    let b = std::fs::read(&png).expect("png written");
    assert!(b.len() > 5000 && b.starts_with(b"\x89PNG\r\n\x1a\n"), "{} bytes", b.len());
    let (w, h) = (u32::from_be_bytes(b[16..20].try_into().unwrap()), u32::from_be_bytes(b[20..24].try_into().unwrap()));
    assert_eq!((w, h), (480, 600));
}

/// Extracts the add-on zip into `dir/addons` with `py -m zipfile`, as a user's Blender would.
fn extract_addon(py: &Path, zip: &Path, dir: &Path) -> PathBuf {
    let addons = dir.join("addons");
    ok(&run(Command::new(py).arg("-m").arg("zipfile").arg("-e").arg(zip).arg(&addons)));
    addons
}

type Lines = std::io::Lines<BufReader<std::process::ChildStdout>>;

/// `tests/py/publisher.py` under `py`, publishing the frames of `json` as rig `rig` on a free
/// loopback port; returns once it says LISTENING, with its remaining stdout and the endpoint.
fn start_publisher(py: &Path, rig: &str, json: &Path, addons: &Path) -> (std::process::Child, Lines, String) {
    let endpoint = format!("tcp/127.0.0.1:{}", mocap_tests::unused_port());
    let mut publisher = sandbox(
        Command::new("timeout").arg("120").arg(py).arg(py_dir().join("publisher.py")).arg(&endpoint).arg(rig).arg(json).arg(addons),
    )
    .stdout(Stdio::piped())
    .spawn()
    .unwrap();
    let mut lines = BufReader::new(publisher.stdout.take().unwrap()).lines();
    assert_eq!(lines.next().unwrap().unwrap(), "LISTENING");
    (publisher, lines, endpoint)
}

#[test]
fn addon_receives_live_frames() {
    let py = need_bpy!("addon_receives_live_frames");
    if !imports(py, "zenoh") {
        eprintln!("SKIP addon_receives_live_frames: {} cannot import zenoh (pip install eclipse-zenoh==1.10.2)", py.display());
        return;
    }
    let rig = demo_rig(py);
    let d = work("addon");
    let f = fixture(&d, 30, 60.0);
    // Install the add-on from its zip, as a user would.
    let z = d.join("mocap_live.zip");
    ok(&cli(&[&"addon-zip", &"-o", &z]));
    let addons = extract_addon(py, &z, &d);
    let (mut publisher, lines, endpoint) = start_publisher(py, "testrig", &f.json, &addons);
    let o = python(py, &py_dir().join("addon_live.py"), &[&addons, &rig, &endpoint, &"testrig", &f.json]);
    let rest: Vec<String> = lines.map_while(Result::ok).collect();
    let status = publisher.wait().unwrap();
    eprintln!("publisher: {rest:?} {status:?}");
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("OK"));
}

#[test]
fn addon_zip_installs_as_addon_and_extension() {
    let py = need_bpy!("addon_zip_installs_as_addon_and_extension");
    let d = work("install");
    let z = d.join("mocap_live.zip");
    ok(&cli(&[&"addon-zip", &"-o", &z]));
    let o = python(py, &py_dir().join("install_addon.py"), &[&z]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("OK installed and enabled as: legacy add-on, extension"));
}

// ---- the blender binary (e.g. Debian's 3.4), only when MOCAP_BLENDER names one ------------------

fn blender_bin(blend: Option<&Path>, script: &Path, args: &[&dyn AsRef<std::ffi::OsStr>]) -> Output {
    let exe = std::env::var_os("MOCAP_BLENDER").expect("MOCAP_BLENDER");
    let mut c = Command::new("timeout");
    c.arg("300").arg(exe).arg("-b");
    if let Some(b) = blend {
        c.arg(b);
    }
    c.arg("--python-exit-code").arg("1").arg("--python").arg(script).arg("--");
    for a in args {
        c.arg(a);
    }
    run(&mut c)
}

/// The same checks through `blender -b scene.blend --python anim.py` (the documented way), and the
/// add-on installed from its zip, with the binary in `MOCAP_BLENDER` (CI: Debian's blender 3.4).
/// Debian's 3.4 BVH importer is broken on Python 3.11, so the BVH check stays with bpy.
#[test]
fn blender_binary_script_render_and_addon() {
    if std::env::var_os("MOCAP_BLENDER").is_none() {
        return eprintln!("SKIP blender_binary_script_render_and_addon: MOCAP_BLENDER (a blender executable) not set");
    }
    let d = work("binary");
    ok(&cli(&[&"demo-rig", &"-o", &d]));
    let rig = d.join("rig.blend");
    ok(&blender_bin(None, &d.join("make_demo_rig.py"), &[&rig]));
    let f = fixture(&d, 121, 60.0);
    for m in ["demo_mapping.json", "demo_mapping_thesis.json"] {
        let map = crate_dir().join("demo").join(m);
        let script = d.join("anim.py");
        let png = d.join("pose.png");
        ok(&blender_script_with_render(&f.csv, &map, &script, &png));
        let keyed = d.join("keyed.blend");
        ok(&blender_bin(Some(&rig), &script, &[&"--save", &keyed]));
        assert!(std::fs::read(&png).unwrap().starts_with(b"\x89PNG"));
        ok(&blender_bin(None, &py_dir().join("check_keys.py"), &[&keyed, &f.json, &map]));
    }
    let z = d.join("mocap_live.zip");
    ok(&cli(&[&"addon-zip", &"-o", &z]));
    ok(&blender_bin(None, &py_dir().join("install_addon.py"), &[&z]));
    // Live frames, if that Blender's Python can import zenoh.
    let probe = blender_bin(None, &py_dir().join("probe_zenoh.py"), &[]);
    if !probe.status.success() {
        return eprintln!("SKIP live part: the blender binary's Python cannot import zenoh (set PYTHONPATH to a folder holding it)");
    }
    let addons = extract_addon(Path::new("python3"), &z, &d);
    let pub_py = bpy().cloned().unwrap_or_else(|| PathBuf::from("python3"));
    let (mut publisher, _lines, endpoint) = start_publisher(&pub_py, "binrig", &f.json, &addons);
    let o = blender_bin(None, &py_dir().join("addon_live.py"), &[&addons, &rig, &endpoint, &"binrig", &f.json]);
    let _ = publisher.wait();
    ok(&o);
}

/// A Python with PyPI's `bvh` reader: $MOCAP_REF_PYTHON (deploy/install-test-deps.sh makes one).
fn bvh_reader_python() -> Option<PathBuf> {
    let p = PathBuf::from(std::env::var_os("MOCAP_REF_PYTHON")?);
    imports(&p, "bvh").then_some(p)
}

#[test]
fn another_bvh_reader_agrees() {
    let Some(py) = bvh_reader_python() else {
        eprintln!("SKIP another_bvh_reader_agrees: set MOCAP_REF_PYTHON to a Python with `bvh` (pip install bvh==0.3)");
        return;
    };
    let d = work("bvh-reader");
    let n = 40;
    let f = fixture(&d, n, 60.0);
    let out = d.join("out.bvh");
    ok(&cli(&[&"bvh", &f.csv, &"-o", &out, &"--fps", &"60", &"--joint-names", &"nodes"]));
    let o = python(&py, &py_dir().join("read_bvh_pypi.py"), &[&out]);
    ok(&o);
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["frames"].as_u64(), Some(n as u64), "the reader sees every frame");
    assert!((r["frame_time"].as_f64().unwrap() - 1.0 / 60.0).abs() < 1e-9);
    let body = Body::table1();
    // Our body frame (x forward, y left, z up) in BVH axes: X = left, Y = up, Z = forward.
    let m = nalgebra::Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0);
    let axis = |c: &str| match c {
        "Xrotation" => nalgebra::Vector3::x_axis(),
        "Yrotation" => nalgebra::Vector3::y_axis(),
        _ => nalgebra::Vector3::z_axis(),
    };
    let mut worst: f64 = 0.0;
    let joints = r["joints"].as_array().unwrap();
    for node in body.nodes() {
        let j = joints.iter().find(|j| j["name"] == node.id.as_str()).unwrap_or_else(|| panic!("{} missing", node.id));
        let ch: Vec<&str> = j["channels"].as_array().unwrap().iter().map(|c| c.as_str().unwrap()).collect();
        let rot_ch: Vec<(usize, &str)> = ch.iter().enumerate().filter(|(_, c)| c.ends_with("rotation")).map(|(i, c)| (i, *c)).collect();
        assert_eq!(rot_ch.iter().map(|(_, c)| *c).collect::<Vec<_>>(), ["Zrotation", "Xrotation", "Yrotation"], "{}", node.id);
        for k in 0..n {
            let vals = &j["values"][k];
            // R = R_first · R_second · R_third, in the channel order the file declares.
            let mut rr = nalgebra::UnitQuaternion::identity();
            for (i, c) in &rot_ch {
                rr *= nalgebra::UnitQuaternion::from_axis_angle(&axis(c), vals[*i].as_f64().unwrap().to_radians());
            }
            let want_body = motion(k, n)[node.id.as_str()].to_rotation_matrix().into_inner();
            let want = m * want_body * m.transpose();
            let got = rr.to_rotation_matrix().into_inner();
            let err = nalgebra::Rotation3::from_matrix_unchecked(got.transpose() * want).angle().to_degrees();
            worst = worst.max(err);
        }
    }
    // The CSV carries 7-decimal quaternions and the BVH 6-decimal angles.
    assert!(worst < 0.01, "PyPI bvh reads rotations {worst:.5}° away from ours");
    eprintln!("another_bvh_reader_agrees: {} joints × {n} frames, worst {worst:.6}°", joints.len());
}
