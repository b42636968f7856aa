//! Segment and track the task objects on the runtime: MobileSAM (`model::tiny_vit`, `model::sam`) prompted with one
//! box or one point per object, and a tracker that turns each step's mask into the next step's box prompt (`track`).
//!
//! One graph on the segmenter's backend takes the frames as they are and does all of it: SAM's preprocessing (the
//! longest side resized to the model's input, SAM's pixel mean and std, zero padding to the square), the image
//! encoder, the mask decoder for every object's prompt (its tokens made on the host), and the upsampling of the
//! low-resolution masks to the frame as SAM does (to the input square, the padding cropped, to the frame); the host
//! thresholds them at 0. A policy adds the tracker's
//! choice and the mask image to the same graph ([`track::declare_choice`]), so its step stays on the device.
//!
//! Not like SAM: the frame is resized with the runtime's bilinear rule (PyTorch's align_corners=False, no
//! antialiasing), where SAM resizes through PIL; the masks match SAM's for SAM's own preprocessed input
//! (tests/segmenter.rs), and differ slightly for a raw frame.

pub mod track;

use crate::backend::gpu::{Precision, StepStats};
use crate::backend::DispatchTime;
use crate::error::{Error, Result};
use crate::graph::{Graph, TensorId};
use crate::model::sam::{MaskDecoder, PointLabel, PromptEncoder, SamDecoderConfig};
use crate::model::tiny_vit::{TinyVit, TinyVitConfig, EMBED_DIM};
use crate::model::weights::WeightFile;
use crate::policy::{open_gpu, BackendChoice};
use crate::tensor::Tensor;
use crate::{CpuExecutable, Executable, Gpu, GpuOptions};
use image::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
pub use track::{PromptSegmenter, TrackStatus, TrackedObject, Tracker, TrackingConfig};

/// SAM's pixel normalisation (ImageNet's, in 0..255 units).
const PIXEL_MEAN: [f32; 3] = [123.675, 116.28, 103.53];
const PIXEL_STD: [f32; 3] = [58.395, 57.12, 57.375];
/// Objects one call may segment in a frame.
pub const MAX_OBJECTS: usize = 64;
/// Frames one run of the graph segments together (one GPU submission); more run as several.
pub const MAX_FRAMES: usize = 16;

/// Executables a cache keeps built for frame shapes (a `Segmenter`'s, a policy's segmenter stages); past it they
/// are all dropped and rebuilt as needed, so frames whose sizes keep changing cannot pile them up.
pub(crate) const MAX_BUILT: usize = 8;

/// Inserts into a cache of [`MAX_BUILT`] executables, emptying it first when full.
pub(crate) fn insert_bounded<K: std::hash::Hash + Eq, V>(cache: &mut HashMap<K, V>, key: K, value: V) {
    if cache.len() >= MAX_BUILT {
        cache.clear();
    }
    cache.insert(key, value);
}

/// One frame's part of a segmenter graph: its size and its number of objects.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FrameShape {
    pub width: usize,
    pub height: usize,
    pub objects: usize,
}

/// One frame and the prompts of the objects to segment in it.
pub type FramePrompts<'a> = (&'a RgbImage, &'a [Prompt]);
/// A frame's (height, width) once its longest side is resized to the segmenter's input.
type ResizedSide = (usize, usize);

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SegmenterConfig {
    pub encoder: TinyVitConfig,
    pub decoder: SamDecoderConfig,
    #[serde(default)]
    pub tracking: TrackingConfig,
}

impl SegmenterConfig {
    /// MobileSAM as published (1024 px input).
    pub fn mobile_sam() -> SegmenterConfig {
        SegmenterConfig {
            encoder: TinyVitConfig::mobile_sam(),
            decoder: SamDecoderConfig::sam(),
            tracking: TrackingConfig::default(),
        }
    }

