//! The checked-in generated code (`src/gen/`) and descriptor set (`proto/descriptor_set.bin`)
//! are what pure-Rust protox + tonic-prost-build make of `proto/` today.
//!
//! To regenerate after editing `proto/`: `FORMATION_SERVER_REGENERATE=1 cargo test -p formation-server --test codegen`.

use std::path::{Path, PathBuf};

use prost::Message;

const FILES: [&str; 2] = ["dm_env_rpc/v1/dm_env_rpc.proto", "dm_env_rpc/v1/extensions/properties.proto"];
const GENERATED: [&str; 3] = ["google.rpc.rs", "dm_env_rpc.v1.rs", "dm_env_rpc.v1.extensions.properties.rs"];

fn crate_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn regenerate() -> bool {
    std::env::var_os("FORMATION_SERVER_REGENERATE").is_some_and(|v| v == "1")
}

/// The descriptors of our .proto files (the well-known `any.proto` comes with protox).
fn descriptors() -> prost_types::FileDescriptorSet {
    let proto = crate_dir().join("proto");
    let mut fds = protox::compile(FILES, [&proto]).expect("proto/ compiles");
    for f in &mut fds.file {
        f.source_code_info = None;
    }
    fds
}

fn check_or_write(path: &Path, fresh: &[u8]) {
    if regenerate() {
        std::fs::write(path, fresh).unwrap();
        return;
    }
    let old = std::fs::read(path).unwrap_or_default();
    assert!(
        old == fresh,
        "{} is stale: regenerate it with FORMATION_SERVER_REGENERATE=1 cargo test -p formation-server --test codegen",
        path.display()
    );
}

#[test]
fn generated_code_is_fresh() {
    let out = std::env::temp_dir().join(format!("formation-server-codegen-{}", std::process::id()));
    std::fs::create_dir_all(&out).unwrap();
    tonic_prost_build::configure()
        .build_client(false)
        .build_transport(false)
        .out_dir(&out)
        .compile_fds(descriptors())
        .expect("codegen");
    let mut made: Vec<String> =
        std::fs::read_dir(&out).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    made.sort();
    let mut want: Vec<String> = GENERATED.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(made, want, "tonic-prost-build wrote other files than src/gen/ holds");
    for name in GENERATED {
        let fresh = std::fs::read(out.join(name)).unwrap();
        check_or_write(&crate_dir().join("src/gen").join(name), &fresh);
    }
    std::fs::remove_dir_all(&out).ok();
}

/// `proto/descriptor_set.bin` is compared with the official package's descriptors by
/// `tests/test_server_descriptors.py` (field for field).
#[test]
fn descriptor_set_is_fresh() {
    let bytes = descriptors().encode_to_vec();
    check_or_write(&crate_dir().join("proto/descriptor_set.bin"), &bytes);
}
