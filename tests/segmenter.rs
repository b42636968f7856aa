//! The segmenter against its references: tests/fixtures/segmenter.safetensors (tools/fixtures/gen_segmenter_fixtures.py)
//! holds, with random weights under the official checkpoint's keys, ultralytics' TinyViT (MobileSAM's image encoder)
//! at a small preset with its input images and image embeddings, and segment_anything's prompt encoder and mask
//! decoder at a small width with box and point prompts, their embeddings, masks and IoU predictions. Relative L2 at
//! most 1e-4 on the CPU and 1e-3 on the GPU (the host-side prompt encoder: 1e-5).

mod common;

use image::{GrayImage, RgbImage};
use imitdiff::backend::gpu::{AdapterChoice, Precision};
use imitdiff::model::sam::{MaskDecoder, PointLabel, PromptEncoder, SamDecoderConfig};
use imitdiff::model::tiny_vit::{TinyVit, TinyVitConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::policy::{BackendChoice, CameraObservation, Masks, Observation, Policy};
use imitdiff::segment::track::{bounding_box, declare_choice};
use imitdiff::segment::{
    Prompt, PromptSegmenter, Segmentation, Segmenter, SegmenterConfig, TrackStatus, Tracker, TrackingConfig, MAX_FRAMES,
};
use imitdiff::tensor::nmse;
use imitdiff::{CpuExecutable, Error, Executable, GpuOptions, Graph, Tensor};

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
        let (masks, iou) = decoder.decode(&mut g, embedding, prompt_tokens, &[tokens.shape.dims()[0]]).unwrap();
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

/// A weight file with a random tensor for every key `load` asks for: the load is retried with what its error says
/// is missing (names and shapes) until it succeeds. For tests of the plumbing, where the values do not matter.
/// The seed is one whose masks are neither empty nor full (about 60% of a frame), so that they show.
fn random_weights<T>(load: impl Fn(WeightFile) -> imitdiff::Result<T>) -> (T, Vec<u8>) {
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    let mut rng = imitdiff::Rng::new(6);
    for _ in 0..8 {
        let bytes = safetensors_bytes(&tensors);
        match load(WeightFile::from_bytes(&bytes, "random").unwrap()) {
            Ok(v) => return (v, bytes),
            Err(Error::Weights { problems, .. }) => {
                for p in problems {
                    let (Some(name), Some(shape)) = (p.split('`').nth(1), p.split("expected shape ").nth(1)) else {
                        panic!("unexpected problem {p}")
                    };
                    let dims: Vec<usize> = shape
                        .trim_end_matches(')')
                        .trim_matches(['[', ']'])
                        .split(", ")
                        .map(|d| d.parse().unwrap())
                        .collect();
                    let n: usize = dims.iter().product();
                    let fan_in = if dims.len() > 1 { n / dims[0] } else { 1 };
                    let data = if name.ends_with("running_var") || (dims.len() == 1 && name.ends_with(".weight")) {
                        vec![1.0; n]
                    } else {
                        Tensor::randn(dims.clone(), 1.0 / (fan_in as f32).sqrt(), &mut rng).data
                    };
                    tensors.push((name.to_string(), Tensor::new(dims, data).unwrap()));
                }
            }
            Err(e) => panic!("{e}"),
        }
    }
    panic!("the load kept asking for more weights")
}

fn safetensors_bytes(tensors: &[(String, Tensor)]) -> Vec<u8> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(k, t)| {
            let bytes: &[u8] = bytemuck::cast_slice(&t.data);
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, t.shape.dims().to_vec(), bytes).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(views, None).unwrap()
}

fn small_segmenter_config() -> SegmenterConfig {
    let (_, encoder) = fixture();
    let side = encoder.embedding_side();
    let decoder = SamDecoderConfig {
        embed_dim: 256,
        image_size: encoder.image_size,
        embedding_side: side,
        depth: 1,
        heads: 8,
        mlp_dim: 64,
        iou_head_hidden: 16,
    };
    SegmenterConfig { encoder, decoder, tracking: TrackingConfig { min_iou: -1.0, ..Default::default() } }
}

fn test_frame() -> RgbImage {
    RgbImage::from_fn(100, 60, |x, y| image::Rgb([(x * 2) as u8, (y * 4) as u8, ((x + y) % 256) as u8]))
}

#[test]
fn the_segmenter_gives_a_frame_sized_mask_per_box_alike_on_cpu_and_gpu() {
    let cfg = small_segmenter_config();
    let (mut cpu, bytes) = random_weights(|w| Segmenter::load(cfg.clone(), w, BackendChoice::Cpu));
    let frame = test_frame();
    // SAM's preprocessing: the longest side to 128, the rest zero padding.
    let (image, (rh, rw)) = cpu.preprocess(&frame).unwrap();
    assert_eq!((rh, rw), (77, 128));
    assert!(image.data[(2 * 128 + 100) * 128 + 5] == 0.0 && image.data[(2 * 128 + 50) * 128 + 5] != 0.0);
    let boxes = [[10.0, 5.0, 60.0, 40.0], [0.0, 0.0, 100.0, 60.0], [70.5, 20.0, 71.0, 20.5]];
    let got = cpu.segment(&frame, &as_prompts(&boxes)).unwrap();
    assert_eq!(got.len(), 3);
    for s in &got {
        assert_eq!(s.mask.dimensions(), (100, 60));
        assert!(s.iou.is_finite() && s.mask.pixels().all(|p| p[0] == 0 || p[0] == 255));
    }
    for (boxes, what) in
        [(vec![], "1 to 64 prompts"), (vec![[5.0, 5.0, 1.0, 9.0]], "x0 < x1"), (vec![[f32::NAN; 4]], "finite")]
    {
        match cpu.segment(&frame, &as_prompts(&boxes)) {
            Err(Error::Input { msg, .. }) => assert!(msg.contains(what), "{msg}"),
            other => panic!("{other:?}"),
        }
    }
    if common::gpu().is_none() {
        return; // not CI, no adapter (under CI=true, common::gpu fails instead)
    }
    let file = WeightFile::from_bytes(&bytes, "random").unwrap();
    let mut on_gpu = Segmenter::load(cfg, file, BackendChoice::Gpu(AdapterChoice::Auto)).unwrap();
    for (c, g) in got.iter().zip(on_gpu.segment(&frame, &as_prompts(&boxes)).unwrap()) {
        let e = nmse(&g.logits, &c.logits).sqrt();
        let mean = c.logits.iter().sum::<f32>() / c.logits.len() as f32;
        let spread = c.logits.iter().map(|v| (v - mean).abs()).fold(0.0f32, f32::max);
        println!("logits: GPU against CPU rel L2 {e:.2e}, spread {spread:.3}; IoU {} and {}", c.iou, g.iou);
        assert!(e <= 1e-3 && spread > 1e-3 && (c.iou - g.iou).abs() <= 1e-3 * c.iou.abs().max(1.0));
    }
}

