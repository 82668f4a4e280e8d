//! The deployment files of `deploy/`, checked by the tools that run them: the systemd unit by
//! `systemd-analyze` (its syntax, every directive known, and the sandbox's exposure score).

mod common;

use std::process::Command;

use common::root;

/// The shipped unit with its ExecStart pointed at the binary under test (`verify` checks that the
/// command exists and is executable).
fn unit_under_test(dir: &std::path::Path) -> std::path::PathBuf {
    let text = std::fs::read_to_string(root().join("deploy/systemd/deeptrack.service")).unwrap();
    let shipped = "ExecStart=/usr/local/bin/deeptrack ";
    assert!(
        text.contains(shipped),
        "the unit runs /usr/local/bin/deeptrack"
    );
    let text = text.replace(
        shipped,
        &format!("ExecStart={} ", env!("CARGO_BIN_EXE_deeptrack")),
    );
    let path = dir.join("deeptrack.service");
    std::fs::write(&path, text).unwrap();
    path
}

fn systemd_analyze(args: &[&str], unit: &std::path::Path) -> (bool, String) {
    let o = Command::new("systemd-analyze")
        .args(args)
        .arg(unit)
        .output()
        .expect("systemd-analyze (Debian's systemd)");
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    (o.status.success(), text)
}

#[test]
fn the_systemd_unit_verifies_and_its_sandbox_exposes_little() {
    let dir = tempfile::tempdir().unwrap();
    let unit = unit_under_test(dir.path());
    let (ok, text) = systemd_analyze(&["verify", "--man=no"], &unit);
    assert!(
        ok && text.trim().is_empty(),
        "systemd-analyze verify:\n{text}"
    );
    let (_, text) = systemd_analyze(&["security", "--offline=yes", "--no-pager"], &unit);
    let line = text
        .lines()
        .find(|l| l.contains("Overall exposure level"))
        .unwrap_or_else(|| panic!("no exposure level in:\n{text}"));
    let score: f64 = line
        .split(':')
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    // systemd's scale: 0 (locked down) to 10 (unsandboxed); a plain service scores 9.6
    assert!(score <= 2.0, "exposure {score}: {line}");
    for sandbox in [
        "DynamicUser=yes",
        "ProtectSystem=strict",
        "NoNewPrivileges=yes",
    ] {
        assert!(
            std::fs::read_to_string(&unit).unwrap().contains(sandbox),
            "{sandbox}"
        );
    }
}
