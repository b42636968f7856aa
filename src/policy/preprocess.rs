//! Host-side preprocessing of one camera: the RGB semantic-mask image, resizing to the low and high resolutions,
//! and CLIP's per-channel normalisation, into the NCHW f32 layout the perception graph reads. A segmenter stage
//! composes and resizes the mask images of the cameras it segments in its graph instead ([`declare_mask_image`]),
//! by the same rules.
//!
//! Resizing is a separable triangle filter (antialiased bilinear: the image crate's `Triangle`, which matches
//! `torch.nn.functional.interpolate(mode="bilinear", antialias=True)`) on f32 pixels, so nothing is rounded to
//! 8 bits between the camera and the network. The frame is stretched to the square, not cropped: a robot camera's
//! field of view is kept whole, and training (tools/train/) preprocesses the same way.

use crate::budget::Budget;
use crate::error::{Error, Result};
use crate::graph::{Graph, TensorId};
use crate::policy::config::MaskStyle;
use crate::segment::Prompt;
use crate::tensor::Tensor;
use image::imageops::{self, FilterType};
use image::{GrayImage, Rgb32FImage, RgbImage};

/// open_clip's OPENAI_DATASET_MEAN / STD.
pub const CLIP_MEAN: [f32; 3] = [0.48145466, 0.4578275, 0.40821073];
pub const CLIP_STD: [f32; 3] = [0.26862954, 0.26130258, 0.27577711];

/// Object colours of [`MaskStyle::ColorCoded`], object k in `PALETTE[k % 8]`.
pub const PALETTE: [[u8; 3]; 8] =
    [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [255, 0, 255], [0, 255, 255], [255, 128, 0], [128, 0, 255]];

/// The semantic masks of one camera's frame.
#[derive(Clone, Debug)]
pub enum Masks {
    /// One binary mask per task object (non-zero = object), each the size of the frame; composed into the mask
    /// image by the policy's [`MaskStyle`]. No masks at all gives a black mask image.
    Objects(Vec<GrayImage>),
    /// A mask image prepared upstream (for example by a segmentation pipeline that already colours its output),
    /// the size of the frame; used as it is.
    Image(RgbImage),
    /// An episode's first step: one prompt per task object (a box x0, y0, x1, y1 or a point x, y, in frame
    /// pixels), which the policy's segmenter turns into masks and then tracks.
    Prompts(Vec<Prompt>),
    /// A later step: the objects the policy's segmenter is tracking in this camera.
    Track,
}

/// The RGB semantic-mask image of `frame`, at the frame's size.
pub fn compose_mask(camera: &str, frame: &RgbImage, masks: &Masks, style: MaskStyle) -> Result<RgbImage> {
    let size = frame.dimensions();
    let bad = |what: String, got: (u32, u32)| Error::Input {
        name: format!("{camera}.{what}"),
        msg: format!("is {}x{}, but its frame is {}x{}: masks must be the frame's size", got.0, got.1, size.0, size.1),
    };
    if style == MaskStyle::None {
        return Ok(RgbImage::new(size.0, size.1));
    }
    match masks {
        Masks::Prompts(_) | Masks::Track => Err(Error::Input {
            name: format!("{camera}.masks"),
            msg: "prompts and tracking are resolved into masks by the policy's segmenter before they are composed"
                .into(),
        }),
        Masks::Image(img) if img.dimensions() != size => Err(bad("mask_image".into(), img.dimensions())),
        Masks::Image(img) => Ok(img.clone()),
        Masks::Objects(objects) => {
            if let Some((k, m)) = objects.iter().enumerate().find(|(_, m)| m.dimensions() != size) {
                return Err(bad(format!("masks[{k}]"), m.dimensions()));
            }
            let mut out = RgbImage::new(size.0, size.1);
            for (k, m) in objects.iter().enumerate() {
                for ((dst, src), &on) in out.pixels_mut().zip(frame.pixels()).zip(m.as_raw()) {
                    if on != 0 {
                        dst.0 = match style {
                            MaskStyle::MaskedFrame => src.0,
                            // ColorCoded (None returned above).
                            _ => PALETTE[k % PALETTE.len()],
                        };
                    }
                }
            }
            Ok(out)
        }
    }
}

/// Checks that a frame has pixels at all, and not more than the budget allows.
pub fn check_frame(camera: &str, frame: &RgbImage, budget: &Budget) -> Result<()> {
    let (w, h) = frame.dimensions();
    let msg = if w == 0 || h == 0 {
        format!("is empty ({w}x{h})")
    } else if w as u64 * h as u64 > budget.max_frame_pixels {
        format!("is {w}x{h}, more than max_frame_pixels {} (Budget)", budget.max_frame_pixels)
    } else {
        return Ok(());
    };
    Err(Error::Input { name: format!("{camera}.frame"), msg })
}

/// One task object's mask from a decoded image of any kind the image crate reads (8- or 16-bit, grey, RGB, RGBA,
/// palette, float): a pixel is the object when any of its colour channels is non-zero and it is not fully
/// transparent; an image whose colour is black everywhere but which has an alpha channel is an alpha mask, and
/// then a pixel is the object when its alpha is non-zero. The CLI and the Python module read masks by this rule.
pub fn object_mask(img: &image::DynamicImage) -> GrayImage {
    let (w, h) = (img.width(), img.height());
    let rgba = img.to_rgba32f();
    let coloured = |p: &image::Rgba<f32>| p.0[..3].iter().any(|&c| c != 0.0);
    let alpha_only = img.color().has_alpha() && !rgba.pixels().any(coloured);
    let on: Vec<u8> = rgba
        .pixels()
        .map(|p| {
            let object = if alpha_only { p.0[3] != 0.0 } else { coloured(p) && p.0[3] != 0.0 };
            if object {
                255
            } else {
                0
            }
        })
        .collect();
    GrayImage::from_raw(w, h, on).expect("one byte per pixel")
}

