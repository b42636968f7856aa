//! The perception blocks against their reference implementations: tests/fixtures/perception.safetensors
//! (tools/fixtures/gen_perception_fixtures.py) holds random-initialised open_clip VisionTransformers, a timm ConvNeXt
//! and a torchvision FeaturePyramidNetwork under their checkpoint keys, with inputs and outputs. Relative L2 at most
//! 1e-4 on the CPU and 1e-3 on the GPU.

mod common;

use imitdiff::model::convnext::{ConvNext, ConvNextConfig};
use imitdiff::model::fpn::{Fpn, FpnConfig};
use imitdiff::model::perception::{Perception, PerceptionConfig};
use imitdiff::model::vit::{Vit, VitConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::tensor::nmse;
use imitdiff::{Error, Graph, Tensor};
use std::collections::HashMap;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/perception.safetensors");

fn fixture_meta<T: serde::de::DeserializeOwned>(key: &str) -> (WeightFile, T) {
    let bytes = std::fs::read(FIXTURE).expect("run tools/fixtures/gen_perception_fixtures.py");
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let cfg = serde_json::from_str(&meta.metadata().as_ref().unwrap()[key]).unwrap();
    (WeightFile::from_bytes(&bytes, FIXTURE).unwrap(), cfg)
}

fn fixture() -> (WeightFile, HashMap<String, VitConfig>) {
    fixture_meta("vit")
}

fn build(file: &WeightFile, cfg: &VitConfig, name: &str, batch: usize) -> imitdiff::Result<Graph> {
    let mut g = Graph::new();
    let images = g.input("images", [batch, 3, cfg.image_size, cfg.image_size])?;
    let vit = file.read(&format!("{name}.visual."), |r| Vit::declare(&mut g, cfg, r))?;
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
        common::check_against_reference(&format!("vit {name}"), g, &[images], &[&want], 1e-4, 1e-3);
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

fn convnext_graph(
    file: &WeightFile,
    cfg: &ConvNextConfig,
    prefix: &str,
    fpn: Option<(&FpnConfig, &str)>,
) -> imitdiff::Result<Graph> {
    let mut g = Graph::new();
    let x = g.input("images", file.get("data.convnext_input").unwrap().shape.clone())?;
    let net = file.read(prefix, |r| ConvNext::declare(&mut g, cfg, r))?;
    let maps = net.features(&mut g, x)?;
    let outs = match fpn {
        None => maps,
        Some((fcfg, fprefix)) => {
            let fpn = file.read(fprefix, |r| Fpn::declare(&mut g, fcfg, r))?;
            fpn.forward(&mut g, &maps)?
        }
    };
    for o in outs {
        g.output(o);
    }
    Ok(g)
}

#[test]
fn convnext_stage_maps_match_timm_under_both_key_layouts() {
    let (file, cfg): (WeightFile, ConvNextConfig) = fixture_meta("convnext");
    let input = file.get("data.convnext_input").unwrap().clone();
    let want: Vec<Tensor> = (0..4).map(|i| file.get(&format!("data.convnext_out{i}")).unwrap()).collect();
    let want: Vec<&Tensor> = want.iter().collect();
    for prefix in ["convnext.", "clip.visual.trunk."] {
        let g = convnext_graph(&file, &cfg, prefix, None).unwrap();
        common::check_against_reference(
            &format!("convnext {prefix}"),
            g,
            std::slice::from_ref(&input),
            &want,
            1e-4,
            1e-3,
        );
    }
}

#[test]
fn fpn_matches_torchvision_under_both_key_layouts() {
    let (file, cfg): (WeightFile, ConvNextConfig) = fixture_meta("convnext");
    let (_, fcfg): (WeightFile, FpnConfig) = fixture_meta("fpn");
    let input = file.get("data.convnext_input").unwrap().clone();
    let want: Vec<Tensor> = (0..4).map(|i| file.get(&format!("data.fpn_out{i}")).unwrap()).collect();
    let want: Vec<&Tensor> = want.iter().collect();
    for fprefix in ["fpn.", "fpn_v1."] {
        let g = convnext_graph(&file, &cfg, "convnext.", Some((&fcfg, fprefix))).unwrap();
        common::check_against_reference(
            &format!("convnext + fpn {fprefix}"),
            g,
            std::slice::from_ref(&input),
            &want,
            1e-4,
            1e-3,
        );
    }
}

fn perception_graph(file: &WeightFile, cfg: &PerceptionConfig, cams: usize) -> imitdiff::Result<Graph> {
    let mut g = Graph::new();
    let s = cfg.vit.image_size;
    let lr = g.input("lr_frames", [cams, 3, s, s])?;
    let masks = g.input("masks", [cams, 3, s, s])?;
    let hr = g.input("hr_frames", [cams, 3, cfg.hr_image_size, cfg.hr_image_size])?;
    let p = file.read("perception.", |r| Perception::declare(&mut g, cfg, r))?;
    let f_sem = p.forward(&mut g, lr, masks, hr)?;
    g.output(f_sem);
    Ok(g)
}

#[test]
fn f_sem_matches_the_pytorch_reference() {
    let (file, cfg): (WeightFile, PerceptionConfig) = fixture_meta("perception");
    let g = perception_graph(&file, &cfg, 2).unwrap();
    let inputs: Vec<Tensor> =
        ["lr", "masks", "hr"].iter().map(|n| file.get(&format!("data.perception_{n}")).unwrap().clone()).collect();
    common::check_against_reference(
        "perception f_sem",
        g,
        &inputs,
        &[&file.get("data.perception_f_sem").unwrap()],
        1e-4,
        1e-3,
    );
}

#[test]
fn invalid_perception_configs_say_what_to_change() {
    let field = |cfg: PerceptionConfig| match cfg.validate() {
        Err(Error::Config { field, msg }) => format!("{field}: {msg}"),
        other => panic!("{other:?}"),
    };
    for preset in [PerceptionConfig::real_world(), PerceptionConfig::real_world_fast(), PerceptionConfig::simulation()]
    {
        preset.validate().unwrap();
    }
    assert_eq!(PerceptionConfig::real_world().m(), 8);
    assert_eq!(PerceptionConfig::real_world_fast().m(), 4);
    let mut c = PerceptionConfig::real_world();
    c.vit.patch_size = 15;
    assert!(field(c).starts_with("vit.patch_size"));
    let mut c = PerceptionConfig::real_world();
    c.hr_image_size = 416; // 104 x 104 at level 0 does not split into 14 x 14
    assert!(field(c).contains("integer M"));
    let mut c = PerceptionConfig::real_world();
    c.hr_level = 4;
    assert!(field(c).contains("FPN level 4 does not exist"));
}

#[test]
fn positional_embeddings_resize_as_open_clip_does() {
    let (file, _) = fixture();
    let src = file.get("data.posemb_src").unwrap();
    for grid in [8, 20] {
        let got = imitdiff::model::vit::resize_pos_embed(&src, 14, grid);
        let want = file.get(&format!("data.posemb_to{grid}")).unwrap();
        assert_eq!(got.shape, want.shape);
        let e = nmse(&got.data, &want.data).sqrt();
        assert!(e <= 1e-6, "14 -> {grid}: relative L2 {e:.3e} against open_clip's resize_pos_embed");
    }
    // The 32-px checkpoint (4 x 4 grid) loads into a 48-px ViT (6 x 6): resampled at load, no weight error.
    let (file, configs) = fixture();
    let mut bigger = configs["quick"].clone();
    bigger.image_size = 48;
    let g = build(&file, &bigger, "quick", 1).unwrap();
    assert!(g.tensors.iter().any(|t| t.name == "positional_embedding" && t.shape.dims() == [37, 64]));
}
