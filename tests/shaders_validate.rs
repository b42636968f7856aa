//! Every WGSL file in shaders/ parses and validates with naga (the same version wgpu compiles with), with no
//! device needed, at every storage precision: the source is assembled exactly as the runtime does.

use imitdiff::backend::gpu::{shader_source, Precision, SHADER_FILES};
use std::path::Path;

#[test]
fn every_shader_validates_with_naga() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut checked = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        // The runtime source table must know every kernel file, and embed it as it is on disk.
        let name = path.file_name().unwrap().to_str().unwrap();
        let embedded = SHADER_FILES.iter().find(|(f, _)| *f == name).map(|(_, s)| *s);
        assert_eq!(embedded, Some(std::fs::read_to_string(&path).unwrap().as_str()), "{name} in SHADER_FILES");
        for precision in [Precision::F32, Precision::F16] {
            let source = shader_source(name, precision);
            let module = naga::front::wgsl::parse_str(&source)
                .unwrap_or_else(|e| panic!("{name} ({precision}): {}", e.emit_to_string(&source)));
            let mut validator = naga::valid::Validator::new(
                naga::valid::ValidationFlags::all(),
                naga::valid::Capabilities::SHADER_FLOAT16,
            );
            validator
                .validate(&module)
                .unwrap_or_else(|e| panic!("{name} ({precision}): {}", e.emit_to_string(&source)));
        }
        checked += 1;
    }
    assert!(checked >= 7, "expected the kernel files, found {checked}");
}
