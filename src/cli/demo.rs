//! `imitdiff demo`: the shipped policy on its shipped sample observation. Prints the chunk and the stage timings
//! and writes a PNG: every camera side by side, the task-object masks tinted over the frames, and the end-effector
//! path the chunk predicts projected into each view (bright: the rows to execute; dim: the rest).

use crate::cli::args::Args;
use crate::cli::observation::{self, Projection};
use imitdiff::image::{Rgb, RgbImage};
use imitdiff::policy::preprocess::PALETTE;
use imitdiff::policy::EndEffector;
use imitdiff::{ActionChunk, BackendChoice, Masks, Observation, Policy, Result};
use std::path::PathBuf;

pub fn run(mut args: Args) -> Result<()> {
    let dir = PathBuf::from(args.get_or("policy", "weights/demo")?);
    let obs_path = args.get("obs")?.map(PathBuf::from).unwrap_or(dir.join("sample/observation.json"));
    let out = PathBuf::from(args.get_or("out", "demo.png")?);
    let backend: BackendChoice = args.get_or("backend", "auto")?.parse()?;
    let seed: u64 = args.parsed("seed", 0)?;
    args.finish()?;

    let mut policy = Policy::load(&dir, backend)?;
    let cfg = policy.config().clone();
    println!("policy   {} ({})", dir.display(), cfg.description);
    println!("backend  {}", policy.backend_name());
    println!("sampler  {} ({} network evaluations)", policy.sampler().name(), policy.sampler().nfe());
    if !cfg.trained {
        println!("note     these weights are UNTRAINED (random initialisation): the actions below are not a skill");
    }
    let loaded = observation::read_json(&obs_path, &cfg)?;
    policy.set_seed(seed);
    let chunk = policy.act(&loaded.observation)?;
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
    println!(
        "\ntimings: preprocess {:.2} ms, perception {:.2} ms, action head {:.2} ms, total {:.2} ms",
        ms(t.preprocess),
        ms(t.perception),
        ms(t.action_head),
        ms(t.total())
    );

    let image = render(&loaded.observation, &loaded.projections, &chunk, cfg.end_effector.as_ref());
    image.save(&out).map_err(|e| imitdiff::Error::Input { name: out.display().to_string(), msg: e.to_string() })?;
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

fn render(obs: &Observation, proj: &[Option<Projection>], chunk: &ActionChunk, ee: Option<&EndEffector>) -> RgbImage {
    let height = obs.cameras.iter().map(|c| c.frame.height()).max().unwrap_or(1);
    let width: u32 = obs.cameras.iter().map(|c| c.frame.width()).sum();
    let mut canvas = RgbImage::new(width.max(1), height);
    let mut x0 = 0;
    for (cam, p) in obs.cameras.iter().zip(proj) {
        let mut view = cam.frame.clone();
        tint_masks(&mut view, &cam.masks);
        if let (Some(p), Some(ee)) = (p, ee) {
            if ee.state_position.len() == 3 {
                draw_path(&mut view, p, &path(&obs.state, chunk, ee), chunk);
            }
        }
        imitdiff::image::imageops::replace(&mut canvas, &view, x0 as i64, 0);
        x0 += view.width();
    }
    canvas
}

fn blend(px: &mut Rgb<u8>, colour: [u8; 3], alpha: f32) {
    for c in 0..3 {
        px.0[c] = (px.0[c] as f32 * (1.0 - alpha) + colour[c] as f32 * alpha).round() as u8;
    }
}

/// Each object's mask tinted in its palette colour, with a solid outline (an object of the same colour as its tint
/// still shows).
fn tint_masks(view: &mut RgbImage, masks: &Masks) {
    let (w, h) = view.dimensions();
    let mut paint = |on: &dyn Fn(u32, u32) -> Option<[u8; 3]>| {
        for y in 0..h {
            for x in 0..w {
                let Some(colour) = on(x, y) else { continue };
                let edge = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)].iter().any(|&(dx, dy)| {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 || on(nx as u32, ny as u32) != Some(colour)
                });
                let px = view.get_pixel_mut(x, y);
                if edge {
                    px.0 = colour;
                } else {
                    blend(px, colour, 0.35);
                }
            }
        }
    };
    match masks {
        Masks::Objects(objects) => {
            for (k, m) in objects.iter().enumerate() {
                let colour = PALETTE[k % PALETTE.len()];
                paint(&|x, y| (m.get_pixel(x, y).0[0] != 0).then_some(colour));
            }
        }
        Masks::Image(img) => paint(&|x, y| Some(img.get_pixel(x, y).0).filter(|c| *c != [0, 0, 0])),
    }
}

fn project(p: &Projection, x: &[f32]) -> Option<(f32, f32)> {
    let h = |r: &[f32; 4]| r[0] * x[0] + r[1] * x[1] + r[2] * x[2] + r[3];
    let w = h(&p[2]);
    (w > 1e-6).then(|| (h(&p[0]) / w, h(&p[1]) / w))
}

fn draw_path(view: &mut RgbImage, p: &Projection, points: &[Vec<f32>], chunk: &ActionChunk) {
    let pixels: Vec<Option<(f32, f32)>> = points.iter().map(|x| project(p, x)).collect();
    for (i, seg) in pixels.windows(2).enumerate() {
        if let [Some(a), Some(b)] = seg {
            // Segment i ends at the position after row i.
            let colour = if chunk.execute.contains(&i) { [255, 230, 0] } else { [150, 140, 60] };
            draw_line(view, *a, *b, colour);
        }
    }
    if let Some(Some(start)) = pixels.first() {
        draw_disc(view, *start, 3.0, [0, 220, 255]);
    }
}

fn draw_line(view: &mut RgbImage, a: (f32, f32), b: (f32, f32), colour: [u8; 3]) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 10_000);
    for s in 0..=steps {
        let t = s as f32 / steps as f32;
        draw_disc(view, (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t), 1.2, colour);
    }
}

fn draw_disc(view: &mut RgbImage, c: (f32, f32), r: f32, colour: [u8; 3]) {
    let (w, h) = (view.width() as i64, view.height() as i64);
    for y in (c.1 - r).floor() as i64..=(c.1 + r).ceil() as i64 {
        for x in (c.0 - r).floor() as i64..=(c.0 + r).ceil() as i64 {
            let d = ((x as f32 - c.0).powi(2) + (y as f32 - c.1).powi(2)).sqrt();
            if d <= r && (0..w).contains(&x) && (0..h).contains(&y) {
                view.put_pixel(x as u32, y as u32, Rgb(colour));
            }
        }
    }
}
