//! Every WGSL file in shaders/ parses and validates with naga (the same version wgpu compiles with), with no
//! device needed. common.wgsl is prepended to each kernel file exactly as the runtime does.

use std::path::Path;

#[test]
fn every_shader_validates_with_naga() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let common = std::fs::read_to_string(dir.join("common.wgsl")).expect("shaders/common.wgsl");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let own = std::fs::read_to_string(&path).unwrap();
        let source = if path.ends_with("common.wgsl") { own } else { format!("{common}\n{own}") };
        let module = naga::front::wgsl::parse_str(&source)
            .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&source)));
        let mut validator =
            naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty());
        validator.validate(&module).unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&source)));
        // The runtime source table must know every kernel file.
        let name = path.file_name().unwrap().to_str().unwrap();
        assert!(imitdiff::backend::gpu::SHADER_FILES.iter().any(|(f, _)| *f == name), "{name} is not in SHADER_FILES");
        checked += 1;
    }
    assert!(checked >= 7, "expected the kernel files, found {checked}");
}