/// Appends `img` resized to `side` x `side` and CLIP-normalised, as [3, side, side] f32, to `out`.
pub fn push_clip_tensor(img: &RgbImage, side: usize, out: &mut Vec<f32>) {
    let pixels: Rgb32FImage = image::DynamicImage::ImageRgb8(img.clone()).into_rgb32f();
    let side32 = side as u32;
    let resized = if pixels.dimensions() == (side32, side32) {
        pixels
    } else {
        imageops::resize(&pixels, side32, side32, FilterType::Triangle)
    };
    let raw = resized.as_raw();
    for c in 0..3 {
        out.extend(raw.chunks_exact(3).map(|p| (p[c] - CLIP_MEAN[c]) / CLIP_STD[c]));
    }
}

/// [`compose_mask`] of objects' masks, then [`push_clip_tensor`], in a graph: `frame` [3, h, w] (0..1) and `masks`
/// [objects, 1, h, w] (0 / 1) to the mask image [1, 3, side, side]; None for [`MaskStyle::None`], whose image is
/// black whatever the masks.
pub fn declare_mask_image(
    g: &mut Graph,
    style: MaskStyle,
    frame: TensorId,
    masks: TensorId,
    side: usize,
) -> Result<Option<TensorId>> {
    g.set_scope("mask_image");
    let d = g.shape(masks).dims().to_vec();
    let image = match style {
        MaskStyle::None => return Ok(None),
        // The frame under the masks' union.
        MaskStyle::MaskedFrame => {
            let any = g.mean(masks, 0)?; // [1, h, w]
            let union = g.step(any, 0.0, false)?;
            g.mul(frame, union)?
        }
        // Each object in its colour, a later object over an earlier one: image + mask * (colour - image).
        MaskStyle::ColorCoded => {
            let mut image = None;
            for k in 0..d[0] {
                let mask = g.slice(masks, 0, k, k + 1)?;
                let mask = g.reshape(mask, [1, d[2], d[3]])?;
                let rgb = PALETTE[k % PALETTE.len()].map(|c| c as f32 / 255.0).to_vec();
                let colour = g.weight(&format!("colour{k}"), Tensor::new([3, 1, 1], rgb)?)?;
                image = Some(match image {
                    None => g.mul(mask, colour)?,
                    Some(before) => {
                        let change = g.axpby(1.0, colour, -1.0, before)?;
                        let change = g.mul(mask, change)?;
                        g.add(before, change)?
                    }
                });
            }
            image.ok_or_else(|| Error::Shape {
                op: "mask_image".into(),
                msg: "needs at least one object's mask".into(),
            })?
        }
    };
    let d = g.shape(image).dims().to_vec();
    let image = g.reshape(image, [1, d[0], d[1], d[2]])?;
    Ok(Some(declare_clip_tensor(g, image, side)?))
}

/// [`push_clip_tensor`] in a graph: `x` [n, 3, h, w] with values in 0..1 resized to [n, 3, side, side] by the same
/// triangle filter ([`Graph::resize_antialiased`]) and CLIP-normalised.
pub fn declare_clip_tensor(g: &mut Graph, x: TensorId, side: usize) -> Result<TensorId> {
    let resized = g.resize_antialiased(x, [side, side])?;
    let inv_std = g.weight("clip_inv_std", Tensor::new([1, 3, 1, 1], CLIP_STD.map(|s| 1.0 / s).to_vec())?)?;
    let shift = (0..3).map(|c| -CLIP_MEAN[c] / CLIP_STD[c]).collect();
    let shift = g.weight("clip_shift", Tensor::new([1, 3, 1, 1], shift)?)?;
    let scaled = g.mul(resized, inv_std)?;
    g.add(scaled, shift)
}

/// [`push_clip_tensor`] of every camera's frame in a graph, at each of `sides`: `frames`, each [3, h, w] (0..1), to
/// one [frames, 3, side, side] per side. Neighbouring frames of one size are resized as one batch.
pub fn declare_clip_images<const N: usize>(
    g: &mut Graph,
    frames: &[TensorId],
    sides: [usize; N],
) -> Result<[TensorId; N]> {
    let mut images: [Vec<TensorId>; N] = std::array::from_fn(|_| Vec::new());
    let mut rest = frames;
    while let Some(&first) = rest.first() {
        let size = g.shape(first).clone();
        let run = rest.iter().take_while(|&&f| *g.shape(f) == size).count();
        let d = size.dims().to_vec();
        let mut batch = Vec::with_capacity(run);
        for &f in &rest[..run] {
            batch.push(g.reshape(f, [1, d[0], d[1], d[2]])?);
        }
        let batch = if run == 1 { batch[0] } else { g.concat(&batch, 0)? };
        for (side, images) in sides.iter().zip(&mut images) {
            images.push(declare_clip_tensor(g, batch, *side)?);
        }
        rest = &rest[run..];
    }
    let mut out = Vec::with_capacity(N);
    for images in &images {
        out.push(if images.len() == 1 { images[0] } else { g.concat(images, 0)? });
    }
    Ok(out.try_into().expect("one image batch per side"))
}
