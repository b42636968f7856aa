//! Observations from files: an observation JSON (as weights/demo/sample/observation.json) or `--image`, `--mask`,
//! `--mask-image`, `--box` and `--state` options. Paths in a JSON file are relative to the file.

use imitdiff::image::{GrayImage, RgbImage};
use imitdiff::{CameraObservation, Error, Masks, Observation, PolicyConfig, Prompt, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A 3x4 pinhole projection: [u w, v w, w] = P [x, y, z, 1] in the frame's pixels (origin top left).
pub type Projection = [[f32; 4]; 3];

#[derive(Deserialize)]
struct ObservationFile {
    state: Vec<f32>,
    cameras: BTreeMap<String, CameraFile>,
}

#[derive(Deserialize, Default)]
pub struct CameraFile {
    pub frame: PathBuf,
    #[serde(default)]
    pub masks: Vec<PathBuf>,
    #[serde(default)]
    pub mask_image: Option<PathBuf>,
    /// Instead of masks, one box (x0, y0, x1, y1, frame pixels) per task object, for a policy with a segmenter.
    #[serde(default)]
    pub boxes: Vec<[f32; 4]>,
    /// Or one point (x, y: a pixel's column and row) per task object.
    #[serde(default)]
    pub points: Vec<[f32; 2]>,
    #[serde(default)]
    pub projection: Option<Projection>,
    /// The task objects' names, in the order of `masks` (for pictures only).
    #[serde(default)]
    pub objects: Vec<String>,
}

pub struct LoadedObservation {
    pub observation: Observation,
    /// Per camera, in the policy's order.
    pub projections: Vec<Option<Projection>>,
    /// Per camera, the task objects' names where the file gives them.
    pub object_names: Vec<Vec<String>>,
}

fn input_err(name: &str, msg: impl Into<String>) -> Error {
    Error::Input { name: name.to_string(), msg: msg.into() }
}

pub fn read_json(path: &Path, cfg: &PolicyConfig) -> Result<LoadedObservation> {
    let name = path.display().to_string();
    let bytes = imitdiff::budget::read_capped(path, imitdiff::Budget::default().max_config_bytes)
        .map_err(|e| input_err(&name, e))?;
    let text = String::from_utf8(bytes).map_err(|e| input_err(&name, format!("is not UTF-8: {e}")))?;
    let file: ObservationFile = serde_json::from_str(&text).map_err(|e| input_err(&name, e.to_string()))?;
    let base = path.parent().unwrap_or(Path::new("."));
    let mut cameras = file.cameras;
    for (k, cam) in cameras.iter_mut() {
        let join = |p: &PathBuf| if p.is_absolute() { p.clone() } else { base.join(p) };
        cam.frame = join(&cam.frame);
        cam.masks = cam.masks.iter().map(join).collect();
        cam.mask_image = cam.mask_image.as_ref().map(join);
        if !cfg.cameras.contains(k) {
            return Err(input_err(&name, format!("camera `{k}` is not one of the policy's {:?}", cfg.cameras)));
        }
    }
    assemble(cfg, cameras, file.state, &name)
}

/// From `--image cam=path`, `--mask cam=path` (one per object, repeatable), `--mask-image cam=path`,
/// `--box cam=x0,y0,x1,y1` (one per object, repeatable) and `--state v1,v2,...`.
pub fn from_options(
    cfg: &PolicyConfig,
    images: &[String],
    masks: &[String],
    mask_images: &[String],
    boxes: &[String],
    points: &[String],
    state: &str,
) -> Result<LoadedObservation> {
    let mut cameras: BTreeMap<String, CameraFile> = BTreeMap::new();
    let split = |opt: &str, v: &String| -> Result<(String, PathBuf)> {
        let (cam, path) = v.split_once('=').ok_or_else(|| input_err(opt, format!("`{v}` is not CAMERA=VALUE")))?;
        if !cfg.cameras.iter().any(|c| c == cam) {
            return Err(input_err(opt, format!("camera `{cam}` is not one of the policy's {:?}", cfg.cameras)));
        }
        Ok((cam.to_string(), PathBuf::from(path)))
    };
    for v in images {
        let (cam, path) = split("--image", v)?;
        cameras.entry(cam).or_default().frame = path;
    }
    for v in masks {
        let (cam, path) = split("--mask", v)?;
        cameras.entry(cam).or_default().masks.push(path);
    }
    for v in mask_images {
        let (cam, path) = split("--mask-image", v)?;
        cameras.entry(cam).or_default().mask_image = Some(path);
    }
    for (cam, prompts) in parse_prompts(cfg, boxes, points)? {
        let file = cameras.entry(cam).or_default();
        for p in prompts {
            match p {
                Prompt::Box(b) => file.boxes.push(b),
                Prompt::Point(p) => file.points.push(p),
            }
        }
    }
    let state = state
        .split(',')
        .map(|s| s.trim().parse::<f32>().map_err(|_| input_err("--state", format!("`{s}` is not a number"))))
        .collect::<Result<Vec<f32>>>()?;
    assemble(cfg, cameras, state, "command line")
}

/// `--box CAMERA=x0,y0,x1,y1` and `--point CAMERA=x,y` values (repeated per object), by camera, in the order
/// given; a camera takes boxes or points, not both, so that its objects' order is the order of one option.
pub fn parse_prompts(cfg: &PolicyConfig, boxes: &[String], points: &[String]) -> Result<BTreeMap<String, Vec<Prompt>>> {
    let mut out: BTreeMap<String, Vec<Prompt>> = BTreeMap::new();
    for (opt, values, form) in [("--box", boxes, "x0,y0,x1,y1"), ("--point", points, "x,y")] {
        for v in values {
            let bad = || input_err(opt, format!("`{v}` is not CAMERA={form}"));
            let (cam, coords) = v.split_once('=').ok_or_else(bad)?;
            if !cfg.cameras.iter().any(|c| c == cam) {
                return Err(input_err(opt, format!("camera `{cam}` is not one of the policy's {:?}", cfg.cameras)));
            }
            let c: Vec<f32> = coords
                .split(',')
                .map(|s| s.trim().parse::<f32>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| bad())?;
            let prompt = match (opt, c.as_slice()) {
                ("--box", &[x0, y0, x1, y1]) => Prompt::Box([x0, y0, x1, y1]),
                ("--point", &[x, y]) => Prompt::Point([x, y]),
                _ => return Err(bad()),
            };
            let cam_prompts = out.entry(cam.to_string()).or_default();
            if cam_prompts.first().is_some_and(|p| std::mem::discriminant(p) != std::mem::discriminant(&prompt)) {
                return Err(input_err(opt, format!("camera `{cam}` has boxes and points: give one kind per camera")));
            }
            cam_prompts.push(prompt);
        }
    }
    Ok(out)
}

fn assemble(
    cfg: &PolicyConfig,
    mut files: BTreeMap<String, CameraFile>,
    state: Vec<f32>,
    origin: &str,
) -> Result<LoadedObservation> {
    let (mut cameras, mut projections, mut object_names) = (Vec::new(), Vec::new(), Vec::new());
    for name in &cfg.cameras {
        let cam = files.remove(name).ok_or_else(|| input_err(origin, format!("no observation for camera `{name}`")))?;
        if cam.frame.as_os_str().is_empty() {
            return Err(input_err(origin, format!("camera `{name}` has masks but no frame")));
        }
        let frame = open_rgb(&cam.frame)?;
        let masks = match (&cam.mask_image, cam.masks.is_empty()) {
            _ if !cam.boxes.is_empty() && !cam.points.is_empty() => {
                return Err(input_err(name, "give boxes or points, not both"));
            }
            _ if !(cam.boxes.is_empty() && cam.points.is_empty())
                && (cam.mask_image.is_some() || !cam.masks.is_empty()) =>
            {
                return Err(input_err(name, "give masks or prompts (boxes or points), not both"));
            }
            _ if !cam.boxes.is_empty() => Masks::Prompts(cam.boxes.iter().map(|&b| Prompt::Box(b)).collect()),
            _ if !cam.points.is_empty() => Masks::Prompts(cam.points.iter().map(|&p| Prompt::Point(p)).collect()),
            (Some(_), false) => {
                return Err(input_err(name, "give per-object masks or one mask image, not both"));
            }
            (Some(p), true) => Masks::Image(open_rgb(p)?),
            (None, _) => Masks::Objects(cam.masks.iter().map(|p| open_gray(p)).collect::<Result<_>>()?),
        };
        cameras.push(CameraObservation { frame, masks });
        projections.push(cam.projection);
        object_names.push(cam.objects);
    }
    Ok(LoadedObservation { observation: Observation { cameras, state }, projections, object_names })
}

/// Decodes an image within the default budget's pixel limit (a huge PNG is refused from its header, before its
/// pixels are allocated).
fn open(path: &Path) -> Result<imitdiff::image::DynamicImage> {
    let name = path.display().to_string();
    let max = imitdiff::Budget::default().max_frame_pixels;
    let reader = imitdiff::image::ImageReader::open(path).map_err(|e| input_err(&name, e.to_string()))?;
    let mut reader = reader.with_guessed_format().map_err(|e| input_err(&name, e.to_string()))?;
    let mut limits = imitdiff::image::Limits::default();
    limits.max_alloc = Some(max * 16); // RGBA f32, the largest layout a decoded frame is converted to
    reader.limits(limits);
    let (w, h) = reader.into_dimensions().map_err(|e| input_err(&name, e.to_string()))?;
    if w as u64 * h as u64 > max {
        return Err(input_err(&name, format!("is {w}x{h}, more than max_frame_pixels {max} (Budget)")));
    }
    imitdiff::image::open(path).map_err(|e| input_err(&name, e.to_string()))
}

fn open_rgb(path: &Path) -> Result<RgbImage> {
    Ok(open(path)?.to_rgb8())
}

/// A per-object mask, by the library's rule (`preprocess::object_mask`: any non-zero colour channel, or the alpha
/// of an alpha-only image), for every PNG kind.
fn open_gray(path: &Path) -> Result<GrayImage> {
    Ok(imitdiff::policy::preprocess::object_mask(&open(path)?))
}
