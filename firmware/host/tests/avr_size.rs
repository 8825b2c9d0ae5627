//! `make -C firmware` builds the .elf and .hex with Debian's toolchain, and the firmware fits a
//! Nano with margin: ≤ 28 KB flash, ≤ 1.5 KB static RAM (avr-size). Skips if avr-gcc is missing.

use sou_firmware_tests::{have, make};

const FLASH_MAX: u64 = 28 * 1024;
const RAM_MAX: u64 = 1536;

fn field(out: &str, name: &str) -> u64 {
    let l = out.lines().find(|l| l.trim_start().starts_with(name)).unwrap_or_else(|| panic!("no {name} in:\n{out}"));
    l.split_whitespace().nth(1).unwrap().parse().unwrap()
}

#[test]
fn firmware_builds_and_fits() {
    if !have("avr-gcc") || !have("avr-size") {
        eprintln!("SKIP: avr-gcc/avr-size not found (apt-get install gcc-avr avr-libc arduino-core-avr)");
        return;
    }
    let tmp = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR"));
    for (line, sim) in [("v1", "0"), ("v2", "0"), ("v3", "0"), ("v1", "1"), ("v2", "1"), ("v3", "1")] {
        let build = tmp.join(format!("fw-{line}-sim{sim}"));
        let b = build.to_str().unwrap();
        let out = make(&[&format!("LINE={line}"), &format!("SIM={sim}"), &format!("BUILD={b}"), "SOU_ID=N3"]);
        let flash = field(&out, "Program:");
        let ram = field(&out, "Data:");
        println!("LINE={line} SIM={sim}: flash {flash} bytes, static RAM {ram} bytes");
        assert!(build.join("sou.elf").exists() && build.join("sou.hex").exists());
        assert!(flash <= FLASH_MAX, "LINE={line}: {flash} bytes of flash > {FLASH_MAX}");
        assert!(ram <= RAM_MAX, "LINE={line}: {ram} bytes of static RAM > {RAM_MAX}");
        let hex = std::fs::read_to_string(build.join("sou.hex")).unwrap();
        assert!(hex.lines().all(|l| l.starts_with(':')) && hex.trim_end().ends_with(":00000001FF"));
    }
}
