//! The segmenter against its reference: tests/fixtures/segmenter.safetensors (tools/fixtures/gen_segmenter_fixtures.py)
//! holds ultralytics' TinyViT (MobileSAM's image encoder) at a small preset with random weights under the official
//! checkpoint's keys, its input images and image embeddings. Relative L2 at most 1e-4 on the CPU and 1e-3 on the GPU.

mod common;

use imitdiff::model::tiny_vit::{TinyVit, TinyVitConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::{Error, Graph};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/segmenter.safetensors");

fn fixture() -> (WeightFile, TinyVitConfig) {
    fixture_at(FIXTURE)
}

fn fixture_at(path: &str) -> (WeightFile, TinyVitConfig) {
    let bytes = std::fs::read(path)
        .unwrap_or_else(|e| panic!("{path}: {e}; tools/fixtures/gen_segmenter_fixtures.py writes it"));
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let cfg = serde_json::from_str(&meta.metadata().as_ref().unwrap()["preset"]).unwrap();
    (WeightFile::from_bytes(&bytes, path).unwrap(), cfg)
}

fn build(file: &WeightFile, cfg: &TinyVitConfig, batch: usize) -> imitdiff::Result<Graph> {
    let mut g = Graph::new();
    let images = g.input("images", [batch, 3, cfg.image_size, cfg.image_size])?;
    let encoder = file.read("image_encoder.", |r| TinyVit::declare(&mut g, cfg, r))?;
    let embedding = encoder.embed(&mut g, images)?;
    g.output(embedding);
    Ok(g)
}

#[test]
fn image_embedding_matches_ultralytics_tiny_vit() {
    let (file, cfg) = fixture();
    let g = build(&file, &cfg, 2).unwrap();
    let images = file.get("images").unwrap();
    let want = file.get("embedding").unwrap();
    assert_eq!(want.shape.dims(), [2, 256, cfg.embedding_side(), cfg.embedding_side()]);
    common::check_against_reference("tiny_vit", g, &[images], &[&want], 1e-4, 1e-3);
}

/// MobileSAM's own preset at 1024 px (3.5 minutes on 2 cores, most of it the GPU side on lavapipe):
/// python tools/fixtures/gen_segmenter_fixtures.py --official --out target/segmenter_official.safetensors
/// cargo test --release --test segmenter -- --ignored
#[test]
#[ignore]
fn the_official_mobile_sam_encoder_matches_at_1024_px() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/target/segmenter_official.safetensors");
    let (file, cfg) = fixture_at(path);
    assert_eq!(cfg, TinyVitConfig::mobile_sam());
    let g = build(&file, &cfg, 1).unwrap();
    let images = file.get("images").unwrap();
    let want = file.get("embedding").unwrap();
    common::check_against_reference("tiny_vit official", g, &[images], &[&want], 1e-4, 1e-3);
}

#[test]
fn the_official_preset_is_valid_and_bad_presets_name_their_field() {
    TinyVitConfig::mobile_sam().validate().unwrap();
    let bad = |edit: fn(&mut TinyVitConfig), field: &str, needle: &str| {
        let mut cfg = TinyVitConfig::mobile_sam();
        edit(&mut cfg);
        match cfg.validate() {
            Err(Error::Config { field: f, msg }) => {
                assert_eq!(f, field);
                assert!(msg.contains(needle), "`{msg}` should mention `{needle}`");
            }
            other => panic!("expected a config error on {field}, got {other:?}"),
        }
    };
    bad(|c| c.embed_dims[3] = 640, "segmenter.embed_dims", "strides 2, 2, 1");
    bad(|c| c.num_heads[2] = 3, "segmenter.num_heads", "not divisible by 3 heads");
    bad(|c| c.depths.push(2), "segmenter.embed_dims", "4 positive entries");
    bad(|c| c.image_size = 1000, "segmenter.image_size", "multiple of 16");
    bad(|c| c.mlp_ratio = f32::NAN, "segmenter.mlp_ratio", "(0, 16]");
}

#[test]
fn a_checkpoint_that_does_not_fit_the_preset_is_refused_with_every_culprit() {
    let (file, mut cfg) = fixture();
    cfg.depths[2] = 3;
    cfg.mlp_ratio = 4.0;
    match build(&file, &cfg, 1) {
        Err(Error::Weights { problems, .. }) => {
            let all = problems.join("\n");
            assert!(all.contains("missing `image_encoder.layers.2.blocks.2.attn.qkv.weight`"), "{all}");
            assert!(all.contains("`image_encoder.layers.1.blocks.0.mlp.fc1.weight` has shape"), "{all}");
        }
        other => panic!("expected the weights' problems, got {:?}", other.map(|_| ())),
    }
    let (file, cfg) = fixture();
    let mut g = Graph::new();
    let images = g.input("images", [1, 3, 64, 64]).unwrap();
    let encoder = file.read("image_encoder.", |r| TinyVit::declare(&mut g, &cfg, r)).unwrap();
    match encoder.embed(&mut g, images) {
        Err(Error::Shape { op, msg }) => assert!(op == "tiny_vit" && msg.contains("[B, 3, 128, 128]"), "{msg}"),
        other => panic!("{other:?}"),
    }
}
