//! Compiles `dexopt/v1/dexopt.proto`. Uses `$PROTOC` when set (e.g. Debian's
//! protobuf-compiler), else the vendored protoc, so the build needs no system package.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=dexopt/v1/dexopt.proto");
    println!("cargo:rerun-if-env-changed=PROTOC");
    let mut config = prost_build::Config::new();
    match std::env::var_os("PROTOC") {
        Some(p) => config.protoc_executable(p),
        None => config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?),
    };
    tonic_prost_build::configure().compile_with_config(
        config,
        &["dexopt/v1/dexopt.proto"],
        &["."],
    )?;
    Ok(())
}