    pub fn validate(&self) -> Result<()> {
        self.encoder.validate()?;
        self.decoder.validate()?;
        self.tracking.validate()?;
        let (e, d) = (&self.encoder, &self.decoder);
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("segmenter.{field}"), msg });
        if d.embed_dim != EMBED_DIM {
            return bad(
                "decoder.embed_dim",
                format!("must be the encoder's neck width {EMBED_DIM}, got {}", d.embed_dim),
            );
        }
        if d.image_size != e.image_size || d.embedding_side != e.embedding_side() {
            return bad(
                "decoder.image_size",
                format!(
                    "image_size {} and embedding_side {} must be the encoder's {} and {}",
                    d.image_size,
                    d.embedding_side,
                    e.image_size,
                    e.embedding_side()
                ),
            );
        }
        Ok(())
    }
}

/// One object's mask in the frame, with the decoder's prediction of its IoU.
#[derive(Clone, Debug)]
pub struct Segmentation {
    /// 255 inside the object (where the logit is above 0), 0 outside; the frame's size.
    pub mask: GrayImage,
    /// The mask's logits upsampled to the frame, row-major.
    pub logits: Vec<f32>,
    pub iou: f32,
}

/// A box (x0, y0, x1, y1) in pixels; x0 < x1 and y0 < y1, inside the frame.
pub type BoxPrompt = [f32; 4];

/// What marks one object in a frame, in frame pixels: a box, or one point on the object (x, y: the pixel's column
/// and row; SAM's foreground point, with its padding point).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Prompt {
    Box(BoxPrompt),
    Point([f32; 2]),
}

impl Prompt {
    /// Why this is not a prompt for a `width` x `height` frame, if it is not ([`check_box`]; a point must be finite
    /// and inside the frame).
    pub fn check(&self, width: u32, height: u32) -> std::result::Result<(), String> {
        match self {
            Prompt::Box(b) => check_box(b, width, height),
            Prompt::Point(p) if !p.iter().all(|v| v.is_finite()) => Err(format!("{p:?} is not finite")),
            Prompt::Point(p) if p[0] < 0.0 || p[1] < 0.0 || p[0] >= width as f32 || p[1] >= height as f32 => {
                Err(format!("{p:?} is outside the {width} x {height} frame"))
            }
            Prompt::Point(_) => Ok(()),
        }
    }

    /// The coordinates: x0, y0, x1, y1 of a box, x, y of a point.
    pub fn coords(&self) -> &[f32] {
        match self {
            Prompt::Box(b) => b,
            Prompt::Point(p) => p,
        }
    }

    fn scaled(&self, sx: f32, sy: f32) -> Prompt {
        match *self {
            Prompt::Box(b) => Prompt::Box([b[0] * sx, b[1] * sy, b[2] * sx, b[3] * sy]),
            Prompt::Point(p) => Prompt::Point([p[0] * sx, p[1] * sy]),
        }
    }
}

/// Why `b` is not a box prompt for a `width` x `height` frame, if it is not: its corners must be finite, span a
/// non-empty box (x0 < x1, y0 < y1) and lie inside the frame.
pub fn check_box(b: &BoxPrompt, width: u32, height: u32) -> std::result::Result<(), String> {
    if !b.iter().all(|v| v.is_finite()) {
        return Err(format!("{b:?} is not finite"));
    }
    if !(b[0] < b[2] && b[1] < b[3]) {
        return Err(format!("{b:?} is empty or inverted: give (x0, y0, x1, y1) with x0 < x1 and y0 < y1"));
    }
    if b[0] < 0.0 || b[1] < 0.0 || b[2] > width as f32 || b[3] > height as f32 {
        return Err(format!("{b:?} reaches outside the {width} x {height} frame"));
    }
    Ok(())
}