/// Frames segmented together (a step's cameras, one run and one GPU submission) give each frame what it gives alone:
/// frames of different sizes, a box and a point, object counts 2 and 1.
#[test]
fn frames_segmented_together_match_each_alone_in_one_submission() {
    let cfg = small_segmenter_config();
    let (mut cpu, bytes) = random_weights(|w| Segmenter::load(cfg.clone(), w, BackendChoice::Cpu));
    let front = test_frame();
    let wrist = RgbImage::from_fn(48, 64, |x, y| image::Rgb([(x * 5) as u8, 255 - (y * 3) as u8, (x * y % 256) as u8]));
    let front_prompts = as_prompts(&[[10.0, 5.0, 60.0, 40.0], [0.0, 0.0, 100.0, 60.0]]);
    let wrist_prompts = vec![Prompt::Point([20.0, 30.0])];
    let check = |seg: &mut Segmenter, tolerance: f64| {
        let alone = [seg.segment(&front, &front_prompts).unwrap(), seg.segment(&wrist, &wrist_prompts).unwrap()];
        seg.take_stats();
        let together = seg.segment_frames(&[(&front, &front_prompts), (&wrist, &wrist_prompts)]).unwrap();
        let stats = seg.take_stats();
        assert_eq!(together.iter().map(Vec::len).collect::<Vec<_>>(), [2, 1]);
        for (a, t) in alone.iter().flatten().zip(together.iter().flatten()) {
            let e = nmse(&t.logits, &a.logits).sqrt();
            let differ = a.mask.pixels().zip(t.mask.pixels()).filter(|(p, q)| p != q).count();
            println!(
                "{}: together against alone, logits rel L2 {e:.2e}, {differ} mask pixels differ",
                seg.backend_name()
            );
            assert_eq!(a.mask.dimensions(), t.mask.dimensions());
            assert!(
                e <= tolerance
                    && differ <= 2
                    && (a.iou - t.iou).abs() as f64 <= tolerance * a.iou.abs().max(1.0) as f64
            );
        }
        // More than MAX_FRAMES frames run as several batches (one submission each), each frame still its own.
        let many = vec![(&front, &front_prompts[..]); MAX_FRAMES + 1];
        let all = seg.segment_frames(&many).unwrap();
        let batches = seg.take_stats();
        assert_eq!(all.len(), MAX_FRAMES + 1);
        for (a, t) in alone[0].iter().zip(&all[MAX_FRAMES]) {
            assert!(nmse(&t.logits, &a.logits).sqrt() <= tolerance);
        }
        (stats, batches)
    };
    let (stats, batches) = check(&mut cpu, 1e-5);
    assert_eq!((stats.submissions, batches.submissions), (0, 0), "the CPU backend moves nothing");
    // A batch of frames is checked as one frame is, a culprit named by its frame.
    let bad = as_prompts(&[[5.0, 5.0, 1.0, 9.0]]);
    match cpu.segment_frames(&[(&front, &front_prompts), (&wrist, &bad)]) {
        Err(Error::Input { name, msg }) => {
            assert!(name == "frame 1 prompt 0" && msg.contains("x0 < x1"), "{name}: {msg}")
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(cpu.segment_frames(&[]), Err(Error::Input { .. })));
    let mut many = vec![(&front, &front_prompts[..]); MAX_FRAMES + 1];
    many.push((&wrist, &bad));
    match cpu.segment_frames(&many) {
        Err(Error::Input { name, .. }) => assert_eq!(name, "frame 17 prompt 0", "named past the first batch"),
        other => panic!("{other:?}"),
    }
    let empty = RgbImage::new(0, 0);
    match cpu.segment_frames(&[(&front, &front_prompts), (&empty, &wrist_prompts)]) {
        Err(Error::Input { name, .. }) => assert!(name.starts_with("frame 1 "), "{name}"),
        other => panic!("{other:?}"),
    }
    if common::gpu().is_none() {
        return; // not CI, no adapter (under CI=true, common::gpu fails instead)
    }
    let file = WeightFile::from_bytes(&bytes, "random").unwrap();
    let mut on_gpu = Segmenter::load(cfg, file, BackendChoice::Gpu(AdapterChoice::Auto)).unwrap();
    let (stats, batches) = check(&mut on_gpu, 1e-5);
    assert_eq!(stats.submissions, 1, "both frames in one submission");
    assert_eq!(batches.submissions, 2, "MAX_FRAMES + 1 frames in two");
}

/// A stand-in segmenter: one square object that moves 3 px right a step, found where a box overlaps it, for
/// `visible` steps.
struct MovingSquare {
    step: usize,
    visible: usize,
}

impl PromptSegmenter for MovingSquare {
    fn segment(&mut self, frame: &RgbImage, prompts: &[Prompt]) -> imitdiff::Result<Vec<Segmentation>> {
        let x0 = 10 + 3 * self.step as u32;
        self.step += 1;
        let here = self.step <= self.visible;
        Ok(prompts
            .iter()
            .map(|p| {
                let b = match *p {
                    Prompt::Box(b) => b,
                    Prompt::Point([x, y]) => [x, y, x + 1.0, y + 1.0],
                };
                let hit = here && b[0] < (x0 + 20) as f32 && b[2] > x0 as f32 && b[1] < 40.0 && b[3] > 20.0;
                let mask = GrayImage::from_fn(frame.width(), frame.height(), |x, y| {
                    image::Luma([if hit && (x0..x0 + 20).contains(&x) && (20..40).contains(&y) { 255 } else { 0 }])
                });
                let logits = mask.pixels().map(|p| if p[0] > 0 { 1.0 } else { -1.0 }).collect();
                Segmentation { mask, logits, iou: if hit { 0.9 } else { 0.2 } }
            })
            .collect())
    }
}

#[test]
fn the_tracker_follows_an_object_holds_its_last_mask_then_reports_it_lost() {
    let frame = RgbImage::new(120, 60);
    let cfg = TrackingConfig { box_margin: 0.25, min_iou: 0.5, hold_steps: 2, grow_masks: 0 };
    let mut tracker = Tracker::new(cfg).unwrap();
    assert!(matches!(tracker.step(&mut MovingSquare { step: 0, visible: 9 }, &frame), Err(Error::Input { .. })));
    let mut seg = MovingSquare { step: 0, visible: 12 };
    tracker.start(&as_prompts(&[[8.0, 18.0, 32.0, 42.0], [100.0, 0.0, 119.0, 10.0]]));
    for step in 0..12 {
        let out = tracker.step(&mut seg, &frame).unwrap();
        // The square is followed by its own masks' boxes (it moves 3 px a step, the margin is 5 px).
        assert_eq!(out[0].status, TrackStatus::Tracked, "step {step}");
        assert_eq!(bounding_box(&out[0].mask), Some([(10 + 3 * step) as f32, 20.0, (30 + 3 * step) as f32, 40.0]));
        if step > 0 {
            assert_eq!(
                out[0].prompt,
                Prompt::Box([(10 + 3 * (step - 1)) as f32 - 5.0, 15.0, (30 + 3 * (step - 1)) as f32 + 5.0, 45.0])
            );
        }
        // The second box never holds the object: held with an empty mask, then lost. A lost object is still
        // prompted with its last prompt (so the segmenter's graph keeps its shapes), and its result ignored.
        let want = if step < 2 { TrackStatus::Held { missed: step + 1 } } else { TrackStatus::Lost };
        assert_eq!(out[1].status, want, "step {step}");
        assert!(bounding_box(&out[1].mask).is_none());
        assert_eq!(tracker.next_prompts()[1], Prompt::Box([100.0, 0.0, 119.0, 10.0]), "step {step}");
    }
    // The square is gone: its last mask is kept for 2 steps, then it is lost.
    let last = bounding_box(&tracker.step(&mut seg, &frame).unwrap()[0].mask);
    assert_eq!(last, Some([43.0, 20.0, 63.0, 40.0]));
    assert_eq!(tracker.step(&mut seg, &frame).unwrap()[0].status, TrackStatus::Held { missed: 2 });
    let lost = tracker.step(&mut seg, &frame).unwrap();
    assert_eq!(lost[0].status, TrackStatus::Lost);
    assert!(bounding_box(&lost[0].mask).is_none());
    // A new episode starts from its own boxes.
    tracker.reset();
    assert!(tracker.step(&mut seg, &frame).is_err());
    tracker.start(&as_prompts(&[[0.0, 0.0, 119.0, 59.0]]));
    let mut seg = MovingSquare { step: 0, visible: 1 };
    assert_eq!(tracker.step(&mut seg, &frame).unwrap()[0].status, TrackStatus::Tracked);
    assert!(Tracker::new(TrackingConfig { box_margin: f32::NAN, ..Default::default() }).is_err());
}

/// A stand-in segmenter that gives, at each step, the listed (rectangle x0, y0, x1, y1; IoU prediction) per
/// prompt, whatever the prompt.
struct Scripted {
    steps: Vec<Vec<([u32; 4], f32)>>,
    at: usize,
}

impl PromptSegmenter for Scripted {
    fn segment(&mut self, frame: &RgbImage, prompts: &[Prompt]) -> imitdiff::Result<Vec<Segmentation>> {
        let step = &self.steps[self.at];
        self.at += 1;
        Ok(step[..prompts.len()]
            .iter()
            .map(|&([x0, y0, x1, y1], iou)| {
                let inside = |x: u32, y: u32| (x0..x1).contains(&x) && (y0..y1).contains(&y);
                let (w, h) = frame.dimensions();
                let logits: Vec<f32> = (0..w * h).map(|p| if inside(p % w, p / w) { 1.0 } else { -1.0 }).collect();
                let mask = GrayImage::from_fn(w, h, |x, y| image::Luma([if inside(x, y) { 255 } else { 0 }]));
                Segmentation { mask, logits, iou }
            })
            .collect())
    }
}

#[test]
fn an_object_takes_its_first_mask_whatever_its_iou_then_holds_good_ones_against_unsure_ones() {
    let frame = RgbImage::new(40, 30);
    let unsure = ([5, 5, 15, 15], 0.3);
    let sure = ([6, 5, 16, 15], 0.8);
    let mut seg = Scripted { steps: vec![vec![unsure], vec![sure], vec![unsure]], at: 0 };
    let mut tracker = Tracker::new(TrackingConfig::default()).unwrap();
    tracker.start(&as_prompts(&[[4.0, 4.0, 16.0, 16.0]]));
    // The first mask is taken though its IoU is below min_iou: holding would leave the object with no mask.
    let first = tracker.step(&mut seg, &frame).unwrap();
    assert_eq!((first[0].status, first[0].iou), (TrackStatus::Tracked, 0.3));
    assert_eq!(tracker.step(&mut seg, &frame).unwrap()[0].status, TrackStatus::Tracked);
    // Once it has a good mask, an unsure one is not taken: the good one is held.
    let third = tracker.step(&mut seg, &frame).unwrap();
    assert_eq!(third[0].status, TrackStatus::Held { missed: 1 });
    assert_eq!(bounding_box(&third[0].mask), Some([6.0, 5.0, 16.0, 15.0]));
}

#[test]
fn grow_masks_dilates_every_mask_by_a_cross_a_pixel() {
    let frame = RgbImage::new(40, 30);
    let cfg = TrackingConfig { grow_masks: 2, ..Default::default() };
    let mut tracker = Tracker::new(cfg).unwrap();
    tracker.start(&as_prompts(&[[4.0, 4.0, 16.0, 16.0], [0.0, 0.0, 5.0, 5.0]]));
    let mut seg = Scripted { steps: vec![vec![([10, 10, 20, 20], 0.9), ([0, 0, 1, 1], 0.9)]], at: 0 };
    let out = tracker.step(&mut seg, &frame).unwrap();
    // A 10 x 10 square grown twice by a cross: two rows or columns on each side, less the corners' 1 + 2 pixels.
    let count = |m: &GrayImage| m.pixels().filter(|p| p[0] == 255).count();
    assert_eq!(count(&out[0].mask), 14 * 14 - 4 * 3);
    assert_eq!(bounding_box(&out[0].mask), Some([8.0, 8.0, 22.0, 22.0]));
    // At the frame's corner the growth is clipped: the pixels within 2 steps of (0, 0).
    assert_eq!(count(&out[1].mask), 6);
    let bad = Tracker::new(TrackingConfig { grow_masks: 65, ..Default::default() }).err().unwrap();
    assert!(bad.to_string().contains("segmenter.tracking.grow_masks"), "{bad}");
}

#[test]
fn the_real_segmenter_drives_the_tracker() {
    let (mut seg, _) = random_weights(|w| Segmenter::load(small_segmenter_config(), w, BackendChoice::Cpu));
    let mut tracker = Tracker::new(seg.config().tracking.clone()).unwrap();
    tracker.start(&as_prompts(&[[10.0, 5.0, 60.0, 40.0]]));
    let frame = test_frame();
    for _ in 0..3 {
        let out = tracker.step(&mut seg, &frame).unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].mask.dimensions(), (100, 60));
        let c = out[0].prompt.coords();
        assert!(c.len() == 4 && c.iter().all(|v| v.is_finite()) && c[2] <= 100.0 && c[3] <= 60.0);
    }
    // Masks found elsewhere (a policy's batch of cameras) must be one per prompt, each the frame's size.
    let mut small = seg.segment(&frame, &tracker.next_prompts()).unwrap();
    assert!(matches!(tracker.update(&frame, Vec::new()), Err(Error::Input { .. })));
    small[0].mask = GrayImage::new(10, 10);
    match tracker.update(&frame, small) {
        Err(Error::Input { msg, .. }) => assert!(msg.contains("(10, 10) mask for a (100, 60) frame"), "{msg}"),
        other => panic!("{other:?}"),
    }
}

