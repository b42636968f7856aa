//! Every WGSL file in shaders/ parses and validates with naga (the same version wgpu compiles with), with no
//! device needed, at every storage precision and, for the files whose module differs on a device with subgroups,
//! both with and without them: the source is assembled exactly as the runtime does.

use imitdiff::backend::gpu::{has_subgroup_variant, is_part, shader_source, Precision, SHADER_FILES};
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
        if is_part(name) {
            continue; // validated as parts of the other files
        }
        let reductions: &[bool] = if has_subgroup_variant(name) { &[false, true] } else { &[false] };
        for precision in [Precision::F32, Precision::F16] {
            for &subgroups in reductions {
                let what = format!("{name} ({precision}{})", if subgroups { ", subgroups" } else { "" });
                let source = shader_source(name, precision, subgroups);
                let module = naga::front::wgsl::parse_str(&source)
                    .unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&source)));
                let capabilities = naga::valid::Capabilities::SHADER_FLOAT16 | naga::valid::Capabilities::SUBGROUP;
                let mut validator = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), capabilities);
                validator.validate(&module).unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&source)));
            }
        }
        checked += 1;
    }
    assert!(checked >= 8, "expected the kernel files, found {checked}");
}
