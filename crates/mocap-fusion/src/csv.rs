//! CSV input (`.csv`, and gzip'd `.csv.gz` with feature `csv`) and output for batch fusion (std).
//!
//! Input: a header line naming the columns, comma-separated, then one sample per line. The
//! columns the caller asks for may be in any order; other columns are ignored (but every line
//! must have as many fields as the header). Blank lines are skipped; `\r\n` is accepted; a
//! UTF-8 byte-order mark and surrounding spaces or double quotes around header names are
//! ignored. Numbers are parsed with Rust's `f64` parser (so `nan`, `inf` are accepted and are
//! then handled by the filter's input guards). Gzip is detected from the file's first bytes.

use std::fs::File;
use std::io::{self, BufRead, BufReader, Write};
use std::path::{Path, PathBuf};

use crate::batch::{fuse_with_stats, FuseError, FuseOptions, FuseStats};
use crate::quat::Vec3;

/// Gyro columns (rad/s).
pub const GYR_COLUMNS: [&str; 3] = ["gyr_x", "gyr_y", "gyr_z"];
/// Accelerometer columns (any unit).
pub const ACC_COLUMNS: [&str; 3] = ["acc_x", "acc_y", "acc_z"];
/// Magnetometer columns (any unit).
pub const MAG_COLUMNS: [&str; 3] = ["mag_x", "mag_y", "mag_z"];
/// Output header written by [`write_quaternions`].
pub const QUAT_HEADER: &str = "qw,qx,qy,qz";

/// A raw 9-axis log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ImuLog {
    pub gyr: Vec<Vec3<f64>>,
    pub acc: Vec<Vec3<f64>>,
    /// `None` when the file has no magnetometer columns (and they were optional).
    pub mag: Option<Vec<Vec3<f64>>>,
}

impl ImuLog {
    pub fn len(&self) -> usize {
        self.gyr.len()
    }

    pub fn is_empty(&self) -> bool {
        self.gyr.is_empty()
    }
}

/// Opens a file for line reading, transparently decompressing gzip.
pub fn open_text(path: &Path) -> Result<Box<dyn BufRead>, FuseError> {
    let io_err = |e| FuseError::Io { path: path.to_path_buf(), line: None, source: e };
    let file = File::open(path).map_err(io_err)?;
    let mut r = BufReader::with_capacity(1 << 16, file);
    let is_gz = {
        let head = r.fill_buf().map_err(io_err)?;
        head.len() >= 2 && head[0] == 0x1f && head[1] == 0x8b
    };
    if is_gz {
        gz_reader(r, path)
    } else {
        Ok(Box::new(r))
    }
}

#[cfg(feature = "csv")]
fn gz_reader(r: BufReader<File>, _path: &Path) -> Result<Box<dyn BufRead>, FuseError> {
    Ok(Box::new(BufReader::with_capacity(1 << 16, flate2::bufread::MultiGzDecoder::new(r))))
}

#[cfg(not(feature = "csv"))]
fn gz_reader(_r: BufReader<File>, path: &Path) -> Result<Box<dyn BufRead>, FuseError> {
    Err(FuseError::GzipUnsupported { path: path.to_path_buf() })
}

/// Reads the named columns of a CSV file, all required. Returns one vector per name, in the
/// order of `names`.
pub fn read_columns(path: impl AsRef<Path>, names: &[&str]) -> Result<Vec<Vec<f64>>, FuseError> {
    let path = path.as_ref();
    let required = vec![true; names.len()];
    let cols = read_table(open_text(path)?, path, names, &required)?;
    Ok(cols.into_iter().map(|c| c.expect("required column")).collect())
}

/// [`read_columns`] from any reader; `source` is only used in error messages.
pub fn read_columns_from<R: BufRead>(reader: R, source: impl AsRef<Path>, names: &[&str]) -> Result<Vec<Vec<f64>>, FuseError> {
    let required = vec![true; names.len()];
    let cols = read_table(reader, source.as_ref(), names, &required)?;
    Ok(cols.into_iter().map(|c| c.expect("required column")).collect())
}

/// Reads `gyr_*`, `acc_*` and `mag_*` columns. With `require_mag = false` the magnetometer
/// columns are read if all three are present and otherwise left out.
pub fn read_imu_csv(path: impl AsRef<Path>, require_mag: bool) -> Result<ImuLog, FuseError> {
    let path = path.as_ref();
    read_imu_from(open_text(path)?, path, require_mag)
}