/// The tiny test policy with a random segmenter beside it, in a fresh directory.
fn policy_with_segmenter(test: &str) -> tempfile::TempDir {
    let dir = tempfile::Builder::new().prefix(&format!("imitdiff-test-{test}-")).tempdir().unwrap();
    let tiny = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_policy");
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(tiny.join(f), dir.path().join(f)).unwrap();
    }
    let cfg = small_segmenter_config();
    let (_, bytes) = random_weights(|w| Segmenter::load(cfg.clone(), w, BackendChoice::Cpu));
    std::fs::write(dir.path().join("segmenter.safetensors"), bytes).unwrap();
    std::fs::write(dir.path().join("segmenter.json"), serde_json::to_string(&cfg).unwrap()).unwrap();
    dir
}

/// One box prompt per object.
fn as_prompts(boxes: &[[f32; 4]]) -> Vec<Prompt> {
    boxes.iter().map(|&b| Prompt::Box(b)).collect()
}

fn observation(masks: [Masks; 2]) -> Observation {
    let cameras = masks.into_iter().map(|masks| CameraObservation { frame: test_frame(), masks }).collect();
    Observation { cameras, state: vec![0.0; 5] }
}

#[test]
fn a_policy_with_a_segmenter_tracks_from_boxes_and_acts_on_its_masks() {
    let dir = policy_with_segmenter("tracks-from-boxes");
    let mut policy = Policy::load(dir.path(), BackendChoice::Cpu).unwrap();
    assert!(policy.has_segmenter());
    let boxes = vec![[10.0, 5.0, 60.0, 40.0], [30.0, 10.0, 90.0, 50.0]];
    // Tracking before any boxes is refused, and a failed step leaves the trackers as they were.
    let err = policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).unwrap_err();
    assert!(err.to_string().contains("give its prompts"), "{err}");
    let mut bad = observation([Masks::Prompts(as_prompts(&boxes)), Masks::Objects(vec![])]);
    bad.state[0] = f32::NAN;
    assert!(policy.act(&bad).is_err());
    assert!(policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).is_err());
    // The first step segments the boxes; later steps track them.
    policy.set_seed(3);
    let first = policy.act(&observation([Masks::Prompts(as_prompts(&boxes)), Masks::Objects(vec![])])).unwrap();
    assert_eq!(first.objects.len(), 2);
    assert!(first.objects[1].is_empty());
    assert_eq!(first.objects[0].len(), 2);
    let set: usize = first.objects[0].iter().map(|o| o.mask.pixels().filter(|p| p[0] > 0).count()).sum();
    assert!(set > 0, "the random segmenter's masks should show");
    for (o, b) in first.objects[0].iter().zip(&boxes) {
        assert_eq!((o.status, o.prompt), (TrackStatus::Tracked, Prompt::Box(*b)));
    }
    let next = policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).unwrap();
    assert_eq!(next.objects[0].len(), 2);
    assert!(policy.timings().segment > std::time::Duration::ZERO, "the segmenter's time is a stage of its own");
    // The step acted on the segmenter's masks: a fresh policy given those masks as the observation's acts alike.
    let mut given = Policy::load(dir.path(), BackendChoice::Cpu).unwrap();
    given.set_seed(3);
    let masks = first.objects[0].iter().map(|o| o.mask.clone()).collect();
    let same = given.act(&observation([Masks::Objects(masks), Masks::Objects(vec![])])).unwrap();
    // Within rounding: the step composed its mask image in its input stage's graph, the fresh policy on the host.
    let e = nmse(&same.actions, &first.actions).sqrt();
    assert!(e <= 1e-5, "actions rel L2 {e:.2e}");
    assert_eq!(given.timings().segment, std::time::Duration::ZERO, "masks given: nothing segmented");
    assert!(same.objects.iter().all(Vec::is_empty));
    // ... and not alike without them.
    given.reset();
    given.set_seed(3);
    let without = given.act(&observation([Masks::Objects(vec![]), Masks::Objects(vec![])])).unwrap();
    assert_ne!(without.actions, first.actions);
    // A new episode forgets what was tracked.
    policy.reset();
    assert!(policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).is_err());
    // A box that is not one inside the frame is refused, naming the camera and the object; nothing is tracked.
    let camera = policy.config().cameras[0].clone();
    for (bad, what) in [
        ([5.0, 5.0, 5.0, 9.0], "empty or inverted"),
        ([50.0, 5.0, 20.0, 9.0], "empty or inverted"),
        ([90.0, 5.0, 101.0, 9.0], "outside the 100 x 60 frame"),
        ([-1.0, 5.0, 20.0, 9.0], "outside the 100 x 60 frame"),
        ([f32::NAN, 0.0, 1.0, 1.0], "not finite"),
    ] {
        let err = policy
            .act(&observation([Masks::Prompts(as_prompts(&[boxes[0], bad])), Masks::Objects(vec![])]))
            .unwrap_err();
        match &err {
            Error::Input { name, msg } => {
                assert!(*name == format!("{camera}.prompts[1]") && msg.contains(what), "{err}")
            }
            other => panic!("{other}"),
        }
    }
    assert!(policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).is_err());
    // On the GPU, on the policy's own device.
    if common::gpu().is_some() {
        let mut on_gpu = Policy::load(dir.path(), BackendChoice::Gpu(AdapterChoice::Auto)).unwrap();
        on_gpu.set_seed(3);
        let g = on_gpu.act(&observation([Masks::Prompts(as_prompts(&boxes)), Masks::Objects(vec![])])).unwrap();
        let e = nmse(&g.actions, &first.actions).sqrt();
        let differ: usize = g.objects[0]
            .iter()
            .zip(&first.objects[0])
            .map(|(a, b)| a.mask.pixels().zip(b.mask.pixels()).filter(|(p, q)| p != q).count())
            .sum();
        println!("GPU against CPU: actions rel L2 {e:.2e}, {differ} mask pixels differ");
        assert!(e <= 1e-3 && differ <= 12);
        // The segmenter runs in the step's one submission, in its input stage. Up go the two prompts' tokens and the
        // tracker's thresholds and fallback masks in place of the camera's mask image (both steps upload both
        // frames, the other camera's mask image, the state and the noise); back come the grown masks, the choices
        // and the IoUs. All f32.
        let with = on_gpu.step_stats();
        on_gpu.reset();
        let masks = g.objects[0].iter().map(|o| o.mask.clone()).collect();
        on_gpu.act(&observation([Masks::Objects(masks), Masks::Objects(vec![])])).unwrap();
        let without = on_gpu.step_stats();
        let (d, lr, hw) = (256, on_gpu.config().perception.vit.image_size, 60 * 100);
        let up = |objects: usize| objects * (2 * d + 1 + hw);
        assert_eq!((without.submissions, with.submissions), (1, 1));
        assert!(with.dispatches > without.dispatches + 50, "{with:?} against {without:?}");
        assert_eq!(with.uploaded_bytes + 4 * (3 * lr * lr) as u64 - without.uploaded_bytes, 4 * up(2) as u64);
        assert_eq!(with.read_back_bytes - without.read_back_bytes, 4 * 2 * (hw + 2) as u64);
        // Both cameras segmented: still one submission, both frames in the segmenter's batch.
        on_gpu.reset();
        let both = observation([Masks::Prompts(as_prompts(&boxes)), Masks::Prompts(as_prompts(&boxes[..1]))]);
        let out = on_gpu.act(&both).unwrap();
        assert_eq!(out.objects.iter().map(Vec::len).collect::<Vec<_>>(), [2, 1]);
        let stats = on_gpu.step_stats();
        assert_eq!(stats.submissions, 1, "{stats:?}");
        assert_eq!(stats.uploaded_bytes + 4 * (2 * 3 * lr * lr) as u64 - without.uploaded_bytes, 4 * up(3) as u64);
        assert_eq!(stats.read_back_bytes - without.read_back_bytes, 4 * 3 * (hw + 2) as u64);
    }
}