pub struct Segmenter {
    cfg: SegmenterConfig,
    weights: WeightFile,
    prompts: PromptEncoder,
    gpu: Option<Gpu>,
    /// How the GPU stores the segmenter's tensors.
    precision: Precision,
    /// One executable per list of frame shapes (the graph's shapes are static), with its dispatches on a GPU.
    exes: HashMap<Vec<FrameShape>, (Box<dyn Executable + Send>, usize)>,
    /// What its runs on a GPU moved since [`Segmenter::take_stats`].
    moved: StepStats,
}

impl Segmenter {
    /// The segmenter of `cfg` with MobileSAM's tensors (`image_encoder.*`, `prompt_encoder.*`, `mask_decoder.*`, as
    /// tools/train/convert_mobile_sam.py writes them) on `backend`. Every weight is checked here, once.
    pub fn load(cfg: SegmenterConfig, weights: WeightFile, backend: BackendChoice) -> Result<Segmenter> {
        Self::on(cfg, weights, open_gpu(backend)?, Precision::F32)
    }

    /// [`Segmenter::load`] on a device already open (a policy's) with its tensors stored at `precision`, or on the
    /// CPU backend for None.
    pub fn on(cfg: SegmenterConfig, weights: WeightFile, gpu: Option<Gpu>, precision: Precision) -> Result<Segmenter> {
        cfg.validate()?;
        let prompts = weights.read("prompt_encoder.", |r| PromptEncoder::declare(&cfg.decoder, r))?;
        let seg =
            Segmenter { cfg, weights, prompts, gpu, precision, exes: HashMap::new(), moved: StepStats::default() };
        let side = seg.cfg.encoder.image_size;
        seg.graph(&[FrameShape { width: side, height: side, objects: 1 }])?; // every weight checked
        Ok(seg)
    }

    pub fn config(&self) -> &SegmenterConfig {
        &self.cfg
    }

    pub fn backend_name(&self) -> String {
        match &self.gpu {
            Some(gpu) => format!("gpu ({})", gpu.label()),
            None => "cpu".into(),
        }
    }

    /// Declares the segmenter on `g` for `frames` (each a [3, h, w] tensor of `g` with values in 0..1, as
    /// [`frame_tensor`] makes it, and its shape) and `prompts` [objects, 2, 256] (a box's two corners, or a point
    /// and SAM's padding point; frame f's objects in turn, as [`Segmenter::prompt_tokens`] makes them). Per frame,
    /// the first mask token's logits upsampled to the frame as SAM postprocesses them (to the input square, the
    /// padding cropped, to the frame) [objects, 1, h, w], and its IoU prediction [objects, 1].
    pub fn declare(
        &self,
        g: &mut Graph,
        frames: &[(TensorId, FrameShape)],
        prompts: TensorId,
    ) -> Result<Vec<(TensorId, TensorId)>> {
        let s = self.cfg.encoder.image_size;
        let objects: Vec<usize> = frames.iter().map(|f| f.1.objects).collect();
        g.set_scope("segmenter.preprocess");
        let images =
            frames.iter().map(|&(frame, shape)| self.declare_input(g, frame, shape)).collect::<Result<Vec<_>>>()?;
        let image = if images.len() == 1 { images[0] } else { g.concat(&images, 0)? };
        let encoder = self.weights.read("image_encoder.", |r| TinyVit::declare(g, &self.cfg.encoder, r))?;
        let embedding = encoder.embed(g, image)?;
        let decoder = self.weights.read("mask_decoder.", |r| MaskDecoder::declare(g, &self.prompts, r))?;
        let (masks, iou) = decoder.decode(g, embedding, prompts, &objects)?;
        g.set_scope("segmenter.postprocess");
        let mut first = 0; // the frame's first object in the batch
        let mut out = Vec::with_capacity(frames.len());
        for &(_, f) in frames {
            let (rh, rw) = self.resized_side(f.height, f.width);
            let own = g.slice(masks, 0, first, first + f.objects)?;
            let logits = g.slice(own, 1, 0, 1)?;
            let square = g.resize_bilinear(logits, [s, s])?;
            let cropped = if rh < s { g.slice(square, 2, 0, rh)? } else { square };
            let cropped = if rw < s { g.slice(cropped, 3, 0, rw)? } else { cropped };
            let logits = g.resize_bilinear(cropped, [f.height, f.width])?;
            let own_iou = g.slice(iou, 0, first, first + f.objects)?;
            out.push((logits, g.slice(own_iou, 1, 0, 1)?));
            first += f.objects;
        }
        Ok(out)
    }

