//! The segmenter against its references: tests/fixtures/segmenter.safetensors (tools/fixtures/gen_segmenter_fixtures.py)
//! holds, with random weights under the official checkpoint's keys, ultralytics' TinyViT (MobileSAM's image encoder)
//! at a small preset with its input images and image embeddings, and segment_anything's prompt encoder and mask
//! decoder at a small width with box and point prompts, their embeddings, masks and IoU predictions. Relative L2 at
//! most 1e-4 on the CPU and 1e-3 on the GPU (the host-side prompt encoder: 1e-5).

mod common;

use imitdiff::model::sam::{MaskDecoder, PointLabel, PromptEncoder, SamDecoderConfig};
use imitdiff::model::tiny_vit::{TinyVit, TinyVitConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::tensor::nmse;
use imitdiff::{Error, Graph, Tensor};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/segmenter.safetensors");

fn fixture() -> (WeightFile, TinyVitConfig) {
    fixture_at(FIXTURE)
}

fn fixture_at(path: &str) -> (WeightFile, TinyVitConfig) {
    let (file, meta) = fixture_meta(path);
    (file, serde_json::from_str(&meta["preset"]).unwrap())
}

fn fixture_meta(path: &str) -> (WeightFile, std::collections::HashMap<String, String>) {
    let bytes = std::fs::read(path)
        .unwrap_or_else(|e| panic!("{path}: {e}; tools/fixtures/gen_segmenter_fixtures.py writes it"));
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    (WeightFile::from_bytes(&bytes, path).unwrap(), meta)
}

fn decoder_fixture() -> (WeightFile, SamDecoderConfig) {
    decoder_fixture_at(FIXTURE)
}

fn decoder_fixture_at(path: &str) -> (WeightFile, SamDecoderConfig) {
    let (file, meta) = fixture_meta(path);
    (file, serde_json::from_str(&meta["decoder"]).unwrap())
}

fn prompts(file: &WeightFile, cfg: &SamDecoderConfig) -> PromptEncoder {
    file.read("prompt_encoder.", |r| PromptEncoder::declare(cfg, r)).unwrap()
}

/// The fixture's sparse embeddings of `case` from the host-side prompt encoder.
fn sparse(file: &WeightFile, p: &PromptEncoder, case: &str) -> Tensor {
    let prompts = file.get(&format!("decoder.{case}.prompts")).unwrap();
    if case == "boxes" {
        let boxes: Vec<[f32; 4]> = prompts.data.chunks_exact(4).map(|b| b.try_into().unwrap()).collect();
        return p.embed_boxes(&boxes).unwrap();
    }
    let labels = file.get("decoder.points.labels").unwrap();
    let n = labels.shape.dims()[1];
    let objects = labels
        .data
        .chunks_exact(n)
        .zip(prompts.data.chunks_exact(2 * n))
        .map(|(l, xy)| {
            l.iter()
                .zip(xy.chunks_exact(2))
                .map(|(&l, xy)| ([xy[0], xy[1]], PointLabel::from_sam(l as i64).unwrap()))
                .collect()
        })
        .collect::<Vec<_>>();
    p.embed_points(&objects).unwrap()
}

#[test]
fn prompt_embeddings_and_positional_encoding_match_segment_anything() {
    let (file, cfg) = decoder_fixture();
    let p = prompts(&file, &cfg);
    let close = |name: &str, got: &Tensor, want: &Tensor| {
        assert_eq!(got.shape, want.shape, "{name}");
        let e = nmse(&got.data, &want.data).sqrt();
        println!("{name}: rel L2 {e:.2e}");
        assert!(e <= 1e-5, "{name}: relative L2 {e:.3e}");
    };
    close("dense pe", &p.dense_pe(), &file.get("decoder.dense_pe").unwrap());
    for case in ["boxes", "points"] {
        close(case, &sparse(&file, &p, case), &file.get(&format!("decoder.{case}.sparse")).unwrap());
    }
    assert!(matches!(PointLabel::from_sam(2), Err(Error::Input { .. })));
    assert!(matches!(p.embed_boxes(&[[0.0, f32::NAN, 1.0, 1.0]]), Err(Error::Input { .. })));
    assert!(matches!(p.embed_points(&[vec![], vec![]]), Err(Error::Input { .. })));
}

#[test]
fn masks_and_iou_match_segment_anything_for_box_and_point_prompts() {
    let (file, cfg) = decoder_fixture();
    check_decoder(&file, &cfg);
}

fn check_decoder(file: &WeightFile, cfg: &SamDecoderConfig) {
    let p = prompts(file, cfg);
    for case in ["boxes", "points"] {
        let tokens = sparse(file, &p, case);
        let mut g = Graph::new();
        let side = cfg.embedding_side;
        let embedding = g.input("image_embedding", [1, cfg.embed_dim, side, side]).unwrap();
        let prompt_tokens = g.input("prompts", tokens.shape.clone()).unwrap();
        let decoder = file.read("mask_decoder.", |r| MaskDecoder::declare(&mut g, &p, r)).unwrap();
        let (masks, iou) = decoder.decode(&mut g, embedding, prompt_tokens).unwrap();
        g.output(masks);
        g.output(iou);
        let inputs = [file.get("decoder.image_embedding").unwrap(), tokens];
        let want =
            [file.get(&format!("decoder.{case}.masks")).unwrap(), file.get(&format!("decoder.{case}.iou")).unwrap()];
        common::check_against_reference(&format!("mask decoder {case}"), g, &inputs, &[&want[0], &want[1]], 1e-4, 1e-3);
    }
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

/// All of MobileSAM at 1024 px as ultralytics' build_mobile_sam builds it, saved as `mobile_sam.pt` is and converted
/// by tools/train/convert_mobile_sam.py: the encoder, and the decoder on its embedding (4 minutes on 2 cores, most of
/// it the GPU side on lavapipe):
/// python tools/fixtures/gen_segmenter_fixtures.py --official --out target/segmenter_official.safetensors
/// cargo test --release --test segmenter -- --ignored
#[test]
#[ignore]
fn the_official_mobile_sam_encoder_and_decoder_match_at_1024_px() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/target/segmenter_official.safetensors");
    let (file, cfg) = fixture_at(path);
    assert_eq!(cfg, TinyVitConfig::mobile_sam());
    let g = build(&file, &cfg, 1).unwrap();
    let images = file.get("images").unwrap();
    let want = file.get("embedding").unwrap();
    common::check_against_reference("tiny_vit official", g, &[images], &[&want], 1e-4, 1e-3);
    let (file, decoder) = decoder_fixture_at(path);
    assert_eq!(decoder, SamDecoderConfig::sam());
    check_decoder(&file, &decoder);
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