#[test]
fn a_policy_with_a_segmenter_at_bf16_segments_and_acts_as_at_f32_within_rounding() {
    let dir = policy_with_segmenter("bf16");
    let config = dir.path().join("config.json");
    let mut edited: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config).unwrap()).unwrap();
    edited["cpu_precision"] = serde_json::json!("bf16");
    let bf16_dir = tempfile::Builder::new().prefix("imitdiff-test-bf16-edited-").tempdir().unwrap();
    for f in ["model.safetensors", "segmenter.json", "segmenter.safetensors"] {
        std::fs::copy(dir.path().join(f), bf16_dir.path().join(f)).unwrap();
    }
    std::fs::write(bf16_dir.path().join("config.json"), edited.to_string()).unwrap();
    let boxes = vec![[10.0, 5.0, 60.0, 40.0], [30.0, 10.0, 90.0, 50.0]];
    let mut runs = Vec::new();
    for d in [dir.path(), bf16_dir.path()] {
        let mut policy = Policy::load(d, BackendChoice::Cpu).unwrap();
        policy.set_seed(3);
        let first = policy.act(&observation([Masks::Prompts(as_prompts(&boxes)), Masks::Objects(vec![])])).unwrap();
        let next = policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).unwrap();
        runs.push((policy.backend_name(), first, next));
    }
    if !imitdiff::CpuPrecision::Bf16.runs_here() {
        // The config's bf16 fell back to f32: both runs are the same.
        assert!(!runs[1].0.contains("bf16"), "{}", runs[1].0);
        return;
    }
    assert!(runs[1].0.ends_with(", bf16)"), "{}", runs[1].0);
    for (step, (f32_step, bf16_step)) in [(&runs[0].1, &runs[1].1), (&runs[0].2, &runs[1].2)].into_iter().enumerate() {
        let e = nmse(&bf16_step.actions, &f32_step.actions).sqrt();
        let (differ, set): (usize, usize) = bf16_step.objects[0]
            .iter()
            .zip(&f32_step.objects[0])
            .map(|(a, b)| {
                let differ = a.mask.pixels().zip(b.mask.pixels()).filter(|(p, q)| p != q).count();
                (differ, b.mask.pixels().filter(|p| p[0] > 0).count())
            })
            .fold((0, 0), |(d, s), (a, b)| (d + a, s + b));
        println!("step {step}: bf16 against f32: actions rel L2 {e:.2e}, {differ} of {set} mask pixels differ");
        assert!(e <= 2e-2 && differ * 50 <= set.max(50), "step {step}: rel L2 {e:.2e}, {differ} of {set} differ");
    }
}

