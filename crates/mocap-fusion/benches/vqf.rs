//! Measurements (not timed tests): `cargo bench -p mocap-fusion --bench vqf -- MODE`.
//!
//! * `update` (default): the cost of one online update, ns, median of 21 runs of 200 000
//!   updates over a synthetic 200 Hz recording (MPU-9250-like noise, motion with pauses):
//!   VQF 9D through [`Vqf`] as the bridge calls it (with Δt, periods tracked), VQF 9D with the
//!   nominal period, VQF 6D, vqf-rs called directly (the wrapper's guards cost the difference),
//!   and Madgwick MARG (f64) for comparison.
//! * `offline`: offline VQF throughput on one hour at 200 Hz (720 000 rows, 9D), median of 5.
//! * `accuracy [SVG]`: the BROAD table (x-io Madgwick β 0.12 as BROAD runs it, VQF, VQF offline;
//!   RMSE against the optical truth over the movement phase) and, with a path, the bar chart of
//!   it as SVG (docs/img/broad-accuracy.svg in the repository). Needs ../shared/data/broad or
//!   $BROAD_DIR.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use mocap_fusion::metrics::rmse_deg;
use mocap_fusion::{
    fuse, fuse_vqf, offline_vqf_fixed, read_columns, FuseOptions, ImuSynth, InitOrientation, Madgwick, MagInput, Mode, Quat, SamplePeriods,
    SynthConfig, Vec3, Vqf, VqfOptions,
};

type Rec = (Vec<Vec3<f64>>, Vec<Vec3<f64>>, Vec<Vec3<f64>>);