/// [`read_imu_csv`] from any reader; `source` is only used in error messages.
pub fn read_imu_from<R: BufRead>(reader: R, source: impl AsRef<Path>, require_mag: bool) -> Result<ImuLog, FuseError> {
    let names: Vec<&str> = GYR_COLUMNS.iter().chain(&ACC_COLUMNS).chain(&MAG_COLUMNS).copied().collect();
    let required: Vec<bool> = (0..9).map(|i| i < 6 || require_mag).collect();
    let cols = read_table(reader, source.as_ref(), &names, &required)?;
    let triple = |k: usize| -> Option<Vec<Vec3<f64>>> {
        let (a, b, c) = (cols[k].as_ref()?, cols[k + 1].as_ref()?, cols[k + 2].as_ref()?);
        Some((0..a.len()).map(|i| [a[i], b[i], c[i]]).collect())
    };
    Ok(ImuLog { gyr: triple(0).expect("required"), acc: triple(3).expect("required"), mag: triple(6) })
}

fn clean_name(s: &str) -> &str {
    let s = s.trim_start_matches('\u{feff}').trim();
    let s = s.strip_prefix('"').and_then(|t| t.strip_suffix('"')).unwrap_or(s);
    s.trim()
}

fn read_table<R: BufRead>(mut reader: R, path: &Path, names: &[&str], required: &[bool]) -> Result<Vec<Option<Vec<f64>>>, FuseError> {
    let p = || PathBuf::from(path);
    let mut line = String::new();
    let mut lineno = 0usize;
    let read = |reader: &mut R, line: &mut String, lineno: usize| -> Result<usize, FuseError> {
        line.clear();
        reader.read_line(line).map_err(|e| FuseError::Io { path: p(), line: Some(lineno + 1), source: e })
    };
    // header
    loop {
        if read(&mut reader, &mut line, lineno)? == 0 {
            return Err(FuseError::Empty { path: p() });
        }
        lineno += 1;
        if !line.trim().is_empty() {
            break;
        }
    }
    let header: Vec<String> = line.trim_end_matches(['\n', '\r']).split(',').map(|s| clean_name(s).to_string()).collect();
    let mut index: Vec<Option<usize>> = Vec::with_capacity(names.len());
    for (k, name) in names.iter().enumerate() {
        let pos = header.iter().position(|h| h == name);
        if pos.is_none() && required[k] {
            return Err(FuseError::MissingColumn { path: p(), column: name.to_string(), header: header.clone() });
        }
        index.push(pos);
    }
    // Optional triples: all or nothing is the caller's business; here each is independent.
    let nfields = header.len();
    let mut cols: Vec<Option<Vec<f64>>> = index.iter().map(|i| i.map(|_| Vec::new())).collect();
    // field index -> list of output columns
    let mut wanted_at: Vec<Vec<usize>> = vec![Vec::new(); nfields];
    for (k, i) in index.iter().enumerate() {
        if let Some(i) = i {
            wanted_at[*i].push(k);
        }
    }
    loop {
        if read(&mut reader, &mut line, lineno)? == 0 {
            break;
        }
        lineno += 1;
        let text = line.trim_end_matches(['\n', '\r']);
        if text.trim().is_empty() {
            continue;
        }
        let mut found = 0usize;
        for (fi, field) in text.split(',').enumerate() {
            found += 1;
            if fi >= nfields {
                continue;
            }
            for &k in &wanted_at[fi] {
                let t = field.trim();
                let v: f64 = t.parse().map_err(|_| FuseError::BadNumber {
                    path: p(),
                    line: lineno,
                    column: names[k].to_string(),
                    field: fi + 1,
                    text: t.to_string(),
                })?;
                cols[k].as_mut().expect("wanted column").push(v);
            }
        }
        if found != nfields {
            return Err(FuseError::FieldCount { path: p(), line: lineno, expected: nfields, found });
        }
    }
    Ok(cols)
}

/// Reads a raw log and runs [`crate::fuse`] over it: one sensor → NWU quaternion `[w,x,y,z]`
/// per data row. Magnetometer columns are required unless `opts.imu_only`.
pub fn fuse_file(path: impl AsRef<Path>, opts: &FuseOptions) -> Result<Vec<[f64; 4]>, FuseError> {
    fuse_file_with_stats(path, opts).map(|(q, _)| q)
}