#[test]
fn a_policy_with_a_segmenter_tracks_from_points_and_refuses_bad_ones() {
    let dir = policy_with_segmenter("tracks-from-points");
    let mut policy = Policy::load(dir.path(), BackendChoice::Cpu).unwrap();
    let points = vec![Prompt::Point([30.0, 20.0]), Prompt::Point([60.0, 30.0])];
    let first = policy.act(&observation([Masks::Prompts(points.clone()), Masks::Objects(vec![])])).unwrap();
    for (o, p) in first.objects[0].iter().zip(&points) {
        assert_eq!(o.prompt, *p);
    }
    // A tracked object's next prompt is its mask's box; one whose mask was not taken keeps prompting its point.
    let next = policy.act(&observation([Masks::Track, Masks::Objects(vec![])])).unwrap();
    for (before, o) in first.objects[0].iter().zip(&next.objects[0]) {
        match before.status {
            TrackStatus::Tracked => assert!(matches!(o.prompt, Prompt::Box(_)), "{:?}", o.prompt),
            _ => assert_eq!(o.prompt, before.prompt),
        }
    }
    // Boxes and points mix, one per object.
    let mixed = vec![Prompt::Box([10.0, 5.0, 60.0, 40.0]), Prompt::Point([60.0, 30.0])];
    let out = policy.act(&observation([Masks::Prompts(mixed), Masks::Objects(vec![])])).unwrap();
    assert_eq!(out.objects[0].len(), 2);
    let camera = policy.config().cameras[0].clone();
    for (bad, what) in [
        ([100.0, 5.0], "outside the 100 x 60 frame"),
        ([5.0, -0.5], "outside the 100 x 60 frame"),
        ([5.0, f32::INFINITY], "not finite"),
    ] {
        let prompts = vec![points[0], Prompt::Point(bad)];
        let err = policy.act(&observation([Masks::Prompts(prompts), Masks::Objects(vec![])])).unwrap_err();
        match &err {
            Error::Input { name, msg } => {
                assert!(*name == format!("{camera}.prompts[1]") && msg.contains(what), "{err}")
            }
            other => panic!("{other}"),
        }
    }
}

