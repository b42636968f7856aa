//! Tracking by propagation (the paper's track step, done by the segmenter itself): per object, the first step's
//! prompt (a box or a point), then the last good mask's bounding box, widened by a margin, as the next step's box.
//! A mask that comes out empty, or whose predicted IoU is below a threshold, is not taken: the object keeps its last
//! good mask for up to `hold_steps` steps and is then reported lost, never silently. An object with no good mask yet
//! takes any mask that is not empty: there is nothing to hold, and its first prompt (a detector's or an operator's)
//! is the best guide it has. `reset` (or `start`) begins a new episode.
//!
//! A lost object is still segmented at every step, from its last prompt, and the result ignored: the segmenter's
//! graph keeps its shapes for the whole episode, so losing an object never builds a new one in mid-episode.
//!
//! The choice is one rule in two forms: [`Tracker::update`] on the host, and [`declare_choice`] in a policy's
//! graph, so a step on a GPU takes or holds its masks on the device; [`Tracker::record`] then applies the device's
//! choice. Both take a mask when it is not empty and its predicted IoU is at least [`Tracker::thresholds`].

use super::{BoxPrompt, Prompt, Segmentation};
use crate::error::{Error, Result};
use crate::graph::{Graph, TensorId};
use image::{GrayImage, RgbImage};
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackingConfig {
    /// The next prompt is the mask's bounding box widened on every side by this fraction of its width and height.
    pub box_margin: f32,
    /// A mask whose predicted IoU is below this is not taken (once the object has a good mask to hold).
    pub min_iou: f32,
    /// Steps an object keeps its last good mask before it is reported lost.
    pub hold_steps: usize,
    /// Pixels by which every mask is grown (one 3 x 3 cross a pixel) as it comes from the segmenter. A policy
    /// trained on exact masks fails where a mask falls short of its object, as a segmenter's masks (upsampled from
    /// a quarter of its input's resolution) do at thin parts such as a drawer's handle.
    pub grow_masks: u32,
}

impl Default for TrackingConfig {
    fn default() -> TrackingConfig {
        TrackingConfig { box_margin: 0.1, min_iou: 0.5, hold_steps: 3, grow_masks: 0 }
    }
}

impl TrackingConfig {
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, msg: String| Err(Error::Config { field: format!("segmenter.tracking.{field}"), msg });
        if !(self.box_margin.is_finite() && (0.0..=4.0).contains(&self.box_margin)) {
            return bad("box_margin", format!("must be in [0, 4], got {}", self.box_margin));
        }
        if !(self.min_iou.is_finite() && self.min_iou <= 1.0) {
            return bad("min_iou", format!("must be a number up to 1, got {}", self.min_iou));
        }
        if self.hold_steps > 10_000 {
            return bad("hold_steps", format!("must be at most 10000, got {}", self.hold_steps));
        }
        if self.grow_masks > 64 {
            return bad("grow_masks", format!("must be at most 64 pixels, got {}", self.grow_masks));
        }
        Ok(())
    }
}

/// Whatever segments prompted objects in a frame: the `Segmenter`, or a stand-in in tests.
pub trait PromptSegmenter {
    fn segment(&mut self, frame: &RgbImage, prompts: &[Prompt]) -> Result<Vec<Segmentation>>;
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackStatus {
    /// This step's mask was taken.
    Tracked,
    /// This step's mask was not taken (`missed` steps in a row); the mask is the last good one.
    Held { missed: usize },
    /// Missed for more than `hold_steps`: the mask is empty, and what the segmenter finds is ignored.
    Lost,
}

impl TrackStatus {
    /// "tracked", "held" or "lost", as the CLI and the Python module write it.
    pub fn name(&self) -> &'static str {
        match self {
            TrackStatus::Tracked => "tracked",
            TrackStatus::Held { .. } => "held",
            TrackStatus::Lost => "lost",
        }
    }

    /// Steps missed in a row (0 unless held).
    pub fn missed(&self) -> usize {
        match self {
            TrackStatus::Held { missed } => *missed,
            _ => 0,
        }
    }
}

/// One object's result of a step.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackedObject {
    pub mask: GrayImage,
    /// The segmenter's IoU prediction for this step's mask (0 for a lost object).
    pub iou: f32,
    pub status: TrackStatus,
    /// What this step prompted with: the first step's prompt, then a box.
    pub prompt: Prompt,
}

#[derive(Clone)]
struct ObjectState {
    prompt: Prompt,
    last_good: Option<GrayImage>,
    missed: usize,
    lost: bool,
}

#[derive(Clone, Default)]
pub struct Tracker {
    cfg: TrackingConfig,
    objects: Vec<ObjectState>,
}

impl Tracker {
    pub fn new(cfg: TrackingConfig) -> Result<Tracker> {
        cfg.validate()?;
        Ok(Tracker { cfg, objects: Vec::new() })
    }

