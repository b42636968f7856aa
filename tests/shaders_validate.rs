//! Every WGSL file in shaders/ parses and validates with naga (the same version wgpu compiles with), with no
//! device needed, at every storage precision and, for the files whose module differs on a device with subgroups,
//! both with and without them: the source is assembled exactly as the runtime does. Every compute entry point of
//! every such module is then translated as wgpu translates it for Metal, DirectX 12 and OpenGL ES, the backends
//! that no machine here runs (lavapipe runs the Vulkan one), so a kernel that one of them cannot express fails here
//! and not on a user's Mac or Windows machine.

use imitdiff::backend::gpu::{has_subgroup_variant, is_part, shader_source, Precision, SHADER_FILES};
use naga::back::{glsl, hlsl, msl};
use std::path::Path;

/// One assembled module: what it is, and naga's module and analysis of it.
struct Variant {
    what: String,
    precision: Precision,
    subgroups: bool,
    module: naga::Module,
    info: naga::valid::ModuleInfo,
}

/// Every module the runtime can build from shaders/, parsed and validated.
fn variants() -> Vec<Variant> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut files: Vec<_> = std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().path()).collect();
    files.sort();
    let mut out = Vec::new();
    for path in files {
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
                let info =
                    validator.validate(&module).unwrap_or_else(|e| panic!("{what}: {}", e.emit_to_string(&source)));
                out.push(Variant { what, precision, subgroups, module, info });
            }
        }
    }
    out
}

#[test]
fn every_shader_validates_with_naga() {
    let files = variants().iter().filter(|v| v.precision == Precision::F32 && !v.subgroups).count();
    assert!(files >= 8, "expected the kernel files, found {files}");
}

/// The oldest backend versions that wgpu offers each module's features on: MSL 2.4 (macOS 12, iOS 15) for every
/// module; on DirectX, shader model 5.1 (FXC, where DXC is absent) for plain f32, 6.0 for subgroups (wave ops) and
/// 6.2 for f16; OpenGL ES 3.1 (compute's minimum) for plain f32, the only form wgpu's GL backend can run.
#[test]
fn every_entry_point_translates_for_metal_directx_and_opengl() {
    let mut translated = 0;
    for v in variants() {
        let entry_points: Vec<String> = v
            .module
            .entry_points
            .iter()
            .filter(|e| e.stage == naga::ShaderStage::Compute)
            .map(|e| e.name.clone())
            .collect();
        assert!(!entry_points.is_empty(), "{}: no compute entry point", v.what);
        let shader_model = match (v.precision, v.subgroups) {
            (Precision::F16, _) => hlsl::ShaderModel::V6_2,
            (Precision::F32, true) => hlsl::ShaderModel::V6_0,
            (Precision::F32, false) => hlsl::ShaderModel::V5_1,
        };
        for entry in entry_points {
            let what = format!("{}, entry point {entry}", v.what);
            let stage_entry = Some((naga::ShaderStage::Compute, entry.clone()));

            let options = msl::Options { lang_version: (2, 4), ..Default::default() };
            let pipeline = msl::PipelineOptions { entry_point: stage_entry.clone(), ..Default::default() };
            msl::write_string(&v.module, &v.info, &options, &pipeline)
                .unwrap_or_else(|e| panic!("{what}: Metal (MSL 2.4): {e:?}"));

            let options = hlsl::Options { shader_model, ..Default::default() };
            let pipeline = hlsl::PipelineOptions { entry_point: stage_entry };
            let mut hlsl_source = String::new();
            hlsl::Writer::new(&mut hlsl_source, &options, &pipeline)
                .write(&v.module, &v.info, None)
                .unwrap_or_else(|e| panic!("{what}: DirectX ({shader_model:?}): {e:?}"));

            if v.precision == Precision::F32 && !v.subgroups {
                let options = glsl::Options { version: glsl::Version::new_gles(310), ..Default::default() };
                let pipeline = glsl::PipelineOptions {
                    shader_stage: naga::ShaderStage::Compute,
                    entry_point: entry,
                    multiview: None,
                };
                let mut glsl_source = String::new();
                glsl::Writer::new(&mut glsl_source, &v.module, &v.info, &options, &pipeline, Default::default())
                    .and_then(|mut w| w.write())
                    .unwrap_or_else(|e| panic!("{what}: OpenGL ES 3.1: {e:?}"));
            }
            translated += 1;
        }
    }
    assert!(translated >= 40, "expected every kernel's entry points, translated {translated}");
}