#[test]
fn boxes_for_a_policy_without_a_segmenter_are_refused() {
    let tiny = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_policy");
    let mut policy = Policy::load(tiny, BackendChoice::Cpu).unwrap();
    assert!(!policy.has_segmenter());
    let err = policy
        .act(&observation([Masks::Prompts(as_prompts(&[[0.0, 0.0, 5.0, 5.0]])), Masks::Objects(vec![])]))
        .unwrap_err();
    assert!(matches!(err, Error::Input { .. }) && err.to_string().contains("segmenter.json"), "{err}");
    // A broken segmenter config fails the load, naming the file.
    let dir = policy_with_segmenter("broken-segmenter");
    std::fs::write(dir.path().join("segmenter.json"), "{\"encoder\": 3}").unwrap();
    match Policy::load(dir.path(), BackendChoice::Cpu) {
        Err(Error::Policy { path, .. }) => assert!(path.ends_with("segmenter.json"), "{path}"),
        other => panic!("{:?}", other.map(|_| ())),
    }
}

#[test]
fn imitdiff_run_takes_boxes_and_reports_and_saves_the_masks_it_used() {
    let dir = policy_with_segmenter("cli-boxes");
    let frame = dir.path().join("frame.png");
    test_frame().save(&frame).unwrap();
    let (policy, frame) = (dir.path().to_str().unwrap(), format!("{}", frame.display()));
    let masks_dir = dir.path().join("masks");
    let run = |extra: &[&str]| {
        let mut args = vec!["run", "--policy", policy, "--backend", "cpu", "--state", "0,0,0,0,0"];
        let (left, right) = (format!("left={frame}"), format!("right={frame}"));
        args.extend(["--image", left.as_str(), "--image", right.as_str()]);
        args.extend(extra);
        std::process::Command::new(env!("CARGO_BIN_EXE_imitdiff")).args(&args).output().unwrap()
    };
    let saved = masks_dir.to_str().unwrap();
    let out = run(&["--box", "left=10,5,60,40", "--box", "left=30,10,90,50", "--save-masks", saved]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let left = json["objects"]["left"].as_array().unwrap();
    assert_eq!(left.len(), 2);
    assert!(json["objects"].get("right").is_none());
    for (k, o) in left.iter().enumerate() {
        assert_eq!((o["status"].as_str(), o["missed"].as_u64()), (Some("tracked"), Some(0)));
        let png = image::open(masks_dir.join(format!("left-{k}.png"))).unwrap().to_luma8();
        assert_eq!(png.pixels().filter(|p| p[0] != 0).count() as u64, o["mask_pixels"].as_u64().unwrap());
    }
    assert_eq!(left[0]["prompt"], serde_json::json!([10.0, 5.0, 60.0, 40.0]));
    let out = run(&["--box", "left=1,2,3", "--box", "right=0,0,9,9"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("is not CAMERA=x0,y0,x1,y1"));
    let out = run(&["--point", "left=20,30", "--point", "left=70,40"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["objects"]["left"][1]["prompt"], serde_json::json!([70.0, 40.0]));
    let out = run(&["--point", "left=20,30", "--box", "left=1,2,3,4"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("give one kind per camera"));
    let out = run(&["--point", "left=20"]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("is not CAMERA=x,y"));
    let mask = format!("left={frame}");
    let out = run(&["--box", "left=1,2,3,4", "--mask", mask.as_str()]);
    assert!(
        !out.status.success()
            && String::from_utf8_lossy(&out.stderr).contains("masks or prompts (boxes or points), not both")
    );
}

#[test]
fn bench_times_a_step_from_first_step_boxes_apart_from_one_with_masks() {
    let dir = policy_with_segmenter("bench-boxes");
    let args = ["bench", "--policy", dir.path().to_str().unwrap(), "--backend", "cpu", "--iters", "2", "--json"];
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_imitdiff")).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let stage = |key: &str, name: &str| {
        let rows = r[key].as_array().unwrap_or_else(|| panic!("no {key} in {r}"));
        rows.iter().find(|s| s["name"] == name).unwrap()["median_ms"].as_f64().unwrap()
    };
    // The observation's masks (bench's synthetic one: a square per camera) give no segment stage; as boxes at the
    // first step and tracking after, the segmenter's time is its own stage and part of the total.
    assert_eq!(stage("stages", "segment"), 0.0);
    let segment = stage("stages_from_boxes", "segment");
    assert!(segment > 0.0 && stage("stages_from_boxes", "total") > segment, "{r}");
}

#[test]
fn demo_draws_the_segmented_masks_and_observation_files_take_boxes() {
    let dir = policy_with_segmenter("demo-boxes");
    test_frame().save(dir.path().join("frame.png")).unwrap();
    let obs = serde_json::json!({
        "state": [0.0, 0.0, 0.0, 0.0, 0.0],
        "cameras": {"left": {"frame": "frame.png", "boxes": [[10.0, 5.0, 60.0, 40.0]]}, "right": {"frame": "frame.png"}}
    });
    let obs_path = dir.path().join("observation.json");
    std::fs::write(&obs_path, obs.to_string()).unwrap();
    let imitdiff =
        |args: &[&str]| std::process::Command::new(env!("CARGO_BIN_EXE_imitdiff")).args(args).output().unwrap();
    let (policy, obs) = (dir.path().to_str().unwrap(), obs_path.to_str().unwrap());
    let out = imitdiff(&["run", "--policy", policy, "--backend", "cpu", "--obs", obs]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["objects"]["left"].as_array().unwrap().len(), 1);
    // demo --box replaces the file's prompts for that camera; the picture is written.
    let picture = dir.path().join("demo.png");
    let args = ["demo", "--policy", policy, "--backend", "cpu", "--obs", obs, "--box", "left=0,0,50,30"];
    let out = imitdiff(&[&args[..], &["--box", "left=40,20,99,59", "--out", picture.to_str().unwrap()]].concat());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("wrote"), "{text}");
    assert!(image::open(&picture).unwrap().width() >= 640);
}

/// IoU of two masks (non-zero = object).
fn mask_iou(a: &GrayImage, b: &GrayImage) -> f64 {
    let (mut inter, mut union) = (0usize, 0usize);
    for (p, q) in a.pixels().zip(b.pixels()) {
        inter += (p[0] > 0 && q[0] > 0) as usize;
        union += (p[0] > 0 || q[0] > 0) as usize;
    }
    inter as f64 / union.max(1) as f64
}

/// The segmenter shipped in weights/ (trained by tools/train/train_segmenter.py) finds the task objects of the demo
/// policy's sample observation, an episode it was not trained on, from their ground-truth boxes; alike on the GPU.
#[test]
fn the_shipped_segmenter_finds_the_sample_observations_objects() {
    let dir = std::path::Path::new("weights/demo");
    let cfg: SegmenterConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("segmenter.json")).unwrap()).unwrap();
    let open = || WeightFile::open(dir.join("segmenter.safetensors")).unwrap();
    let mut cpu = Segmenter::load(cfg.clone(), open(), BackendChoice::Cpu).unwrap();
    // On the GPU at f32 and, where the adapter has SHADER_F16, f16 storage (as a policy with gpu_precision f16).
    let mut gpus: Vec<(Precision, Segmenter)> = Vec::new();
    if let Some(gpu) = common::gpu() {
        for precision in [Precision::F32, Precision::F16].into_iter().filter(|&p| gpu.supports(p)) {
            gpus.push((precision, Segmenter::on(cfg.clone(), open(), Some(gpu.clone()), precision).unwrap()));
        }
    }
    let sample = dir.join("sample");
    let mut checked = 0;
    for (camera, objects) in [("front", ["button", "buttonbox"]), ("wrist", ["button", "buttonbox"])] {
        let frame = image::open(sample.join(format!("{camera}.png"))).unwrap().to_rgb8();
        let truths: Vec<GrayImage> = objects
            .iter()
            .map(|o| image::open(sample.join(format!("{camera}_{o}.png"))).unwrap().to_luma8())
            .filter(|m| m.pixels().filter(|p| p[0] > 0).count() >= 4) // in view
            .collect();
        if truths.is_empty() {
            continue;
        }
        let boxes: Vec<[f32; 4]> = truths.iter().map(|m| bounding_box(m).unwrap()).collect();
        let found = cpu.segment(&frame, &as_prompts(&boxes)).unwrap();
        for (k, (s, truth)) in found.iter().zip(&truths).enumerate() {
            let iou = mask_iou(&s.mask, truth);
            println!("{camera} object {k}: IoU {iou:.3} with the ground truth, predicted {:.3}", s.iou);
            assert!(iou >= 0.8, "{camera} object {k}: IoU {iou:.3}");
            checked += 1;
        }
        for (precision, gpu) in &mut gpus {
            for (k, (g, c)) in gpu.segment(&frame, &as_prompts(&boxes)).unwrap().iter().zip(&found).enumerate() {
                let same = mask_iou(&g.mask, &c.mask);
                println!("{camera} object {k}: GPU ({precision}) mask against CPU mask IoU {same:.4}");
                assert!(same >= 0.99, "{camera} object {k}: GPU ({precision}) and CPU masks differ (IoU {same:.4})");
            }
        }
    }
    assert!(checked >= 2, "the sample shows {checked} objects");
}

