//! Compiles `proto/rdt.proto` with a pure-Rust protobuf compiler (no `protoc` needed) and keeps
//! the FileDescriptorSet so recorders can embed it as the MCAP schema.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let out_dir = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    let fds = protox::compile(["proto/rdt.proto"], ["proto"])?;
    std::fs::write(
        out_dir.join("rdt_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
