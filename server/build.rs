//! The tonic server and client stubs of `bi3d.v1.Depth`, over the message types of `bi3d_api::proto`,
//! plus the file descriptor set that server reflection serves.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var_os("PROTOC").is_none() {
        std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    }
    let proto_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../proto");
    let file = proto_dir.join("bi3d/v1/depth.proto");
    println!("cargo:rerun-if-changed={}", file.display());
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .extern_path(".bi3d.v1", "::bi3d_api::proto")
        // prost's codec, with malformed messages answered INVALID_ARGUMENT (src/grpc/codec.rs)
        .codec_path("crate::grpc::codec::Codec")
        .file_descriptor_set_path(out.join("bi3d_descriptor.bin"))
        .compile_protos(&[file], &[proto_dir])?;
    Ok(())
}
