//! A small RGB canvas for the CLI's pictures: filled rectangles, anti-alias-free lines and discs, and text in
//! font8x8's public-domain 8x8 glyphs drawn at an integer scale (2 gives 16-px letters, legible at 100%).

use imitdiff::image::{Rgb, RgbImage};

pub type Colour = [u8; 3];

pub const BACKGROUND: Colour = [24, 26, 30];
pub const TEXT: Colour = [235, 235, 235];
pub const DIM_TEXT: Colour = [160, 164, 170];

/// Width in pixels of `s` drawn at `scale`.
pub fn text_width(s: &str, scale: u32) -> u32 {
    s.chars().count() as u32 * 8 * scale
}

/// Draws `s` with its top-left corner at (x, y); characters font8x8 lacks are drawn as '?'.
pub fn text(img: &mut RgbImage, x: i64, y: i64, s: &str, scale: u32, colour: Colour) {
    use font8x8::UnicodeFonts;
    for (i, c) in s.chars().enumerate() {
        let glyph = font8x8::BASIC_FONTS.get(c).or_else(|| font8x8::BASIC_FONTS.get('?')).unwrap_or([0; 8]);
        let x0 = x + (i as i64) * 8 * scale as i64;
        for (row, bits) in glyph.iter().enumerate() {
            for col in 0..8 {
                if bits >> col & 1 == 1 {
                    let (px, py) = (x0 + col * scale as i64, y + row as i64 * scale as i64);
                    rect(img, px, py, scale, scale, colour);
                }
            }
        }
    }
}

/// Greedy word wrap to lines of at most `width` characters (a longer word is cut).
pub fn wrap(s: &str, width: usize) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    let mut line = String::new();
    for word in s.split_whitespace() {
        let word: String = word.chars().take(width).collect();
        if !line.is_empty() && line.chars().count() + 1 + word.chars().count() > width {
            lines.push(std::mem::take(&mut line));
        }
        if !line.is_empty() {
            line.push(' ');
        }
        line.push_str(&word);
    }
    if !line.is_empty() {
        lines.push(line);
    }
    lines
}

pub fn rect(img: &mut RgbImage, x: i64, y: i64, w: u32, h: u32, colour: Colour) {
    let (iw, ih) = (img.width() as i64, img.height() as i64);
    for py in y.max(0)..(y + h as i64).min(ih) {
        for px in x.max(0)..(x + w as i64).min(iw) {
            img.put_pixel(px as u32, py as u32, Rgb(colour));
        }
    }
}

pub fn blend(px: &mut Rgb<u8>, colour: Colour, alpha: f32) {
    for c in 0..3 {
        px.0[c] = (px.0[c] as f32 * (1.0 - alpha) + colour[c] as f32 * alpha).round() as u8;
    }
}

pub fn disc(img: &mut RgbImage, c: (f32, f32), r: f32, colour: Colour) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    for y in (c.1 - r).floor() as i64..=(c.1 + r).ceil() as i64 {
        for x in (c.0 - r).floor() as i64..=(c.0 + r).ceil() as i64 {
            let d = ((x as f32 - c.0).powi(2) + (y as f32 - c.1).powi(2)).sqrt();
            if d <= r && (0..w).contains(&x) && (0..h).contains(&y) {
                img.put_pixel(x as u32, y as u32, Rgb(colour));
            }
        }
    }
}

/// A line of discs of radius `r` from `a` to `b` (bounded, so a point projected far off the view stays cheap).
pub fn line(img: &mut RgbImage, a: (f32, f32), b: (f32, f32), r: f32, colour: Colour) {
    let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).clamp(1, 10_000);
    for s in 0..=steps {
        let t = s as f32 / steps as f32;
        disc(img, (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t), r, colour);
    }
}