    /// SAM's preprocessing of one frame [3, h, w] (0..1) in a graph: the longest side resized to the input side
    /// S (bilinear), SAM's pixel mean and std, zero padding to [1, 3, S, S].
    fn declare_input(&self, g: &mut Graph, frame: TensorId, shape: FrameShape) -> Result<TensorId> {
        let s = self.cfg.encoder.image_size;
        let (h, w) = (shape.height, shape.width);
        let (rh, rw) = self.resized_side(h, w);
        let x = g.reshape(frame, [1, 3, h, w])?;
        let x = if (rh, rw) == (h, w) { x } else { g.resize_bilinear(x, [rh, rw])? };
        // (255 x - mean) / std: SAM's statistics are in 0..255 units.
        let scale = g.weight("pixel_scale", Tensor::new([3, 1, 1], PIXEL_STD.map(|d| 255.0 / d).to_vec())?)?;
        let shift = (0..3).map(|c| -PIXEL_MEAN[c] / PIXEL_STD[c]).collect();
        let shift = g.weight("pixel_shift", Tensor::new([3, 1, 1], shift)?)?;
        let x = g.mul(x, scale)?;
        let mut x = g.add(x, shift)?;
        if rw < s {
            let zeros = g.weight("padding", Tensor::new([1, 3, rh, s - rw], vec![0.0; 3 * rh * (s - rw)])?)?;
            x = g.concat(&[x, zeros], 3)?;
        }
        if rh < s {
            let zeros = g.weight("padding", Tensor::new([1, 3, s - rh, s], vec![0.0; 3 * (s - rh) * s])?)?;
            x = g.concat(&[x, zeros], 2)?;
        }
        Ok(x)
    }

    /// SAM's ResizeLongestSide.get_preprocess_shape: a frame's (height, width) once its longest side is the
    /// segmenter's input side.
    fn resized_side(&self, h: usize, w: usize) -> ResizedSide {
        let scale = self.cfg.encoder.image_size as f64 / h.max(w) as f64;
        (((h as f64 * scale) + 0.5) as usize, ((w as f64 * scale) + 0.5) as usize)
    }

    /// [`Segmenter::declare`]'s graph with its logits and IoUs as outputs, frame by frame. Inputs: each frame, then
    /// the prompt tokens.
    fn graph(&self, shapes: &[FrameShape]) -> Result<Graph> {
        let mut g = Graph::new();
        let frames = (shapes.iter().enumerate())
            .map(|(f, &shape)| Ok((g.input(&format!("frame{f}"), [3, shape.height, shape.width])?, shape)))
            .collect::<Result<Vec<_>>>()?;
        let objects = shapes.iter().map(|f| f.objects).sum::<usize>();
        let prompts = g.input("prompts", [objects, 2, self.cfg.decoder.embed_dim])?;
        for (logits, iou) in self.declare(&mut g, &frames, prompts)? {
            g.output(logits);
            g.output(iou);
        }
        Ok(g)
    }

    fn executable(&mut self, shapes: &[FrameShape]) -> Result<&mut Box<dyn Executable + Send>> {
        if !self.exes.contains_key(shapes) {
            let g = self.graph(shapes)?;
            let loaded: (Box<dyn Executable + Send>, usize) = match &self.gpu {
                Some(gpu) => {
                    let exe = gpu.load(g, GpuOptions { precision: self.precision, ..Default::default() })?;
                    let dispatches = exe.dispatch_count();
                    (Box::new(exe), dispatches)
                }
                None => (Box::new(CpuExecutable::new(g)?), 0),
            };
            insert_bounded(&mut self.exes, shapes.to_vec(), loaded);
        }
        Ok(&mut self.exes.get_mut(shapes).expect("inserted above").0)
    }

