//! Generates the gRPC service from `proto/hcg/v1/sim.proto` (needs `protoc`, which
//! scripts/setup.sh installs from Debian) and adds an rpath to the pinned MuJoCo library so
//! binaries and `cargo test` run without LD_LIBRARY_PATH (mujoco-rs links it but writes no rpath).
fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
    let proto_root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../proto");
    let proto = proto_root.join("hcg/v1/sim.proto");
    println!("cargo::rerun-if-changed={}", proto.display());
    // The encoded descriptors of the proto, for gRPC server reflection (grpcurl and the like).
    let descriptors =
        std::path::PathBuf::from(std::env::var("OUT_DIR")?).join("hcg_v1_descriptor.bin");
    tonic_prost_build::configure()
        .file_descriptor_set_path(descriptors)
        // Tensor bytes as `bytes::Bytes`: a reply shares the pool's batch buffers instead of
        // copying them (service/tensor.rs).
        .bytes(".hcg.v1.Tensor.data")
        .build_client(true)
        .build_server(true)
        .compile_protos(&[proto], &[proto_root])?;
    Ok(())
}
