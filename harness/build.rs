//! The libmujoco rpath (`build/rpath.rs`), and the source revision the binary is compiled from
//! (`TENMA_BUILD_REVISION`): results name the code that made them, which is the binary's, not
//! whatever the checkout holds when the binary runs.

use std::process::Command;

#[path = "../build/rpath.rs"]
mod rpath;

/// What goes into the binary: the workspace's crates and manifests (pathspecs from the top).
const CODE: [&str; 5] = [":/harness", ":/policies", ":/tasks", ":/Cargo.toml", ":/Cargo.lock"];

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    rpath::main();
    for dir in
        ["src", "../build/rpath.rs", "../policies", "../tasks", "../Cargo.toml", "../Cargo.lock"]
    {
        println!("cargo::rerun-if-changed={dir}");
    }
    let revision = match git(&["rev-parse", "--short=10", "HEAD"]) {
        Some(commit) => {
            // A commit or checkout moves HEAD without touching the code's files.
            for file in ["HEAD", "logs/HEAD"] {
                if let Some(path) = git(&["rev-parse", "--git-path", file]) {
                    println!("cargo::rerun-if-changed={path}");
                }
            }
            let status = git(&[&["status", "--porcelain", "--"], &CODE[..]].concat());
            // Untracked files count: a new module compiles in before it is committed.
            if status.is_none_or(|s| !s.is_empty()) { format!("{commit}-dirty") } else { commit }
        }
        None => "unknown".into(),
    };
    println!("cargo::rustc-env=TENMA_BUILD_REVISION={revision}");
}