    /// What the segmenter's runs moved and dispatched on the GPU since the last call (nothing on the CPU backend):
    /// one submission a batch of [`Segmenter::segment_frames`], the frames and prompt tokens up, the logits and IoUs
    /// back.
    pub fn take_stats(&mut self) -> StepStats {
        std::mem::take(&mut self.moved)
    }

    /// SAM's input for `frame`, as the segmenter's graph makes it: [1, 3, S, S] normalised and zero-padded, and
    /// the resized frame's (height, width). For inspection: each call builds and runs that part alone on the CPU.
    pub fn preprocess(&self, frame: &RgbImage) -> Result<(Tensor, (usize, usize))> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if w == 0 || h == 0 {
            return Err(Error::Input { name: "frame".into(), msg: "is empty".into() });
        }
        let mut g = Graph::new();
        let input = g.input("frame", [3, h, w])?;
        let image = self.declare_input(&mut g, input, FrameShape { width: w, height: h, objects: 1 })?;
        g.output(image);
        let image = CpuExecutable::new(g)?.run(&[frame_tensor(frame)])?.remove(0);
        Ok((image, self.resized_side(h, w)))
    }

    /// The mask of each prompt's object in `frame` (SAM's single-mask output, the first mask token).
    pub fn segment(&mut self, frame: &RgbImage, prompts: &[Prompt]) -> Result<Vec<Segmentation>> {
        Ok(self.segment_frames(&[(frame, prompts)])?.remove(0))
    }

    /// [`Segmenter::segment`] of every frame's prompts, up to [`MAX_FRAMES`] frames a run of the graph (one GPU
    /// submission): a control step's cameras batched, so each dispatch covers them all.
    pub fn segment_frames(&mut self, frames: &[FramePrompts]) -> Result<Vec<Vec<Segmentation>>> {
        check_frames(frames)?;
        let mut result = Vec::with_capacity(frames.len());
        for batch in frames.chunks(MAX_FRAMES) {
            result.extend(self.segment_batch(batch)?);
        }
        Ok(result)
    }

    /// One run of the graph for at most [`MAX_FRAMES`] checked frames.
    fn segment_batch(&mut self, frames: &[FramePrompts]) -> Result<Vec<Vec<Segmentation>>> {
        let inputs = self.inputs(frames)?;
        let shapes = frame_shapes(frames);
        let out = self.executable(&shapes)?.run(&inputs)?;
        if self.gpu.is_some() {
            let bytes = |ts: &[Tensor]| ts.iter().map(|t| self.precision.bytes() * t.data.len() as u64).sum::<u64>();
            self.moved += StepStats {
                submissions: 1,
                dispatches: self.exes[&shapes].1,
                uploaded_bytes: bytes(&inputs),
                read_back_bytes: bytes(&out),
            };
        }
        let segmentation = |(logits, iou): (&Tensor, &Tensor), f: &FrameShape| {
            (0..f.objects)
                .map(|k| {
                    let logits = logits.data[k * f.height * f.width..][..f.height * f.width].to_vec();
                    let on = logits.iter().map(|&v| if v > 0.0 { 255 } else { 0 }).collect();
                    let mask = GrayImage::from_raw(f.width as u32, f.height as u32, on).expect("the frame's size");
                    Segmentation { mask, logits, iou: iou.data[k] }
                })
                .collect()
        };
        Ok(out.chunks_exact(2).zip(&shapes).map(|(o, f)| segmentation((&o[0], &o[1]), f)).collect())
    }

    /// [`Segmenter::segment_frames`]' device time per dispatch (or op, on the CPU) for each frame's prompts.
    pub fn profile(&mut self, frames: &[FramePrompts]) -> Result<Vec<DispatchTime>> {
        check_frames(frames)?;
        let mut times = Vec::new();
        for batch in frames.chunks(MAX_FRAMES) {
            let inputs = self.inputs(batch)?;
            times.extend(self.executable(&frame_shapes(batch))?.profile(&inputs)?);
        }
        Ok(times)
    }

    /// The inputs of [`Segmenter::graph`] for checked frames' prompts: each frame, then the prompt tokens.
    fn inputs(&self, frames: &[FramePrompts]) -> Result<Vec<Tensor>> {
        let mut inputs: Vec<Tensor> = frames.iter().map(|(frame, _)| frame_tensor(frame)).collect();
        inputs.push(self.prompt_tokens(frames)?);
        Ok(inputs)
    }

    /// The prompt tokens [objects, 2, 256] of checked frames' prompts, frame by frame, for [`Segmenter::declare`].
    pub fn prompt_tokens(&self, frames: &[FramePrompts]) -> Result<Tensor> {
        let d = self.cfg.decoder.embed_dim;
        let mut tokens = Vec::new();
        for &(frame, prompts) in frames {
            let (w, h) = (frame.width() as usize, frame.height() as usize);
            let (rh, rw) = self.resized_side(h, w);
            // Coordinates into the resized frame, as SAM's apply_boxes and apply_coords; each prompt is two tokens.
            let (sx, sy) = (rw as f32 / w as f32, rh as f32 / h as f32);
            for p in prompts {
                let t = match p.scaled(sx, sy) {
                    Prompt::Box(b) => self.prompts.embed_boxes(&[b])?,
                    Prompt::Point(p) => self.prompts.embed_points(&[vec![(p, PointLabel::Foreground)]])?,
                };
                tokens.extend_from_slice(&t.data);
            }
        }
        let objects = tokens.len() / (2 * d);
        Tensor::new([objects, 2, d], tokens)
    }
}