/// The tracker's choice in a graph (a policy's segmenter stage) against the tracker on the host: the same masks
/// grown, the same ones taken, held and lost, over steps with sure, unsure, empty and NaN results.
#[test]
fn the_trackers_choice_in_a_graph_matches_the_host_on_both_backends() {
    let (w, h, objects) = (40u32, 30u32, 4usize);
    let frame = RgbImage::new(w, h);
    let cfg = TrackingConfig { hold_steps: 1, grow_masks: 2, ..Default::default() };
    let mut g = Graph::new();
    let dims = [objects, 1, h as usize, w as usize];
    let logits = g.input("logits", dims).unwrap();
    let iou = g.input("iou", [objects, 1]).unwrap();
    let thresholds = g.input("thresholds", [objects, 1]).unwrap();
    let fallbacks = g.input("fallbacks", dims).unwrap();
    let (grown, taken, shown) = declare_choice(&mut g, logits, iou, thresholds, fallbacks, cfg.grow_masks).unwrap();
    for t in [grown, taken, shown] {
        g.output(t);
    }
    let mut exes: Vec<(&str, Box<dyn Executable>)> = vec![("cpu", Box::new(CpuExecutable::new(g.clone()).unwrap()))];
    if let Some(gpu) = common::gpu() {
        exes.push(("gpu", Box::new(gpu.load(g, GpuOptions { poison: true, ..Default::default() }).unwrap())));
    }
    for (backend, exe) in &mut exes {
        let mut tracker = Tracker::new(cfg.clone()).unwrap();
        tracker.start(&vec![Prompt::Box([2.0, 2.0, 20.0, 20.0]); objects]);
        let mut rng = imitdiff::tensor::Rng::new(11);
        let mut statuses = Vec::new();
        for step in 0..5 {
            // Object 1 unsure from step 1, object 2 empty at steps 1 and 2, object 3 unsure at step 3.
            let ious = [0.9, if step == 0 { 0.9 } else { 0.3 }, 0.8, if step == 3 { -0.5 } else { 0.7 }];
            let noise = Tensor::randn(dims, 1.0, &mut rng);
            let segs: Vec<Segmentation> = (0..objects)
                .map(|k| {
                    let mut logits = noise.data[k * (w * h) as usize..][..(w * h) as usize].to_vec();
                    logits.iter_mut().for_each(|v| *v = if k == 2 && (1..3).contains(&step) { -1.0 } else { *v - 1.2 });
                    let on = logits.iter().map(|&v| if v > 0.0 { 255 } else { 0 }).collect();
                    Segmentation { mask: GrayImage::from_raw(w, h, on).unwrap(), logits, iou: ious[k] }
                })
                .collect();
            let as_01 = |ms: &[GrayImage]| -> Vec<f32> {
                ms.iter().flat_map(|m| m.as_raw().iter().map(|&v| (v > 0) as u8 as f32)).collect()
            };
            let inputs = [
                Tensor::new(dims, segs.iter().flat_map(|s| s.logits.clone()).collect()).unwrap(),
                Tensor::new([objects, 1], ious.to_vec()).unwrap(),
                Tensor::new([objects, 1], tracker.thresholds()).unwrap(),
                Tensor::new(dims, as_01(&tracker.fallbacks(w, h))).unwrap(),
            ];
            let out = exe.run(&inputs).unwrap();
            let pixels = (w * h) as usize;
            let found = (0..objects)
                .map(|k| {
                    let on = out[0].data[k * pixels..][..pixels].iter().map(|&v| if v > 0.5 { 255 } else { 0 });
                    (GrayImage::from_raw(w, h, on.collect()).unwrap(), ious[k], out[1].data[k] > 0.5)
                })
                .collect();
            let mut on_host = tracker.clone();
            let want = on_host.update(&frame, segs).unwrap();
            let got = tracker.record(&frame, found).unwrap();
            assert_eq!(got, want, "{backend}, step {step}");
            let shown: Vec<GrayImage> = want.iter().map(|o| o.mask.clone()).collect();
            assert_eq!(out[2].data, as_01(&shown), "{backend}, step {step}: the masks shown");
            statuses.push(got.iter().map(|o| o.status.name()).collect::<Vec<_>>());
        }
        // Every kind of outcome came up: held (objects 1 and 3 unsure, object 2 empty), then lost.
        assert_eq!(statuses[1], ["tracked", "held", "held", "tracked"], "{backend}");
        assert_eq!(statuses[2], ["tracked", "lost", "lost", "tracked"], "{backend}");
        assert_eq!(statuses[3], ["tracked", "lost", "lost", "held"], "{backend}");
    }
}