/// [`fuse_file`], also returning the update statistics.
pub fn fuse_file_with_stats(path: impl AsRef<Path>, opts: &FuseOptions) -> Result<(Vec<[f64; 4]>, FuseStats), FuseError> {
    let log = read_imu_csv(path, !opts.imu_only)?;
    fuse_with_stats(&log.gyr, &log.acc, log.mag.as_deref(), opts)
}

/// Writes `qw,qx,qy,qz` and one line per quaternion, each number in the shortest form that
/// reads back to the same `f64`.
pub fn write_quaternions<W: Write>(mut w: W, quats: &[[f64; 4]]) -> io::Result<()> {
    writeln!(w, "{QUAT_HEADER}")?;
    for q in quats {
        writeln!(w, "{},{},{},{}", q[0], q[1], q[2], q[3])?;
    }
    w.flush()
}

/// [`write_quaternions`] to a file (created or truncated).
pub fn write_quaternions_file(path: impl AsRef<Path>, quats: &[[f64; 4]]) -> Result<(), FuseError> {
    let path = path.as_ref();
    let io_err = |e| FuseError::Io { path: path.to_path_buf(), line: None, source: e };
    let f = File::create(path).map_err(io_err)?;
    write_quaternions(io::BufWriter::new(f), quats).map_err(io_err)
}

/// Reads a file written by [`write_quaternions`] (or any CSV with `qw,qx,qy,qz` columns).
pub fn read_quaternions(path: impl AsRef<Path>) -> Result<Vec<[f64; 4]>, FuseError> {
    let c = read_columns(path, &["qw", "qx", "qy", "qz"])?;
    Ok((0..c[0].len()).map(|i| [c[0][i], c[1][i], c[2][i], c[3][i]]).collect())
}

