//! `imitdiff demo`: the shipped policy on its shipped sample observation. Prints the chunk and the stage timings
//! and writes a picture: every camera side by side and upscaled, the task objects' masks tinted and named, the
//! end-effector path the chunk predicts projected into each view (bright: the rows to execute; dim: the rest), and
//! the backend, sampler and stage timings written on it.

use crate::cli::args::{policy_dir, DemoArgs};
use crate::cli::observation::{self, LoadedObservation, Projection};
use crate::cli::picture::{self, Colour, BACKGROUND, DIM_TEXT, TEXT};
use imitdiff::image::{imageops, RgbImage};
use imitdiff::policy::preprocess::PALETTE;
use imitdiff::policy::EndEffector;
use imitdiff::{ActionChunk, Masks, Policy, Result};

pub fn run(args: DemoArgs) -> Result<()> {
    let dir = policy_dir(args.policy.policy.as_deref())?;
    let obs_path = args.obs.unwrap_or_else(|| dir.join("sample/observation.json"));
    let mut policy = Policy::load(&dir, args.policy.backend)?;
    let cfg = policy.config().clone();
    println!("policy   {} ({})", dir.display(), cfg.description);
    println!("backend  {}", policy.backend_name());
    println!("sampler  {} ({} network evaluations)", policy.sampler().name(), policy.sampler().nfe());
    if !cfg.trained {
        println!("note     these weights are UNTRAINED (random initialisation): the actions below are not a skill");
    }
    let mut loaded = observation::read_json(&obs_path, &cfg)?;
    for (cam, prompts) in observation::parse_prompts(&cfg, &args.boxes, &args.points)? {
        let i = cfg.cameras.iter().position(|c| *c == cam).expect("parse_prompts checks the camera");
        loaded.observation.cameras[i].masks = Masks::Prompts(prompts);
    }
    policy.set_seed(args.policy.seed);
    let chunk = policy.act(&loaded.observation)?;
    // The picture shows the masks the step used: the segmenter's, where it ran.
    for (cam, found) in loaded.observation.cameras.iter_mut().zip(&chunk.objects) {
        if !found.is_empty() {
            cam.masks = Masks::Objects(found.iter().map(|o| o.mask.clone()).collect());
        }
    }
    println!(
        "\naction chunk ({} x {}; rows {}..{} are executed):",
        chunk.chunk_len, chunk.action_dim, chunk.execute.start, chunk.execute.end
    );
    for (i, row) in chunk.rows().enumerate() {
        let mark = if chunk.execute.contains(&i) { '*' } else { ' ' };
        let vals: Vec<String> = row.iter().map(|v| format!("{v:+.4}")).collect();
        println!("  {mark} {i:>3}  {}", vals.join("  "));
    }
    let t = policy.timings();
    let segment = if t.segment.is_zero() { String::new() } else { format!("segment {:.2} ms, ", ms(t.segment)) };
    let timings = format!(
        "{segment}preprocess {:.2} ms, perception {:.2} ms, action head {:.2} ms, total {:.2} ms",
        ms(t.preprocess),
        ms(t.perception),
        ms(t.action_head),
        ms(t.total())
    );
    println!("\ntimings: {timings}");

    let caption = Caption {
        title: format!(
            "imitdiff demo: {}",
            dir.file_name().map_or(dir.display().to_string(), |n| n.to_string_lossy().into())
        ),
        description: cfg.description.clone(),
        run: format!(
            "{} | {} ({} evaluation{}) | seed {}",
            policy.backend_name(),
            policy.sampler().name(),
            policy.sampler().nfe(),
            if policy.sampler().nfe() == 1 { "" } else { "s" },
            args.policy.seed
        ),
        timings,
        cameras: cfg.cameras.clone(),
    };
    let image = render(&loaded, &chunk, cfg.end_effector.as_ref(), &caption);
    let out = &args.out;
    image.save(out).map_err(|e| imitdiff::Error::Input { name: out.display().to_string(), msg: e.to_string() })?;
    println!("wrote {} ({}x{})", out.display(), image.width(), image.height());
    Ok(())
}

pub fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// End-effector positions along the chunk: the state's position, then one step per action row.
pub fn path(state: &[f32], chunk: &ActionChunk, ee: &EndEffector) -> Vec<Vec<f32>> {
    let mut p: Vec<f32> = ee.state_position.iter().map(|&i| state[i]).collect();
    let mut out = vec![p.clone()];
    for row in chunk.rows() {
        for (k, &a) in ee.action_delta.iter().enumerate() {
            p[k] += row[a] * ee.delta_scale;
        }
        out.push(p.clone());
    }
    out
}

