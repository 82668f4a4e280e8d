//! The deployment files, checked by the tools that run them: the systemd unit of `deploy/` by
//! `systemd-analyze` (its syntax, every directive known, and the sandbox's exposure score); and the
//! one Rust release that rust-toolchain.toml, Cargo.toml and the Dockerfile pin.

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

/// rust-toolchain.toml's channel, Cargo.toml's rust-version and the Dockerfile's build image name one
/// release, and it is the compiler this binary was built with (`deeptrack version`, from build.rs).
#[test]
fn one_rust_release_is_pinned_everywhere_and_built_this_binary() {
    let read = |p: &str| std::fs::read_to_string(root().join(p)).unwrap();
    let toolchain: toml::Value = toml::from_str(&read("rust-toolchain.toml")).unwrap();
    let channel = toolchain["toolchain"]["channel"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        channel.split('.').count(),
        3,
        "a full release, not {channel}"
    );
    let cargo: toml::Value = toml::from_str(&read("Cargo.toml")).unwrap();
    let msrv = cargo["package"]["rust-version"].as_str().unwrap();
    assert!(
        channel.starts_with(&format!("{msrv}.")),
        "{channel} vs rust-version {msrv}"
    );
    let image = format!("FROM rust:{channel}-slim-bookworm AS build");
    assert!(
        read("Dockerfile").contains(&image),
        "the Dockerfile builds on {image}"
    );
    // cargo passes build.rs's DEEPTRACK_* build facts to test processes too; the daemon would read
    // them as config keys
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_deeptrack"));
    cmd.arg("version").current_dir(root());
    for (k, _) in std::env::vars().filter(|(k, _)| k.starts_with("DEEPTRACK_")) {
        cmd.env_remove(k);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rustc = v["build"]["rustc"].as_str().unwrap();
    assert!(rustc.starts_with(&format!("rustc {channel} ")), "{rustc}");
}
