//! Export time for one hour of the 12-node body at 60 fps (216 000 frames, 2.59 M CSV rows): reading
//! the CSV plus writing BVH, and reading plus writing the Blender script. Median of several runs.
//!
//! `CARGO_TARGET_DIR=/work/target-export cargo bench -p mocap-export --bench export [-- RUNS]`

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use mocap_body::rotation::{from_euler_zyx, to_euler_zyx, EulerZyx};
use mocap_body::Body;
use mocap_export::{blender, bvh, Mapping, Motion};

fn synth(path: &Path, seconds: f64, fps: f64) {
    let body = Body::table1();
    let mut w = std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path).unwrap());
    writeln!(w, "{}", mocap_export::motion::HEADER).unwrap();
    let n = (seconds * fps) as usize;
    for k in 0..n {
        let t = k as f64 * 1000.0 / fps;
        for (i, node) in body.nodes().iter().enumerate() {
            let s = t / 1000.0 + i as f64;
            let q = from_euler_zyx(EulerZyx { yaw: 40.0 * (0.3 * s).sin(), pitch: 20.0 * (0.7 * s).sin(), roll: 30.0 * (0.5 * s).cos() });
            let e = to_euler_zyx(&q);
            writeln!(
                w,
                "{t:.3},{},{},{:.7},{:.7},{:.7},{:.7},{:.4},{:.4},{:.4}",
                node.id,
                node.parent.as_deref().unwrap_or(""),
                q.w,
                q.i,
                q.j,
                q.k,
                e.yaw,
                e.pitch,
                e.roll
            )
            .unwrap();
        }
    }
}

fn median(mut v: Vec<Duration>) -> Duration {
    v.sort();
    v[v.len() / 2]
}

fn main() {
    let runs: usize = std::env::args().skip(1).find_map(|a| a.parse().ok()).unwrap_or(5);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("export-bench");
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("hour.csv");
    let t = Instant::now();
    synth(&csv, 3600.0, 60.0);
    let size = std::fs::metadata(&csv).unwrap().len();
    println!("input: 1 h at 60 fps, 12 nodes, {:.0} MB CSV (synthesised in {:.1} s)", size as f64 / 1e6, t.elapsed().as_secs_f64());
    let body = Body::table1();
    let mapping = Mapping::parse(mocap_export::demo::NATIVE_MAPPING, "demo", &body).unwrap();
    let thesis = Mapping::parse(mocap_export::demo::THESIS_MAPPING, "demo", &body).unwrap();

    let mut read = Vec::new();
    let mut bvh_w = Vec::new();
    let mut py_w = Vec::new();
    let mut py_thesis = Vec::new();
    let (mut bvh_size, mut py_size) = (0, 0);
    for _ in 0..runs {
        let t = Instant::now();
        let m = Motion::load(&csv).unwrap();
        read.push(t.elapsed());
        let out = dir.join("hour.bvh");
        let t = Instant::now();
        bvh::write_bvh(&body, &m, &bvh::BvhOptions::default(), std::fs::File::create(&out).unwrap()).unwrap();
        bvh_w.push(t.elapsed());
        bvh_size = std::fs::metadata(&out).unwrap().len();
        let out = dir.join("hour.py");
        let t = Instant::now();
        blender::write_script(&m, &mapping, &blender::BlenderOptions::default(), std::fs::File::create(&out).unwrap()).unwrap();
        py_w.push(t.elapsed());
        py_size = std::fs::metadata(&out).unwrap().len();
        let t = Instant::now();
        blender::write_script(&m, &thesis, &blender::BlenderOptions::default(), std::fs::File::create(dir.join("hour_thesis.py")).unwrap())
            .unwrap();
        py_thesis.push(t.elapsed());
    }
    let (r, b, p, pt) = (median(read), median(bvh_w), median(py_w), median(py_thesis));
    println!("median of {runs} runs:");
    println!("  read CSV                      {:7.3} s", r.as_secs_f64());
    println!(
        "  write BVH                     {:7.3} s  ({:.0} MB)   read+write {:.3} s",
        b.as_secs_f64(),
        bvh_size as f64 / 1e6,
        (r + b).as_secs_f64()
    );
    println!(
        "  write Blender script (native) {:7.3} s  ({:.0} MB)   read+write {:.3} s",
        p.as_secs_f64(),
        py_size as f64 / 1e6,
        (r + p).as_secs_f64()
    );
    println!("  write Blender script (thesis) {:7.3} s               read+write {:.3} s", pt.as_secs_f64(), (r + pt).as_secs_f64());
}
