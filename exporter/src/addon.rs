//! The live add-on's files, carried in the binary, and `addon-zip`: an archive with one top-level
//! folder `mocap_live/` (`__init__.py` with `bl_info`, `blender_manifest.toml`) that installs as a legacy
//! add-on on Blender 3.4+ and as an extension on 4.2+. The payload decoder is not the add-on's own:
//! the zip carries the Python package's files (`python/open_mocap/__init__.py`, `wire.py`) unchanged
//! as `mocap_live/open_mocap/`, so Blender decodes with the one implementation the tests check.

use std::io::{self, Write};

/// (path inside the zip, contents).
pub const FILES: &[(&str, &str)] = &[
    ("mocap_live/__init__.py", include_str!("../blender_addon/mocap_live/__init__.py")),
    ("mocap_live/blender_manifest.toml", include_str!("../blender_addon/mocap_live/blender_manifest.toml")),
    ("mocap_live/open_mocap/__init__.py", include_str!("../../python/open_mocap/__init__.py")),
    ("mocap_live/open_mocap/wire.py", include_str!("../../python/open_mocap/wire.py")),
    ("mocap_live/rigmap.py", include_str!("../blender_addon/mocap_live/rigmap.py")),
    ("mocap_live/live.py", include_str!("../blender_addon/mocap_live/live.py")),
    ("mocap_live/demo_mapping.json", include_str!("../demo/demo_mapping.json")),
];

fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { (c >> 1) ^ 0xEDB8_8320 } else { c >> 1 };
        }
    }
    !c
}

/// Writes a zip (method "stored") of `files`.
pub fn write_zip<W: Write>(files: &[(&str, &[u8])], mut w: W) -> io::Result<()> {
    let mut central = Vec::new();
    let mut offset = 0u32;
    // 1980-01-01 00:00, so archives are reproducible.
    let (time, date) = (0u16, 0x21u16);
    for (name, data) in files {
        let crc = crc32(data);
        let n = data.len() as u32;
        let mut h = Vec::new();
        h.extend_from_slice(&0x0403_4b50u32.to_le_bytes());
        h.extend_from_slice(&[20, 0, 0, 0, 0, 0]); // version, flags, method stored
        h.extend_from_slice(&time.to_le_bytes());
        h.extend_from_slice(&date.to_le_bytes());
        h.extend_from_slice(&crc.to_le_bytes());
        h.extend_from_slice(&n.to_le_bytes());
        h.extend_from_slice(&n.to_le_bytes());
        h.extend_from_slice(&(name.len() as u16).to_le_bytes());
        h.extend_from_slice(&0u16.to_le_bytes());
        h.extend_from_slice(name.as_bytes());
        w.write_all(&h)?;
        w.write_all(data)?;
        central.extend_from_slice(&0x0201_4b50u32.to_le_bytes());
        central.extend_from_slice(&[20, 3, 20, 0, 0, 0, 0, 0]); // made by (unix), needed, flags, method
        central.extend_from_slice(&time.to_le_bytes());
        central.extend_from_slice(&date.to_le_bytes());
        central.extend_from_slice(&crc.to_le_bytes());
        central.extend_from_slice(&n.to_le_bytes());
        central.extend_from_slice(&n.to_le_bytes());
        central.extend_from_slice(&(name.len() as u16).to_le_bytes());
        central.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0, 0]); // extra, comment, disk, internal attrs
        central.extend_from_slice(&(0o100644u32 << 16).to_le_bytes());
        central.extend_from_slice(&offset.to_le_bytes());
        central.extend_from_slice(name.as_bytes());
        offset += h.len() as u32 + n;
    }
    w.write_all(&central)?;
    let mut end = Vec::new();
    end.extend_from_slice(&0x0605_4b50u32.to_le_bytes());
    end.extend_from_slice(&[0, 0, 0, 0]);
    end.extend_from_slice(&(files.len() as u16).to_le_bytes());
    end.extend_from_slice(&(files.len() as u16).to_le_bytes());
    end.extend_from_slice(&(central.len() as u32).to_le_bytes());
    end.extend_from_slice(&offset.to_le_bytes());
    end.extend_from_slice(&0u16.to_le_bytes());
    w.write_all(&end)?;
    w.flush()
}

/// Writes the add-on archive.
pub fn write_addon_zip<W: Write>(w: W) -> io::Result<()> {
    let files: Vec<(&str, &[u8])> = FILES.iter().map(|(n, d)| (*n, d.as_bytes())).collect();
    write_zip(&files, w)
}

#[cfg(test)]
mod tests {
    #[test]
    fn crc32_check_value() {
        assert_eq!(super::crc32(b"123456789"), 0xCBF4_3926);
    }
}
