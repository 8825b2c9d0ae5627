//! Numeric equivalence with scipy's gaussian_filter1d and numpy's rfft on the pinned vectors of
//! tests/ref (made by tests/ref/make_ref.py).

use mocap_process::smooth::{fft_filter, gaussian_angles, gaussian_filter1d, rfft};
use realfft::RealFftPlanner;
use serde_json::Value;

fn load(name: &str) -> Vec<Value> {
    let path = format!("{}/tests/ref/{name}", &*std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").into()));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let v: Value = serde_json::from_str(&text).unwrap();
    v["cases"].as_array().unwrap().clone()
}

fn vec(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

#[test]
fn gaussian_filter1d_equals_scipy() {
    let cases = load("gaussian.json");
    assert_eq!(cases.len(), 30);
    let mut worst = 0.0f64;
    for c in &cases {
        let (sigma, x, y) = (c["sigma"].as_f64().unwrap(), vec(&c["x"]), vec(&c["y"]));
        let d = max_diff(&gaussian_filter1d(&x, sigma), &y);
        assert!(d <= 1e-12, "n={} sigma={sigma}: {d:e}", x.len());
        worst = worst.max(d);
    }
    eprintln!("gaussian_filter1d vs scipy: worst |Δ| = {worst:e}");
}

#[test]
fn cartesian_gaussian_equals_scipy_within_1e9_degrees() {
    for c in load("cartesian.json") {
        let (sigma, deg, out) = (c["sigma"].as_f64().unwrap(), vec(&c["deg"]), vec(&c["out_deg"]));
        let got = gaussian_angles(&deg, sigma);
        // Compare as angles (±180 are the same).
        let d = got.iter().zip(&out).map(|(a, b)| ((a - b + 540.0).rem_euclid(360.0) - 180.0).abs()).fold(0.0, f64::max);
        assert!(d <= 1e-9, "sigma={sigma}: {d:e}");
    }
}

#[test]
fn rfft_and_fft_filter_equal_numpy() {
    let mut planner = RealFftPlanner::new();
    for c in load("fft.json") {
        let x = vec(&c["x"]);
        let (re, im) = (vec(&c["re"]), vec(&c["im"]));
        let spec = rfft(&x, &mut planner);
        let scale = x.len() as f64;
        let got_re: Vec<f64> = spec.iter().map(|z| z.re).collect();
        let got_im: Vec<f64> = spec.iter().map(|z| z.im).collect();
        assert!(max_diff(&got_re, &re) <= 1e-12 * scale, "n={}", x.len());
        assert!(max_diff(&got_im, &im) <= 1e-12 * scale, "n={}", x.len());
        let (t, k) = (c["threshold"].as_f64().unwrap(), c["keep"].as_f64().unwrap());
        let d = max_diff(&fft_filter(&x, t, k, &mut planner), &vec(&c["y"]));
        assert!(d <= 1e-12, "n={} threshold={t} keep={k}: {d:e}", x.len());
    }
}
