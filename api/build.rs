//! Compiles `proto/bi3d/v1/depth.proto` into the message types of `bi3d_api::proto` (no service
//! code here: the server and its clients generate their tonic stubs against these types). protoc
//! comes from the `protoc-bin-vendored` crate, so a fresh machine needs nothing installed.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var_os("PROTOC").is_none() {
        std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    }
    let proto_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../proto");
    let file = proto_dir.join("bi3d/v1/depth.proto");
    println!("cargo:rerun-if-changed={}", file.display());
    tonic_prost_build::configure()
        .build_client(false)
        .build_server(false)
        .compile_protos(&[file], &[proto_dir])?;
    Ok(())
}