/// The words on the picture.
struct Caption {
    title: String,
    description: String,
    run: String,
    timings: String,
    /// In the observation's order.
    cameras: Vec<String>,
}

const MARGIN: u32 = 16;
/// Views are upscaled by a whole factor to at least this height (a 128-px camera becomes 384 px).
const VIEW_HEIGHT: u32 = 384;
const EXECUTED: Colour = [255, 230, 0];
const REST: Colour = [150, 140, 60];
const START: Colour = [0, 220, 255];

fn render(loaded: &LoadedObservation, chunk: &ActionChunk, ee: Option<&EndEffector>, caption: &Caption) -> RgbImage {
    let obs = &loaded.observation;
    let frame_h = obs.cameras.iter().map(|c| c.frame.height()).max().unwrap_or(1).max(1);
    let scale = (VIEW_HEIGHT / frame_h).max(1);
    let views: Vec<RgbImage> = obs
        .cameras
        .iter()
        .zip(&loaded.projections)
        .map(|(cam, proj)| {
            let (w, h) = cam.frame.dimensions();
            let mut view = imageops::resize(&cam.frame, w * scale, h * scale, imageops::FilterType::Triangle);
            tint_masks(&mut view, &cam.masks, scale);
            if let (Some(p), Some(ee)) = (proj, ee) {
                if ee.state_position.len() == 3 {
                    draw_path(&mut view, p, scale as f32, &path(&obs.state, chunk, ee), chunk);
                }
            }
            view
        })
        .collect();
    let width = (MARGIN + views.iter().map(|v| v.width() + MARGIN).sum::<u32>()).max(640);
    let chars = |scale: u32| ((width - 2 * MARGIN) / (8 * scale)) as usize;
    let mut description = picture::wrap(&caption.description, chars(1));
    description.truncate(3);

    // Top to bottom: title, description, run line; camera names over the views; the legend; the timings.
    let header = MARGIN + 16 + 8 + description.len() as u32 * 10 + 4 + 16 + 12;
    let views_h = 16 + 6 + views.iter().map(RgbImage::height).max().unwrap_or(0);
    let legend = legend_entries(loaded, chunk, ee.is_some());
    let legend_rows = legend_layout(&legend, width).last().map_or(0, |&(_, row)| row + 1);
    let timings = picture::wrap(&format!("timings: {}", caption.timings), chars(2));
    let height = header + views_h + 12 + legend_rows * 24 + 8 + timings.len() as u32 * 20 + MARGIN;
    let mut img = RgbImage::from_pixel(width, height, imitdiff::image::Rgb(BACKGROUND));

    let (m, mut y) = (MARGIN as i64, MARGIN as i64);
    picture::text(&mut img, m, y, &caption.title, 2, TEXT);
    y += 24;
    for line in &description {
        picture::text(&mut img, m, y, line, 1, DIM_TEXT);
        y += 10;
    }
    y += 4;
    picture::text(&mut img, m, y, &caption.run, 2, TEXT);
    y = header as i64;
    let mut x = m;
    for (view, name) in views.iter().zip(&caption.cameras) {
        picture::text(&mut img, x, y, name, 2, DIM_TEXT);
        imageops::replace(&mut img, view, x, y + 22);
        x += (view.width() + MARGIN) as i64;
    }
    y += views_h as i64 + 12;
    for ((label, colour, style), (lx, row)) in legend.iter().zip(legend_layout(&legend, width)) {
        let ly = y + row as i64 * 24;
        match style {
            Swatch::Block => picture::rect(&mut img, lx as i64, ly, 16, 16, *colour),
            Swatch::Line => picture::rect(&mut img, lx as i64, ly + 6, 24, 4, *colour),
            Swatch::Disc => picture::disc(&mut img, (lx as f32 + 8.0, ly as f32 + 8.0), 6.0, *colour),
        }
        picture::text(&mut img, lx as i64 + 32, ly, label, 2, TEXT);
    }
    y += legend_rows as i64 * 24 + 8;
    for line in &timings {
        picture::text(&mut img, m, y, line, 2, TEXT);
        y += 20;
    }
    img
}

enum Swatch {
    Block,
    Line,
    Disc,
}

