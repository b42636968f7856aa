"""A stand-in for the first-frame detector (the paper's GPT-4o + GroundingDINO, which stays upstream of the runtime):
each task object's ground-truth bounding box with every side moved at random, as a detector's box would be off; or
one pixel of the object, as an operator's click (`click`).
The segmenter's training (tools/train/train_segmenter.py), its evaluation (tools/eval/eval_segmenter.py) and the
closed-loop evaluation with predicted masks (tools/eval/evaluate.py --masks segmenter) all prompt through here.
"""
import numpy as np

MIN_PIXELS = 4  # a mask smaller than this is an object out of view: a detector would not find it
JITTER = 0.06  # standard deviation of each side's shift, as a fraction of the box's width or height


def bounding_box(mask):
    """(x0, y0, x1, y1) of a non-empty boolean [H, W] mask, exclusive ends (src/segment/track.rs's bounding_box)."""
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], np.float32)


def jittered(box, rng, side, jitter=JITTER):
    """`box` with each side moved by N(0, jitter x the box's extent), clamped to a side x side frame."""
    wh = np.tile(np.maximum(box[2:] - box[:2], 1.0), 2)
    b = np.clip(box + rng.normal(0.0, jitter, 4) * wh, 0, side)
    return np.concatenate([np.minimum(b[:2], b[2:]), np.maximum(b[:2], b[2:])]).astype(np.float32)


def click(mask, rng):
    """One point (x, y) on a non-empty boolean [H, W] mask, a pixel drawn at random: an operator's click."""
    ys, xs = np.nonzero(mask)
    j = rng.integers(0, len(xs))
    return np.array([xs[j], ys[j]], np.float32)


def detect(masks, rng, jitter=JITTER):
    """The boxes a detector gives for one camera's ground-truth masks (a sequence of [H, W], 0 = background): one
    jittered box per object in view, and the indices of those objects."""
    found = [k for k, m in enumerate(masks) if np.count_nonzero(m) >= MIN_PIXELS]
    side = max(np.shape(masks[0])) if len(masks) else 0
    return [jittered(bounding_box(np.asarray(masks[k]) > 0), rng, side, jitter) for k in found], found
