//! SVG figures a user would rather look at than read (like the thesis's figures 10–14): per node and
//! axis, the relative angle before (raw) and after processing over time; per node the amplitude
//! spectrum of each axis; the summary's rate per SOU. Plain SVG written by hand: no fonts, no
//! dependencies.

use std::fmt::Write as _;
use std::path::Path;

use realfft::RealFftPlanner;

use crate::clean::Cleaned;
use crate::pipeline::Processed;
use crate::smooth::amplitude_spectrum;
use crate::summary::summarize;

const W: f64 = 900.0;
const H: f64 = 360.0;
const L: f64 = 70.0; // left margin
const R: f64 = 20.0;
const T: f64 = 40.0;
const B: f64 = 50.0;

/// One line series of a chart.
pub struct Series<'a> {
    pub name: &'a str,
    pub color: &'a str,
    pub points: Vec<(f64, f64)>,
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// About five round tick values covering [lo, hi].
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].iter().map(|m| m * mag).find(|s| span / s <= 6.0).unwrap_or(10.0 * mag);
    let mut v = Vec::new();
    let mut x = (lo / step).ceil() * step;
    while x <= hi + step * 1e-9 {
        v.push(if x.abs() < step * 1e-9 { 0.0 } else { x });
        x += step;
    }
    v
}

/// Keeps at most ~2 points per pixel column (min and max of each column), so hour-long series stay small.
fn decimate(p: &[(f64, f64)], columns: usize) -> Vec<(f64, f64)> {
    if p.len() <= 2 * columns {
        return p.to_vec();
    }
    let per = p.len().div_ceil(columns);
    let mut out = Vec::with_capacity(2 * columns + 2);
    for c in p.chunks(per) {
        let (mut lo, mut hi) = (c[0], c[0]);
        for &q in c {
            if q.1 < lo.1 {
                lo = q;
            }
            if q.1 > hi.1 {
                hi = q;
            }
        }
        if lo.0 <= hi.0 {
            out.push(lo);
            out.push(hi);
        } else {
            out.push(hi);
            out.push(lo);
        }
    }
    out
}

