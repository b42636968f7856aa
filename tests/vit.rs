//! E_LR against open_clip: tests/fixtures/vit.safetensors (tools/gen_perception_fixtures.py) holds random-initialised
//! open_clip VisionTransformers under their checkpoint keys (`<name>.visual.*`) and the patch tokens they return.
//! Relative L2 at most 1e-4 on the CPU and 1e-3 on the GPU.

mod common;

use imitdiff::model::vit::{Vit, VitConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::tensor::nmse;
use imitdiff::{CpuExecutable, Error, Executable, GpuOptions, Graph};
use std::collections::HashMap;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/vit.safetensors");

fn fixture() -> (WeightFile, HashMap<String, VitConfig>) {
    let bytes = std::fs::read(FIXTURE).expect("run tools/gen_perception_fixtures.py");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let configs = serde_json::from_str(&meta.metadata().as_ref().unwrap()["configs"]).unwrap();
    (WeightFile::from_bytes(&bytes, FIXTURE).unwrap(), configs)
}

fn build(file: &WeightFile, cfg: &VitConfig, name: &str, batch: usize) -> imitdiff::Result<Graph> {
    let mut g = Graph::new();
    let images = g.input("images", [batch, 3, cfg.image_size, cfg.image_size])?;
    let mut r = file.reader(&format!("{name}.visual."));
    let vit = Vit::declare(&mut g, cfg, &mut r)?;
    r.finish()?;
    let tokens = vit.tokens(&mut g, images)?;
    g.output(tokens);
    Ok(g)
}

#[test]
fn patch_tokens_match_open_clip() {
    let (file, configs) = fixture();
    for name in ["quick", "gelu"] {
        let cfg = &configs[name];
        let g = build(&file, cfg, name, 3).unwrap();
        let images = file.get(&format!("{name}.images")).unwrap().clone();
        let want = file.get(&format!("{name}.tokens")).unwrap();
        let cpu = CpuExecutable::new(g.clone()).unwrap().run(std::slice::from_ref(&images)).unwrap();
        assert_eq!(cpu[0].shape, want.shape);
        let e = nmse(&cpu[0].data, &want.data).sqrt();
        println!("vit {name}: cpu rel L2 {e:.2e}");
        assert!(e <= 1e-4, "{name}: CPU relative L2 {e:.3e} against open_clip");
        if let Some(gpu) = common::gpu() {
            let got = gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap().run(&[images]).unwrap();
            let e = nmse(&got[0].data, &want.data).sqrt();
            println!("vit {name}: gpu rel L2 {e:.2e}");
            assert!(e <= 1e-3, "{name}: GPU relative L2 {e:.3e} against open_clip");
        }
    }
}

#[test]
fn a_config_that_does_not_fit_the_checkpoint_is_refused_with_every_culprit() {
    let (file, configs) = fixture();
    let mut cfg = configs["quick"].clone();
    cfg.layers = 3;
    cfg.mlp_ratio = 2.0;
    match build(&file, &cfg, "quick", 1) {
        Err(Error::Weights { problems, .. }) => {
            let all = problems.join("\n");
            assert!(all.contains("missing `quick.visual.transformer.resblocks.2.ln_1.weight`"), "{all}");
            assert!(
                all.contains(
                    "`quick.visual.transformer.resblocks.0.mlp.c_fc.weight` has shape [256, 64], expected [128, 64]"
                ),
                "{all}"
            );
        }
        other => panic!("{:?}", other.map(|_| ())),
    }
    let mut odd = configs["quick"].clone();
    odd.patch_size = 7;
    assert!(
        matches!(build(&file, &odd, "quick", 1), Err(Error::Config { ref field, .. }) if field == "vit.patch_size")
    );
}