    /// Begins an episode with one prompt per task object (from a detector or an operator), the first step's.
    pub fn start(&mut self, prompts: &[Prompt]) {
        self.objects =
            prompts.iter().map(|&prompt| ObjectState { prompt, last_good: None, missed: 0, lost: false }).collect();
    }

    /// Forgets the episode; `step` fails until `start` is called again.
    pub fn reset(&mut self) {
        self.objects.clear();
    }

    pub fn objects(&self) -> usize {
        self.objects.len()
    }

    fn check_started(&self) -> Result<()> {
        if self.objects.is_empty() {
            return Err(Error::Input {
                name: "tracker".into(),
                msg: "no objects: call start with their prompts".into(),
            });
        }
        Ok(())
    }

    /// The prompts the next `step` segments with, one per object (a lost object's last one).
    pub fn next_prompts(&self) -> Vec<Prompt> {
        self.objects.iter().map(|o| o.prompt).collect()
    }

    /// Per object, the least predicted IoU at which its next mask is taken (if not empty): any finite one
    /// (-f32::MAX) while it has no good mask to hold, `min_iou` once it has, none but +inf (f32::MAX) once it is
    /// lost (and a lost object's result is ignored). Finite, as a graph's inputs must be.
    pub fn thresholds(&self) -> Vec<f32> {
        let threshold = |o: &ObjectState| match (o.lost, &o.last_good) {
            (true, _) => f32::MAX,
            (false, None) => -f32::MAX,
            (false, Some(_)) => self.cfg.min_iou,
        };
        self.objects.iter().map(threshold).collect()
    }

    /// Per object, the mask it shows if its next mask is not taken: its last good one while it may still hold it
    /// (empty if it has none), else empty.
    pub fn fallbacks(&self, width: u32, height: u32) -> Vec<GrayImage> {
        let empty = || GrayImage::new(width, height);
        let fallback = |o: &ObjectState| match &o.last_good {
            Some(m) if !o.lost && o.missed < self.cfg.hold_steps && m.dimensions() == (width, height) => m.clone(),
            _ => empty(),
        };
        self.objects.iter().map(fallback).collect()
    }

    /// Segments every object in `frame` (lost ones too, their results ignored) and updates its prompt for the next
    /// step.
    pub fn step(&mut self, segmenter: &mut impl PromptSegmenter, frame: &RgbImage) -> Result<Vec<TrackedObject>> {
        self.check_started()?;
        let segs = segmenter.segment(frame, &self.next_prompts())?;
        self.update(frame, segs)
    }

    /// [`Tracker::step`] with the segmentation done elsewhere: `segs` are the masks of [`Tracker::next_prompts`] in
    /// `frame`, as the segmenter gives them (not grown).
    pub fn update(&mut self, frame: &RgbImage, segs: Vec<Segmentation>) -> Result<Vec<TrackedObject>> {
        self.check_count(segs.len())?;
        let thresholds = self.thresholds();
        let found = segs
            .into_iter()
            .zip(thresholds)
            .map(|(mut seg, threshold)| {
                grow(&mut seg.mask, self.cfg.grow_masks);
                let taken = seg.iou >= threshold && seg.mask.as_raw().iter().any(|&p| p > 0);
                (seg.mask, seg.iou, taken)
            })
            .collect();
        self.record(frame, found)
    }

    /// Applies a step's choice made elsewhere ([`declare_choice`] on a policy's device): per object, its mask grown,
    /// its predicted IoU, and whether the mask was taken.
    pub fn record(&mut self, frame: &RgbImage, found: Vec<(GrayImage, f32, bool)>) -> Result<Vec<TrackedObject>> {
        self.check_count(found.len())?;
        if let Some((mask, ..)) = found.iter().find(|(mask, ..)| mask.dimensions() != frame.dimensions()) {
            return Err(Error::Input {
                name: "segmenter".into(),
                msg: format!("returned a {:?} mask for a {:?} frame", mask.dimensions(), frame.dimensions()),
            });
        }
        let (w, h) = frame.dimensions();
        let fallbacks = self.fallbacks(w, h);
        let mut out = Vec::with_capacity(found.len());
        for ((o, (mask, iou, taken)), fallback) in self.objects.iter_mut().zip(found).zip(fallbacks) {
            let lost =
                TrackedObject { mask: GrayImage::new(w, h), iou: 0.0, status: TrackStatus::Lost, prompt: o.prompt };
            if o.lost {
                out.push(lost);
                continue;
            }
            match bounding_box(&mask).filter(|_| taken) {
                Some(b) => {
                    let prompt = o.prompt;
                    o.prompt = Prompt::Box(widen(b, self.cfg.box_margin, w as f32, h as f32));
                    o.missed = 0;
                    o.last_good = Some(mask.clone());
                    out.push(TrackedObject { mask, iou, status: TrackStatus::Tracked, prompt });
                }
                None => {
                    o.missed += 1;
                    if o.missed > self.cfg.hold_steps {
                        o.lost = true;
                        out.push(TrackedObject { iou, ..lost });
                    } else {
                        let status = TrackStatus::Held { missed: o.missed };
                        out.push(TrackedObject { mask: fallback, iou, status, prompt: o.prompt });
                    }
                }
            }
        }
        Ok(out)
    }