/// A policy keeps a segmenter stage per list of frame shapes, at most 8: frames of ten sizes in turn, then the
/// first size again, are each segmented and tracked, and a size seen before gives what it gave then.
#[test]
fn frames_of_many_sizes_each_get_a_stage_within_the_bound() {
    let dir = policy_with_segmenter("many-sizes");
    let mut policy = Policy::load(dir.path(), BackendChoice::Cpu).unwrap();
    let frame = |w: u32, h: u32| RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 5) as u8, (y * 7) as u8, 90]));
    let step = |policy: &mut Policy, w: u32, masks: Masks| {
        let cameras = vec![
            CameraObservation { frame: frame(w, 40), masks },
            CameraObservation { frame: test_frame(), masks: Masks::Objects(vec![]) },
        ];
        policy.act(&Observation { cameras, state: vec![0.0; 5] }).unwrap()
    };
    let start = |policy: &mut Policy, w: u32| {
        policy.reset();
        policy.set_seed(5);
        let first = step(policy, w, Masks::Prompts(as_prompts(&[[2.0, 2.0, 30.0, 30.0]])));
        let next = step(policy, w, Masks::Track);
        assert_eq!((first.objects[0].len(), next.objects[0].len()), (1, 1));
        assert_eq!(first.objects[0][0].mask.dimensions(), (w, 40));
        (first, next)
    };
    let (first, next) = start(&mut policy, 50);
    for w in 51..60 {
        start(&mut policy, w);
    }
    let (again, again_next) = start(&mut policy, 50);
    assert_eq!((again.actions, again_next.actions), (first.actions, next.actions));
    assert_eq!(again.objects, first.objects);
}