/// The BROAD benchmark data (D. Laidig et al., 2021; CC BY 4.0, not part of the repository) that
/// tests and benchmarks compare against: `$BROAD_DIR`, else `shared/data/broad` beside the
/// repository (searched upwards from the running package's directory, so any crate finds it).
/// `None` when it is not there: callers skip with a message.
pub fn broad_dir() -> Option<PathBuf> {
    let ok = |d: PathBuf| d.join("madgwick_reference.csv").is_file().then_some(d);
    if let Some(d) = std::env::var_os("BROAD_DIR") {
        return ok(PathBuf::from(d));
    }
    // As cargo sets it when it runs a test or bench, else as it was at compile time.
    let here = std::env::var_os("CARGO_MANIFEST_DIR").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")));
    here.ancestors().find_map(|a| ok(a.join("shared").join("data").join("broad")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir() -> PathBuf {
        let d = std::env::temp_dir().join(format!("mocap-fusion-csv-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    const GOOD: &str = "t,mag_z,acc_x,acc_y,acc_z,gyr_x,gyr_y,gyr_z,mag_x,mag_y,extra\n\
        0.0,-40,0,0,9.8,0,0,0.1,20,0,x\n\
        \n\
        0.01,-40,0,0,9.8,0,0,0.1,20,0,y\r\n";

    #[test]
    fn any_order_extra_columns_blank_lines_crlf() {
        let log = read_imu_from(GOOD.as_bytes(), "mem.csv", true).unwrap();
        assert_eq!(log.len(), 2);
        assert_eq!(log.gyr[1], [0.0, 0.0, 0.1]);
        assert_eq!(log.acc[0], [0.0, 0.0, 9.8]);
        assert_eq!(log.mag.as_ref().unwrap()[1], [20.0, 0.0, -40.0]);
    }

    #[test]
    fn optional_mag() {
        let txt = "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,1\n";
        let log = read_imu_from(txt.as_bytes(), "mem.csv", false).unwrap();
        assert!(log.mag.is_none());
        let e = read_imu_from(txt.as_bytes(), "mem.csv", true).unwrap_err();
        assert!(matches!(&e, FuseError::MissingColumn { column, .. } if column == "mag_x"), "{e}");
        let msg = e.to_string();
        assert!(msg.contains("mem.csv") && msg.contains("mag_x") && msg.contains("line 1"), "{msg}");
    }

    #[test]
    fn errors_name_file_line_column() {
        let txt = "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,1\n0,0,0,0,abc,1\n";
        let e = read_imu_from(txt.as_bytes(), "f.csv", false).unwrap_err();
        let msg = e.to_string();
        assert!(matches!(&e, FuseError::BadNumber { line: 3, field: 5, column, .. } if column == "acc_y"), "{msg}");
        assert!(msg.contains("f.csv") && msg.contains("line 3") && msg.contains("acc_y") && msg.contains("abc"), "{msg}");

        let txt = "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,1\n0,0,0,0,0\n";
        let e = read_imu_from(txt.as_bytes(), "f.csv", false).unwrap_err();
        assert!(matches!(e, FuseError::FieldCount { line: 3, expected: 6, found: 5, .. }), "{e}");
        let txt = "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,0,0,0,0,1,7\n";
        let e = read_imu_from(txt.as_bytes(), "f.csv", false).unwrap_err();
        assert!(matches!(e, FuseError::FieldCount { line: 2, expected: 6, found: 7, .. }), "{e}");

        let txt = "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z\n0,,0,0,0,1\n";
        let e = read_imu_from(txt.as_bytes(), "f.csv", false).unwrap_err();
        assert!(matches!(e, FuseError::BadNumber { line: 2, field: 2, .. }), "{e}");

        let e = read_imu_from("".as_bytes(), "f.csv", false).unwrap_err();
        assert!(matches!(e, FuseError::Empty { .. }), "{e}");

        let e = fuse_file("/nonexistent/x.csv", &FuseOptions::new(100.0, 0.1)).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/x.csv"), "{e}");
    }

    #[test]
    fn nan_fields_parse_and_are_guarded() {
        let txt = "gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z,mag_x,mag_y,mag_z\n\
                   0,0,0.1,0,0,9.8,20,0,-40\n\
                   nan,0,0.1,NaN,0,9.8,20,0,-40\n\
                   0,0,0.1,0,0,9.8,nan,0,-40\n";
        let log = read_imu_from(txt.as_bytes(), "f.csv", true).unwrap();
        assert!(log.gyr[1][0].is_nan() && log.acc[1][0].is_nan());
        let (q, st) = crate::fuse_with_stats(&log.gyr, &log.acc, log.mag.as_deref(), &FuseOptions::new(100.0, 0.1)).unwrap();
        assert!(q.iter().all(|q| q.iter().all(|v| v.is_finite())));
        assert_eq!(st.skipped_bad_gyro, 1);
        assert_eq!(st.imu, 1);
        assert_eq!(st.marg, 1);
    }

    #[cfg(not(feature = "csv"))]
    #[test]
    fn gzip_without_the_csv_feature_is_a_clear_error() {
        let d = tmpdir();
        let p = d.join("x.csv.gz");
        std::fs::write(&p, [0x1f, 0x8b, 8, 0, 0, 0]).unwrap();
        let e = fuse_file(&p, &FuseOptions::new(100.0, 0.1)).unwrap_err();
        assert!(matches!(e, FuseError::GzipUnsupported { .. }), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[cfg(feature = "csv")]
    #[test]
    fn gzip_and_plain_files_and_writer_roundtrip() {
        use crate::filter::Mode;
        use std::io::Write as _;
        let d = tmpdir();
        let plain = d.join("a.csv");
        std::fs::write(&plain, GOOD).unwrap();
        let gz = d.join("a.csv.gz");
        let mut enc = flate2::write::GzEncoder::new(File::create(&gz).unwrap(), flate2::Compression::default());
        enc.write_all(GOOD.as_bytes()).unwrap();
        enc.finish().unwrap();
        for mode in [Mode::Paper, Mode::Xio] {
            let mut o = FuseOptions::new(100.0, 0.1);
            o.mode = mode;
            let a = fuse_file(&plain, &o).unwrap();
            let b = fuse_file(&gz, &o).unwrap();
            assert_eq!(a, b);
            assert_eq!(a.len(), 2);
            let out = d.join("q.csv");
            write_quaternions_file(&out, &a).unwrap();
            let text = std::fs::read_to_string(&out).unwrap();
            assert!(text.starts_with("qw,qx,qy,qz\n"));
            assert_eq!(read_quaternions(&out).unwrap(), a);
        }
        // a corrupt gzip stream is an I/O error naming the file
        let bad = d.join("bad.csv.gz");
        let mut bytes = std::fs::read(&gz).unwrap();
        let n = bytes.len();
        for b in &mut bytes[10..n - 8] {
            *b ^= 0x5a;
        }
        std::fs::write(&bad, bytes).unwrap();
        let e = fuse_file(&bad, &FuseOptions::new(100.0, 0.1)).unwrap_err();
        assert!(e.to_string().contains("bad.csv.gz"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }
}