    fn check_count(&self, found: usize) -> Result<()> {
        self.check_started()?;
        if found != self.objects.len() {
            return Err(Error::Input {
                name: "segmenter".into(),
                msg: format!("returned {found} masks for {} prompts", self.objects.len()),
            });
        }
        Ok(())
    }
}

/// The tracker's choice for one camera's objects, in a graph: `logits` [objects, 1, h, w] (the segmenter's, at
/// the frame's size), `iou` [objects, 1], and the inputs `thresholds` [objects, 1] and `fallbacks`
/// [objects, 1, h, w] ([`Tracker::thresholds`], [`Tracker::fallbacks`] as 0 / 1). Each mask is thresholded at 0 and
/// grown by `grow` pixels; it is taken where it is not empty and its IoU is at least its threshold. Returns the
/// grown masks, the choice (1 taken, 0 not) [objects, 1], and the masks shown [objects, 1, h, w] (0 / 1).
pub fn declare_choice(
    g: &mut Graph,
    logits: TensorId,
    iou: TensorId,
    thresholds: TensorId,
    fallbacks: TensorId,
    grow: u32,
) -> Result<(TensorId, TensorId, TensorId)> {
    let d = g.shape(logits).dims().to_vec();
    g.set_scope("segmenter.tracker");
    let mask = g.step(logits, 0.0, false)?;
    let grown = if grow == 0 { mask } else { g.dilate(mask, grow as usize)? };
    // Not empty: the mean of a 0 / 1 mask is above 0.
    let pixels = g.reshape(grown, [d[0], d[1] * d[2] * d[3]])?;
    let filled = g.mean(pixels, 1)?;
    let filled = g.reshape(filled, [d[0], 1])?;
    let filled = g.step(filled, 0.0, false)?;
    // iou - threshold >= 0 exactly when iou >= threshold (NaN is neither).
    let margin = g.axpby(1.0, iou, -1.0, thresholds)?;
    let sure = g.step(margin, 0.0, true)?;
    let taken = g.mul(filled, sure)?;
    // fallback + taken * (grown - fallback)
    let change = g.axpby(1.0, grown, -1.0, fallbacks)?;
    let taken_map = g.reshape(taken, [d[0], 1, 1, 1])?;
    let change = g.mul(taken_map, change)?;
    let shown = g.add(fallbacks, change)?;
    Ok((grown, taken, shown))
}

/// `mask` dilated `pixels` times by a 3 x 3 cross: every pixel within `pixels` steps (up, down, left, right) of a
/// set one is set.
fn grow(mask: &mut GrayImage, pixels: u32) {
    if pixels == 0 {
        return;
    }
    // The graph's `dilate` kernel (a diamond of radius `pixels` is that many crosses), so both forms grow alike.
    let (w, h) = (mask.width() as usize, mask.height() as usize);
    let on: Vec<f32> = mask.as_raw().iter().map(|&v| (v > 0) as u8 as f32).collect();
    let mut grown = vec![0.0; on.len()];
    crate::backend::cpu::layout::dilate(&on, h, w, pixels as usize, &mut grown);
    for (p, g) in mask.as_mut().iter_mut().zip(grown) {
        *p = if g > 0.0 { 255 } else { 0 };
    }
}

/// The smallest box (x0, y0, x1, y1, pixel edges) holding every set pixel, None for an empty mask.
pub fn bounding_box(mask: &GrayImage) -> Option<BoxPrompt> {
    let (mut x0, mut y0, mut x1, mut y1) = (u32::MAX, u32::MAX, 0, 0);
    for (x, y, p) in mask.enumerate_pixels() {
        if p[0] > 0 {
            (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1));
        }
    }
    (x0 != u32::MAX).then(|| [x0 as f32, y0 as f32, x1 as f32, y1 as f32])
}

/// `b` widened by `margin` of its width and height on every side, clamped to the frame.
fn widen(b: BoxPrompt, margin: f32, w: f32, h: f32) -> BoxPrompt {
    let (mx, my) = ((b[2] - b[0]) * margin, (b[3] - b[1]) * margin);
    [(b[0] - mx).max(0.0), (b[1] - my).max(0.0), (b[2] + mx).min(w), (b[3] + my).min(h)]
}
