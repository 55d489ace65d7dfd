//! Adds an rpath to the pinned MuJoCo library so binaries and `cargo test` run
//! without LD_LIBRARY_PATH (mujoco-rs links it but writes no rpath).
fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