fn recording(n: usize, hz: f64) -> Rec {
    let mut syn = ImuSynth::new(SynthConfig::mpu9250(), 11);
    let truth = |t: f64| {
        let s = if (t % 12.0) < 8.0 { t } else { 8.0 * (t / 12.0).floor() + 8.0 };
        Quat::from_axis_angle([0.0, 0.0, 1.0], 1.5 * (0.3 * s).sin()) * Quat::from_axis_angle([0.0, 1.0, 0.0], 0.8 * (0.5 * s).sin())
    };
    let dt = 1.0 / hz;
    let (mut g, mut a, mut m) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    let mut q_prev = truth(0.0);
    for i in 1..=n {
        let q = truth(i as f64 * dt);
        let s = syn.sample(q_prev, q, dt);
        g.push(s.gyr);
        a.push(s.acc);
        m.push(s.mag);
        q_prev = q;
    }
    (g, a, m)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// ns per call of `step(i)` for i in 0..n, median over `runs` runs (after one warm-up run).
fn ns_per(runs: usize, n: usize, mut step: impl FnMut(usize)) -> (f64, f64, f64) {
    step(0);
    let mut v = Vec::with_capacity(runs);
    for _ in 0..=runs {
        let t = Instant::now();
        for i in 0..n {
            step(i);
        }
        v.push(t.elapsed().as_secs_f64() * 1e9 / n as f64);
    }
    v.remove(0);
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(0.0, f64::max);
    (median(v), lo, hi)
}

fn update_bench() {
    const N: usize = 200_000;
    const RUNS: usize = 21;
    let hz = 200.0;
    let (g, a, m) = recording(20_000, hz);
    let k = g.len();
    let ts = 1.0 / hz;
    let mut rows = Vec::new();

    let mut f = Vqf::new(SamplePeriods::uniform(ts)).unwrap();
    rows.push((
        "VQF 9D, Vqf::update with Δt (periods tracked) — the bridge's call",
        ns_per(RUNS, N, |i| {
            let j = i % k;
            black_box(f.update(g[j], a[j], MagInput::Fresh(m[j]), Some(ts * 1.0001)));
            black_box(f.quaternion());
        }),
    ));
    let mut f = Vqf::new(SamplePeriods::uniform(ts)).unwrap();
    rows.push((
        "VQF 9D, Vqf::update, nominal period",
        ns_per(RUNS, N, |i| {
            let j = i % k;
            black_box(f.update(g[j], a[j], MagInput::Fresh(m[j]), None));
            black_box(f.quaternion());
        }),
    ));
    let mut f = Vqf::new(SamplePeriods::uniform(ts)).unwrap();
    rows.push((
        "VQF 9D, magnetometer on every other sample (AK8963 at 100 Hz)",
        ns_per(RUNS, N, |i| {
            let j = i % k;
            let mag = if i % 2 == 0 { MagInput::Fresh(m[j]) } else { MagInput::None };
            black_box(f.update(g[j], a[j], mag, Some(ts)));
            black_box(f.quaternion());
        }),
    ));
    let mut f = Vqf::new(SamplePeriods::uniform(ts)).unwrap();
    rows.push((
        "VQF 6D, Vqf::update",
        ns_per(RUNS, N, |i| {
            let j = i % k;
            black_box(f.update(g[j], a[j], MagInput::None, None));
            black_box(f.quaternion());
        }),
    ));
    let mut raw = vqf_rs::VQF::new(ts, None, None, None);
    rows.push((
        "VQF 9D, vqf_rs::VQF::update directly (no guards, ENU)",
        ns_per(RUNS, N, |i| {
            let j = i % k;
            raw.update(g[j], a[j], Some(m[j]));
            black_box(raw.quat_9d());
        }),
    ));
    let mut mw = Madgwick::<f64>::new(0.1, Mode::Paper);
    rows.push((
        "Madgwick MARG, f64 (comparison)",
        ns_per(RUNS, N, |i| {
            let j = i % k;
            black_box(mw.update(g[j], a[j], Some(m[j]), ts));
        }),
    ));
    println!("| update (median of {RUNS} runs of {N}) | ns per update (median) | min–max |");
    println!("|---|---|---|");
    for (name, (med, lo, hi)) in rows {
        println!("| {name} | **{med:.0}** | {lo:.0}–{hi:.0} |");
    }
}

fn offline_bench() {
    let hz = 200.0;
    let n = 720_000;
    let (g, a, m) = recording(n, hz);
    let opts = VqfOptions::new(hz);
    let mut online = Vec::new();
    let mut offline = Vec::new();
    for _ in 0..5 {
        let t = Instant::now();
        black_box(fuse_vqf(&g, &a, Some(&m), &opts).unwrap());
        online.push(t.elapsed().as_secs_f64());
        let t = Instant::now();
        black_box(offline_vqf_fixed(&g, &a, Some(&m), &opts).unwrap());
        offline.push(t.elapsed().as_secs_f64());
    }
    let (on, off) = (median(online), median(offline));
    println!("one hour at 200 Hz, 9D ({n} rows), median of 5:");
    println!("  online  fuse_vqf           {:.3} s = {:.2} M rows/s", on, n as f64 / on / 1e6);
    println!("  offline offline_vqf_fixed  {:.3} s = {:.2} M rows/s ({:.1}× the online run)", off, n as f64 / off / 1e6, off / on);
}

fn accuracy(svg: Option<PathBuf>) {
    let Some(dir) = mocap_fusion::broad_dir() else {
        eprintln!("accuracy: BROAD data not found (set BROAD_DIR or provide ../shared/data/broad)");
        std::process::exit(2);
    };
    let mut trials: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| {
            let n = e.ok()?.file_name().into_string().ok()?;
            n.strip_suffix(".csv.gz").map(str::to_string)
        })
        .collect();
    trials.sort();
    let rate = 2000.0 / 7.0;
    let names = [
        "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z", "mag_x", "mag_y", "mag_z", "opt_qw", "opt_qx", "opt_qy", "opt_qz", "movement",
    ];
    let enu = |q: &[[f64; 4]]| -> Vec<[f64; 4]> { q.iter().map(|q| Quat::from(*q).nwu_to_enu().to_array()).collect() };
    println!("| trial | Madgwick (x-io, β 0.12) | VQF | VQF offline |");
    println!("|---|---|---|---|");
    let mut rows = Vec::new();
    for t in &trials {
        let c = read_columns(dir.join(format!("{t}.csv.gz")), &names).unwrap();
        let n = c[0].len();
        let v3 = |k: usize| -> Vec<[f64; 3]> { (0..n).map(|i| [c[k][i], c[k + 1][i], c[k + 2][i]]).collect() };
        let (g, a, m) = (v3(0), v3(3), v3(6));
        let truth: Vec<[f64; 4]> = (0..n).map(|i| [c[9][i], c[10][i], c[11][i], c[12][i]]).collect();
        let mv: Vec<bool> = c[13].iter().map(|v| *v == 1.0).collect();
        let mopts = FuseOptions::new(rate, 0.12).xio().init(InitOrientation::BroadAccMag);
        let e_m = rmse_deg(&enu(&fuse(&g, &a, Some(&m), &mopts).unwrap()), &truth, Some(&mv));
        let vo = VqfOptions::new(rate);
        let e_v = rmse_deg(&enu(&fuse_vqf(&g, &a, Some(&m), &vo).unwrap().quat), &truth, Some(&mv));
        let e_o = rmse_deg(&enu(&offline_vqf_fixed(&g, &a, Some(&m), &vo).unwrap().quat), &truth, Some(&mv));
        println!("| {t} | {:.2} | {:.2} | {:.2} |", e_m.total_deg, e_v.total_deg, e_o.total_deg);
        rows.push((t.clone(), [e_m.total_deg, e_v.total_deg, e_o.total_deg]));
    }
    let k = rows.len() as f64;
    let mean = [0, 1, 2].map(|j| rows.iter().map(|r| r.1[j]).sum::<f64>() / k);
    println!("| **mean of {}** | **{:.2}** | **{:.2}** | **{:.2}** |", rows.len(), mean[0], mean[1], mean[2]);
    if let Some(path) = svg {
        rows.push(("mean".to_string(), mean));
        std::fs::write(&path, bar_chart(&rows)).unwrap();
        eprintln!("wrote {}", path.display());
    }
}