/// A line chart as an SVG document.
pub fn line_chart(title: &str, xlabel: &str, ylabel: &str, series: &[Series]) -> String {
    let pts = || series.iter().flat_map(|s| s.points.iter()).filter(|p| p.0.is_finite() && p.1.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts() {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        (x0, x1, y0, y1) = (0.0, 1.0, 0.0, 1.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    if y1 - y0 < 1e-12 {
        y0 -= 1.0;
        y1 += 1.0;
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let sx = |x: f64| L + (x - x0) / (x1 - x0) * (W - L - R);
    let sy = |y: f64| H - B - (y - y0) / (y1 - y0) * (H - T - B);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">
<rect width="100%" height="100%" fill="white"/>
<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>
"#,
        W / 2.0,
        esc(title)
    );
    for t in ticks(x0, x1) {
        let x = sx(t);
        let _ = writeln!(
            s,
            r##"<line x1="{x:.1}" y1="{T}" x2="{x:.1}" y2="{}" stroke="#ddd"/><text x="{x:.1}" y="{}" text-anchor="middle">{}</text>"##,
            H - B,
            H - B + 16.0,
            fmt_tick(t)
        );
    }
    y_grid(&mut s, ticks(y0, y1), sy);
    let _ = writeln!(s, r##"<rect x="{L}" y="{T}" width="{}" height="{}" fill="none" stroke="#444"/>"##, W - L - R, H - T - B);
    let _ = writeln!(s, r#"<text x="{}" y="{}" text-anchor="middle">{}</text>"#, (L + W - R) / 2.0, H - 12.0, esc(xlabel));
    let _ = writeln!(
        s,
        r#"<text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"#,
        (T + H - B) / 2.0,
        (T + H - B) / 2.0,
        esc(ylabel)
    );
    for (k, ser) in series.iter().enumerate() {
        let p = decimate(&ser.points, (W - L - R) as usize);
        let mut d = String::with_capacity(p.len() * 14);
        for (i, &(x, y)) in p.iter().filter(|p| p.0.is_finite() && p.1.is_finite()).enumerate() {
            let _ = write!(d, "{}{:.1},{:.1}", if i == 0 { "M" } else { " L" }, sx(x), sy(y));
        }
        let _ = writeln!(s, r#"<path d="{d}" fill="none" stroke="{}" stroke-width="1.2"/>"#, ser.color);
        let ly = T + 14.0 + 16.0 * k as f64;
        let _ = writeln!(
            s,
            r#"<line x1="{}" y1="{ly}" x2="{}" y2="{ly}" stroke="{}" stroke-width="2"/><text x="{}" y="{}">{}</text>"#,
            W - R - 150.0,
            W - R - 130.0,
            ser.color,
            W - R - 125.0,
            ly + 4.0,
            esc(ser.name)
        );
    }
    s.push_str("</svg>\n");
    s
}

/// Horizontal grid lines with their labels at the left axis, one per tick.
fn y_grid(s: &mut String, ticks: Vec<f64>, sy: impl Fn(f64) -> f64) {
    for t in ticks {
        let y = sy(t);
        let _ = writeln!(
            s,
            r##"<line x1="{L}" y1="{y:.1}" x2="{}" y2="{y:.1}" stroke="#ddd"/><text x="{}" y="{:.1}" text-anchor="end">{}</text>"##,
            W - R,
            L - 6.0,
            y + 4.0,
            fmt_tick(t)
        );
    }
}

fn fmt_tick(v: f64) -> String {
    if v.abs() >= 1000.0 || v == v.round() {
        format!("{v:.0}")
    } else {
        let s = format!("{v:.3}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

/// A bar chart as an SVG document.
pub fn bar_chart(title: &str, ylabel: &str, bars: &[(String, f64)]) -> String {
    let series: Vec<(f64, f64)> = bars.iter().enumerate().map(|(i, b)| (i as f64, b.1)).collect();
    let ymax = series.iter().map(|p| p.1).filter(|v| v.is_finite()).fold(0.0, f64::max).max(1e-9) * 1.15;
    let sy = |y: f64| H - B - y / ymax * (H - T - B);
    let n = bars.len().max(1) as f64;
    let bw = (W - L - R) / n;
    let mut s = format!(
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" viewBox="0 0 {W} {H}" font-family="sans-serif" font-size="12">
<rect width="100%" height="100%" fill="white"/>
<text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>
"#,
        W / 2.0,
        esc(title)
    );
    y_grid(&mut s, ticks(0.0, ymax), sy);
    for (i, (name, v)) in bars.iter().enumerate() {
        let x = L + bw * i as f64 + bw * 0.15;
        let v = if v.is_finite() { *v } else { 0.0 };
        let _ = writeln!(
            s,
            r##"<rect x="{x:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="#4a7ab8"/><text x="{:.1}" y="{:.1}" text-anchor="middle">{v:.2}</text><text x="{:.1}" y="{}" text-anchor="middle">{}</text>"##,
            sy(v),
            bw * 0.7,
            H - B - sy(v),
            x + bw * 0.35,
            sy(v) - 4.0,
            x + bw * 0.35,
            H - B + 16.0,
            esc(name)
        );
    }
    let _ = writeln!(s, r##"<rect x="{L}" y="{T}" width="{}" height="{}" fill="none" stroke="#444"/>"##, W - L - R, H - T - B);
    let _ = writeln!(
        s,
        r#"<text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"#,
        (T + H - B) / 2.0,
        (T + H - B) / 2.0,
        esc(ylabel)
    );
    s.push_str("</svg>\n");
    s
}

const AXES: [&str; 3] = ["yaw", "pitch", "roll"];

/// Writes every figure and an index.html into `dir`; returns the number of SVG files.
/// Needs a [`Processed`] made with `keep_raw`.
pub fn plot_all(c: &Cleaned, p: &Processed, dir: &Path) -> std::io::Result<usize> {
    std::fs::create_dir_all(dir)?;
    let mut files = Vec::new();
    let mut write = |name: String, svg: String| -> std::io::Result<()> {
        std::fs::write(dir.join(&name), svg)?;
        files.push(name);
        Ok(())
    };
    let sum = summarize(c);
    let bars: Vec<(String, f64)> = sum.sous.iter().map(|s| (s.id.clone(), s.rate_hz())).collect();
    write("rates.svg".into(), bar_chart("Mean sample rate per SOU", "Hz", &bars))?;
    let mut planner = RealFftPlanner::<f64>::new();
    for n in &p.nodes {
        let Some((rt, re)) = &n.raw else { continue };
        for (k, axis) in AXES.iter().enumerate() {
            let raw =
                Series { name: "raw (relative)", color: "#d62728", points: rt.iter().zip(re).map(|(t, e)| (t / 1000.0, e[k])).collect() };
            let done = Series {
                name: "processed",
                color: "#2ca02c",
                points: n.t_ms.iter().zip(&n.euler).map(|(t, e)| (t / 1000.0, e[k])).collect(),
            };
            let title = format!("{} {} (relative to {})", n.id, axis, n.parent.as_deref().unwrap_or("world"));
            write(format!("{}_{axis}.svg", n.id), line_chart(&title, "time (s)", "degrees", &[raw, done]))?;
        }
        // Amplitude spectrum of each raw axis, frequencies from the node's mean sample interval.
        if rt.len() >= 4 {
            let dt = (rt[rt.len() - 1] - rt[0]) / 1000.0 / (rt.len() - 1) as f64;
            let colors = ["#1f77b4", "#ff7f0e", "#9467bd"];
            let series: Vec<Series> = (0..3)
                .map(|k| {
                    let x: Vec<f64> = re.iter().map(|e| e[k]).collect();
                    let a = amplitude_spectrum(&x, &mut planner);
                    let df = 1.0 / (dt * x.len() as f64);
                    Series {
                        name: AXES[k],
                        color: colors[k],
                        points: a.iter().enumerate().skip(1).map(|(i, v)| (i as f64 * df, *v)).collect(),
                    }
                })
                .collect();
            write(
                format!("{}_spectrum.svg", n.id),
                line_chart(&format!("{} amplitude spectrum (raw)", n.id), "frequency (Hz)", "amplitude (degrees)", &series),
            )?;
        }
    }
    let mut html = String::from("<!doctype html><meta charset=\"utf-8\"><title>mocap-process plots</title>\n");
    for f in &files {
        let _ = writeln!(html, "<p><img src=\"{f}\" alt=\"{f}\"></p>");
    }
    std::fs::write(dir.join("index.html"), html)?;
    Ok(files.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round() {
        assert_eq!(ticks(0.0, 10.0), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        assert!(ticks(-180.0, 180.0).contains(&0.0));
    }

    #[test]
    fn decimation_keeps_extremes() {
        let p: Vec<(f64, f64)> = (0..10_000).map(|i| (i as f64, if i == 5_000 { 99.0 } else { 0.0 })).collect();
        let d = decimate(&p, 100);
        assert!(d.len() <= 202 && d.iter().any(|q| q.1 == 99.0));
    }
}