/// The legend: each task object in its tint (named where the observation file names it), then the path's parts.
fn legend_entries(loaded: &LoadedObservation, chunk: &ActionChunk, has_path: bool) -> Vec<(String, Colour, Swatch)> {
    let mut out = Vec::new();
    let objects = loaded
        .observation
        .cameras
        .iter()
        .map(|c| match &c.masks {
            Masks::Objects(m) => m.len(),
            Masks::Prompts(p) => p.len(),
            Masks::Image(_) | Masks::Track => 0,
        })
        .max()
        .unwrap_or(0);
    let names = loaded.object_names.iter().find(|n| !n.is_empty());
    for k in 0..objects {
        let name = names.and_then(|n| n.get(k)).cloned().unwrap_or_else(|| format!("object {k}"));
        out.push((name, PALETTE[k % PALETTE.len()], Swatch::Block));
    }
    if loaded.observation.cameras.iter().any(|c| matches!(c.masks, Masks::Image(_))) {
        out.push(("mask image".into(), PALETTE[0], Swatch::Block));
    }
    if has_path {
        out.push(("end effector now".into(), START, Swatch::Disc));
        out.push((format!("executed: rows {}..{}", chunk.execute.start, chunk.execute.end), EXECUTED, Swatch::Line));
        out.push(("rest of the chunk".into(), REST, Swatch::Line));
    }
    out
}

/// Where each legend entry goes: (x, row), flowing left to right and wrapping at the picture's width.
fn legend_layout(entries: &[(String, Colour, Swatch)], width: u32) -> Vec<(u32, u32)> {
    let (mut x, mut row, mut out) = (MARGIN, 0, Vec::new());
    for (label, _, _) in entries {
        let w = 32 + picture::text_width(label, 2) + 24;
        if x > MARGIN && x + w > width - MARGIN {
            x = MARGIN;
            row += 1;
        }
        out.push((x, row));
        x += w;
    }
    out
}

/// Each object's mask tinted in its palette colour with a solid 2-px outline (so an object the colour of its tint
/// still shows), on a view upscaled `scale` times from the mask's resolution.
fn tint_masks(view: &mut RgbImage, masks: &Masks, scale: u32) {
    let (w, h) = view.dimensions();
    let mut paint = |on: &dyn Fn(u32, u32) -> Option<Colour>| {
        let at = |x: i64, y: i64| -> Option<Colour> {
            (x >= 0 && y >= 0 && x < w as i64 && y < h as i64).then(|| on(x as u32 / scale, y as u32 / scale)).flatten()
        };
        for y in 0..h {
            for x in 0..w {
                let Some(colour) = at(x as i64, y as i64) else { continue };
                let edge = [(-2i64, 0i64), (2, 0), (0, -2), (0, 2)]
                    .iter()
                    .any(|&(dx, dy)| at(x as i64 + dx, y as i64 + dy) != Some(colour));
                let px = view.get_pixel_mut(x, y);
                if edge {
                    px.0 = colour;
                } else {
                    picture::blend(px, colour, 0.35);
                }
            }
        }
    };
    match masks {
        Masks::Objects(objects) => {
            for (k, m) in objects.iter().enumerate() {
                let colour = PALETTE[k % PALETTE.len()];
                let (mw, mh) = m.dimensions();
                paint(&|x, y| (x < mw && y < mh && m.get_pixel(x, y).0[0] != 0).then_some(colour));
            }
        }
        Masks::Image(img) => {
            let (mw, mh) = img.dimensions();
            paint(&|x, y| (x < mw && y < mh).then(|| img.get_pixel(x, y).0).filter(|c| *c != [0, 0, 0]))
        }
        // Segmented by the policy: drawn from the chunk's masks, not the observation's.
        Masks::Prompts(_) | Masks::Track => {}
    }
}

fn project(p: &Projection, x: &[f32]) -> Option<(f32, f32)> {
    let h = |r: &[f32; 4]| r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3];
    let w = h(&p[2]);
    (w > 1e-6).then(|| (h(&p[0]) / w, h(&p[1]) / w))
}

fn draw_path(view: &mut RgbImage, p: &Projection, scale: f32, points: &[Vec<f32>], chunk: &ActionChunk) {
    // Pixel centres: source pixel u covers [u, u + 1) and lands on [u s, (u + 1) s).
    let pixels: Vec<Option<(f32, f32)>> =
        points.iter().map(|x| project(p, x).map(|(u, v)| (u * scale, v * scale))).collect();
    // The dim rest first, so the executed part is drawn over it where they cross.
    for executed in [false, true] {
        for (i, seg) in pixels.windows(2).enumerate() {
            if let [Some(a), Some(b)] = seg {
                // Segment i ends at the position after row i.
                if chunk.execute.contains(&i) == executed {
                    picture::line(view, *a, *b, 2.0, if executed { EXECUTED } else { REST });
                }
            }
        }
    }
    if let Some(Some(start)) = pixels.first() {
        picture::disc(view, *start, 6.0, START);
    }
}