/// A grouped bar chart: one group per trial, one bar per filter.
fn bar_chart(rows: &[(String, [f64; 3])]) -> String {
    let labels = ["Madgwick (x-io, β 0.12)", "VQF (online)", "VQF offline"];
    let colours = ["#c0504d", "#4f81bd", "#9bbb59"];
    let (w, h) = (960.0, 470.0);
    let (left, right, top, bottom) = (96.0, 12.0, 48.0, 170.0);
    let ymax = rows.iter().flat_map(|r| r.1).fold(0.0f64, f64::max).ceil().max(1.0);
    let plot_w = w - left - right;
    let plot_h = h - top - bottom;
    let group = plot_w / rows.len() as f64;
    let bar = group * 0.8 / 3.0;
    let y = |v: f64| top + plot_h * (1.0 - v / ymax);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" \
         font-family=\"sans-serif\" font-size=\"11\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{left}\" y=\"18\" font-size=\"14\">Orientation error against optical truth, BROAD (15 trials, \
         RMSE over the movement phase, °)</text>\n"
    );
    for (i, (l, c)) in labels.iter().zip(colours).enumerate() {
        let x = left + i as f64 * 220.0;
        s += &format!("<rect x=\"{x}\" y=\"28\" width=\"12\" height=\"12\" fill=\"{c}\"/><text x=\"{}\" y=\"38\">{l}</text>\n", x + 16.0);
    }
    let mut tick = 0.0;
    while tick <= ymax + 1e-9 {
        let yy = y(tick);
        s += &format!(
            "<line x1=\"{left}\" x2=\"{}\" y1=\"{yy:.1}\" y2=\"{yy:.1}\" stroke=\"#ddd\"/>\
             <text x=\"{}\" y=\"{:.1}\" text-anchor=\"end\">{tick:.0}</text>\n",
            w - right,
            left - 6.0,
            yy + 4.0
        );
        tick += if ymax > 8.0 { 2.0 } else { 1.0 };
    }
    for (gi, (name, vals)) in rows.iter().enumerate() {
        let x0 = left + gi as f64 * group + group * 0.1;
        for (j, v) in vals.iter().enumerate() {
            let x = x0 + j as f64 * bar;
            s += &format!(
                "<rect x=\"{x:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{:.1}\" fill=\"{}\"><title>{name}: {v:.2}°</title></rect>\n",
                y(*v),
                bar - 1.0,
                plot_h * v / ymax,
                colours[j]
            );
        }
        let cx = x0 + 1.5 * bar;
        let label = name.replacen("undisturbed_", "", 1).replacen("disturbed_", "disturbed: ", 1).replace('_', " ");
        let weight = if name == "mean" { "bold" } else { "normal" };
        s += &format!(
            "<text transform=\"translate({cx:.1},{:.1}) rotate(-50)\" text-anchor=\"end\" font-weight=\"{weight}\">{label}</text>\n",
            h - bottom + 14.0
        );
    }
    s += &format!(
        "<line x1=\"{left}\" x2=\"{}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"black\"/>\n</svg>\n",
        w - right,
        top + plot_h,
        top + plot_h
    );
    s
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    match args.first().map(String::as_str) {
        None | Some("update") => update_bench(),
        Some("offline") => offline_bench(),
        Some("accuracy") => accuracy(args.get(1).map(PathBuf::from)),
        Some(other) => {
            eprintln!("unknown mode {other:?}: update | offline | accuracy [SVG]");
            std::process::exit(2);
        }
    }
}
