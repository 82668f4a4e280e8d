//! Records how the binary was built, for `deeptrack version` (src/inventory.rs): the target, the
//! profile, the compiler and the RUSTFLAGS. Nothing else is generated.

use std::process::Command;

fn main() {
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let version = Command::new(&rustc)
        .arg("--version")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    let flags = std::env::var("CARGO_ENCODED_RUSTFLAGS")
        .unwrap_or_default()
        .replace('\u{1f}', " ");
    let var = |k: &str| std::env::var(k).unwrap_or_else(|_| "unknown".into());
    println!("cargo:rustc-env=DEEPTRACK_RUSTC={version}");
    println!("cargo:rustc-env=DEEPTRACK_RUSTFLAGS={flags}");
    println!("cargo:rustc-env=DEEPTRACK_TARGET={}", var("TARGET"));
    println!("cargo:rustc-env=DEEPTRACK_PROFILE={}", var("PROFILE"));
    println!("cargo:rerun-if-env-changed=CARGO_ENCODED_RUSTFLAGS");
    println!("cargo:rerun-if-changed=build.rs");
}
