//! Writes an observation JSON (as weights/demo/sample/observation.json) as files plain C can read: each frame as
//! a binary PPM (P6, RGB8), each per-object mask as a binary PGM (P5, 8-bit), and `observation.txt`:
//!
//! ```text
//! state 4 -0.054155 0.403667 0.063733 0.996974
//! camera front front.ppm 2 front.mask0.pgm front.mask1.pgm
//! camera wrist wrist.ppm 2 wrist.mask0.pgm wrist.mask1.pgm
//! ```
//!
//! The images are decoded as the CLI decodes them (frames to RGB8, masks by the library's `object_mask` rule, written
//! as 0 or 255), so the C examples act on exactly the pixels `imitdiff run --obs` does.
//! Usage: `sample_to_ppm OBSERVATION.json OUT_DIR`.

use imitdiff::image::{self, GrayImage, RgbImage};
use imitdiff::policy::preprocess::object_mask;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// The parts of an observation file this tool reads: the state, and per camera (in the file's order) its frame
/// and per-object mask paths.
struct Sample {
    state: Vec<f32>,
    cameras: Vec<(String, String, Vec<String>)>,
}

fn parse(text: &str) -> Result<Sample, String> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
    let state = v["state"].as_array().ok_or("no `state` array")?;
    let state = state.iter().map(|x| x.as_f64().map(|x| x as f32).ok_or("a state value is not a number"));
    let state = state.collect::<Result<Vec<f32>, _>>()?;
    let mut cameras = Vec::new();
    for (name, cam) in v["cameras"].as_object().ok_or("no `cameras` object")? {
        if cam.get("mask_image").is_some() {
            return Err(format!("camera `{name}`: mask_image is not supported here, give per-object masks"));
        }
        let frame = cam["frame"].as_str().ok_or(format!("camera `{name}` has no frame"))?.to_string();
        let masks = cam["masks"].as_array().map(|m| m.iter().filter_map(|p| p.as_str()).map(String::from).collect());
        cameras.push((name.clone(), frame, masks.unwrap_or_default()));
    }
    Ok(Sample { state, cameras })
}

fn main() {
    if let Err(e) = run() {
        eprintln!("sample_to_ppm: {e}");
        std::process::exit(1);
    }
}

fn run() -> Result<(), String> {
    let args: Vec<String> = std::env::args().collect();
    let [_, obs, out] = &args[..] else {
        return Err("usage: sample_to_ppm OBSERVATION.json OUT_DIR".into());
    };
    let obs = Path::new(obs);
    let out = Path::new(out);
    let text = std::fs::read_to_string(obs).map_err(|e| format!("{}: {e}", obs.display()))?;
    let json = parse(&text).map_err(|e| format!("{}: {e}", obs.display()))?;
    let base = obs.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;

    let mut manifest = String::new();
    let state = json.state;
    write!(manifest, "state {}", state.len()).unwrap();
    for v in &state {
        // Rust prints the shortest text that parses back to the same f32, so strtof reads the CLI's values.
        write!(manifest, " {v}").unwrap();
    }
    manifest.push('\n');
    for (name, frame, masks) in json.cameras {
        let frame_file = format!("{name}.ppm");
        let rgb = open(&base.join(&frame))?.to_rgb8();
        write_ppm(&out.join(&frame_file), &rgb)?;
        write!(manifest, "camera {name} {frame_file} {}", masks.len()).unwrap();
        for (k, m) in masks.iter().enumerate() {
            let file = format!("{name}.mask{k}.pgm");
            write_pgm(&out.join(&file), &object_mask(&open(&base.join(m))?))?;
            write!(manifest, " {file}").unwrap();
        }
        manifest.push('\n');
    }
    std::fs::write(out.join("observation.txt"), manifest).map_err(|e| e.to_string())
}

fn open(path: &PathBuf) -> Result<image::DynamicImage, String> {
    image::open(path).map_err(|e| format!("{}: {e}", path.display()))
}

fn write_ppm(path: &Path, img: &RgbImage) -> Result<(), String> {
    let mut bytes = format!("P6\n{} {}\n255\n", img.width(), img.height()).into_bytes();
    bytes.extend_from_slice(img.as_raw());
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}

fn write_pgm(path: &Path, img: &GrayImage) -> Result<(), String> {
    let mut bytes = format!("P5\n{} {}\n255\n", img.width(), img.height()).into_bytes();
    bytes.extend_from_slice(img.as_raw());
    std::fs::write(path, bytes).map_err(|e| format!("{}: {e}", path.display()))
}