/// A frame as the segmenter's graph takes it: [3, h, w], each channel's pixels in 0..1.
pub fn frame_tensor(frame: &RgbImage) -> Tensor {
    let (w, h) = (frame.width() as usize, frame.height() as usize);
    let planes = (0..3).flat_map(|c| frame.pixels().map(move |p| p[c] as f32 / 255.0)).collect();
    Tensor::new([3, h, w], planes).expect("3 planes of the frame's pixels")
}

/// Why `frames` cannot be segmented, if they cannot: no frames, or a frame whose prompts are too few, too many or
/// not inside it. A single frame's culprits are named as they always were, a batch's by frame too.
fn check_frames(frames: &[FramePrompts]) -> Result<()> {
    if frames.is_empty() {
        return Err(Error::Input { name: "frames".into(), msg: "give at least one frame".into() });
    }
    for (f, &(frame, prompts)) in frames.iter().enumerate() {
        let name = |what: String| if frames.len() == 1 { what } else { format!("frame {f} {what}") };
        if prompts.is_empty() || prompts.len() > MAX_OBJECTS {
            return Err(Error::Input {
                name: name("prompts".into()),
                msg: format!("give 1 to {MAX_OBJECTS} prompts, got {}", prompts.len()),
            });
        }
        for (i, p) in prompts.iter().enumerate() {
            p.check(frame.width(), frame.height())
                .map_err(|msg| Error::Input { name: name(format!("prompt {i}")), msg })?;
        }
    }
    Ok(())
}

/// Each frame's shape: what an executable is keyed by.
pub fn frame_shapes(frames: &[FramePrompts]) -> Vec<FrameShape> {
    let shape =
        |(f, p): &FramePrompts| FrameShape { width: f.width() as usize, height: f.height() as usize, objects: p.len() };
    frames.iter().map(shape).collect()
}

impl PromptSegmenter for Segmenter {
    fn segment(&mut self, frame: &RgbImage, prompts: &[Prompt]) -> Result<Vec<Segmentation>> {
        Segmenter::segment(self, frame, prompts)
    }
}
