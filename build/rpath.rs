//! Build script shared by the crates whose binaries and tests load libmujoco.
//!
//! `.cargo/config.toml` points `MUJOCO_DYNAMIC_LINK_DIR` at the library that `just setup`
//! unpacks; embedding that absolute directory as an rpath lets `cargo test` and `tenma` run
//! without anyone exporting `LD_LIBRARY_PATH`.
pub fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
