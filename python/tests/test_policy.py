"""The Python module against the Rust runtime: tests/fixtures/tiny_policy and tools/reference/make_policy.py's PyTorch
expectations, numpy in and out, errors raised with the runtime's message."""
import os
import pathlib

import numpy as np
import pytest
from safetensors.numpy import load_file

import imitdiff

ROOT = pathlib.Path(__file__).resolve().parents[2]
TINY = ROOT / "tests" / "fixtures" / "tiny_policy"
FIXTURE = load_file(str(ROOT / "tests" / "fixtures" / "policy_e2e.safetensors"))
CAMERAS = ["left", "right"]


def observation(o):
    images = {c: FIXTURE[f"obs{o}.{c}.frame"].astype(np.uint8) for c in CAMERAS}
    masks = {c: [FIXTURE[f"obs{o}.{c}.mask{k}"] > 0 for k in range(2)] for c in CAMERAS}
    return dict(images=images, masks=masks, state=FIXTURE[f"obs{o}.state"])


def rel_l2(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def test_load_and_describe():
    policy = imitdiff.Policy.load(str(TINY), backend="cpu")
    assert policy.backend.startswith("cpu")
    assert policy.cameras == CAMERAS
    assert policy.execute == (1, 5)
    assert policy.sampler == "ctm"
    assert policy.config["obs_horizon"] == 2
    assert "Policy(" in repr(policy)


def test_act_returns_a_float32_chunk_and_seeds_repeat():
    policy = imitdiff.Policy.load(str(TINY), backend="cpu")
    policy.set_seed(3)
    a = policy.act(**observation(0))
    assert a.shape == (8, 3) and a.dtype == np.float32 and np.isfinite(a).all()
    assert set(policy.timings) == {"segment", "preprocess", "perception", "action_head"}
    b = policy.act(**observation(1))
    assert not np.array_equal(a, b)
    policy.reset()
    policy.set_seed(3)
    np.testing.assert_array_equal(policy.act(**observation(0)), a)


def test_mask_forms_agree():
    """Masks as a list, as a K x H x W stack, and (in camera order) as lists of cameras give the same actions."""
    policy = imitdiff.Policy.load(str(TINY), backend="cpu")
    obs = observation(0)
    results = []
    for masks in (obs["masks"], {c: np.stack(m).astype(np.uint8) for c, m in obs["masks"].items()}):
        policy.reset()
        policy.set_seed(0)
        results.append(policy.act(images=obs["images"], masks=masks, state=obs["state"]))
    policy.reset()
    policy.set_seed(0)
    results.append(policy.act(images=[obs["images"][c] for c in CAMERAS], masks=[obs["masks"][c] for c in CAMERAS],
                              state=list(obs["state"])))
    for r in results[1:]:
        np.testing.assert_array_equal(r, results[0])
    policy.reset()
    assert policy.act(images=obs["images"], state=obs["state"]).shape == (8, 3)  # no masks: black mask images


def test_teacher_sampler_and_bad_sampler():
    policy = imitdiff.Policy.load(str(TINY), backend="cpu")
    policy.set_sampler("edm_heun", steps=4)
    assert policy.sampler == "edm_heun"
    assert policy.act(**observation(0)).shape == (8, 3)
    with pytest.raises(imitdiff.ImitDiffError, match="not one of"):
        policy.set_sampler("euler_ancestral")


def test_errors_carry_the_runtime_message():
    with pytest.raises(imitdiff.ImitDiffError, match="cannot read"):
        imitdiff.Policy.load(str(TINY / "missing"))
    with pytest.raises(imitdiff.ImitDiffError, match="backend"):
        imitdiff.Policy.load(str(TINY), backend="tpu")
    policy = imitdiff.Policy.load(str(TINY), backend="cpu")
    obs = observation(0)
    bad_state = obs["state"].copy()
    bad_state[1] = np.nan
    with pytest.raises(imitdiff.ImitDiffError, match="observation.state"):
        policy.act(images=obs["images"], masks=obs["masks"], state=bad_state)
    with pytest.raises(imitdiff.ImitDiffError, match="camera `top`"):
        policy.act(images={**obs["images"], "top": obs["images"]["left"]}, state=obs["state"])
    with pytest.raises(imitdiff.ImitDiffError, match="uint8"):
        policy.act(images={c: f.astype(np.float32) for c, f in obs["images"].items()}, state=obs["state"])
    with pytest.raises(imitdiff.ImitDiffError, match="frame's size"):
        policy.act(images=obs["images"], masks={"left": [np.ones((5, 5), np.uint8)]}, state=obs["state"])


def test_cpu_tier_can_be_lowered_and_gives_the_same_chunk():
    detected = imitdiff.cpu_tier()
    assert detected in ("avx512", "avx2", "neon", "scalar")
    obs = observation(0)
    chunks = {}
    for tier in [detected, "scalar"]:
        imitdiff.set_cpu_tier(tier)
        assert imitdiff.cpu_tier() == tier
        policy = imitdiff.Policy.load(str(TINY), backend="cpu")
        chunks[tier] = policy.act(images=obs["images"], masks=obs["masks"], state=obs["state"])
    imitdiff.set_cpu_tier(detected)
    np.testing.assert_allclose(chunks["scalar"], chunks[detected], rtol=0, atol=1e-4)
    with pytest.raises(imitdiff.ImitDiffError, match="not one of"):
        imitdiff.set_cpu_tier("sse9")
    with pytest.raises(imitdiff.ImitDiffError, match="does not run"):
        imitdiff.set_cpu_tier("avx2" if detected == "neon" else "neon")


def load(backend):
    try:
        return imitdiff.Policy.load(str(TINY), backend=backend)
    except imitdiff.ImitDiffError as e:
        if backend == "gpu" and "no GPU adapter" in str(e) and os.environ.get("CI") != "true":
            pytest.skip(str(e))
        raise


@pytest.mark.parametrize("backend", ["cpu", "gpu"])
def test_actions_match_pytorch_with_injected_noise(backend):
    """tools/reference/make_policy.py's PyTorch chunks for obs0 then obs1 (stacked), the same noise injected."""
    policy = load(backend)
    limit = 1e-4 if backend == "cpu" else 1e-3
    for o in (0, 1):
        got = policy.act(**observation(o), noise=FIXTURE["noise.ctm"])
        assert rel_l2(got, FIXTURE[f"expected.ctm.act{o}"][0]) < limit
    with pytest.raises(imitdiff.ImitDiffError, match="noise"):
        policy.act(**observation(0), noise=np.zeros(5, np.float32))


def test_backends_agree_for_one_seed():
    gpu, cpu = load("gpu"), load("cpu")
    for p in (gpu, cpu):
        p.set_seed(11)
    for o in (0, 1):
        assert rel_l2(gpu.act(**observation(o)), cpu.act(**observation(o))) < 1e-3


def test_paths_as_bytes_and_pathlike_and_huge_frames_refused_before_copying():
    assert imitdiff.Policy.load(os.fsencode(str(TINY)), backend="cpu").cameras == CAMERAS
    assert imitdiff.Policy.load(TINY, backend="cpu").cameras == CAMERAS
    with pytest.raises(TypeError, match="os.PathLike"):
        imitdiff.Policy.load(3)
    policy = imitdiff.Policy.load(TINY, backend="cpu")
    obs = observation(0)
    huge = np.broadcast_to(np.zeros(3, np.uint8), (30000, 30000, 3))  # a view: no 2.7 GB behind it
    with pytest.raises(imitdiff.ImitDiffError, match="max_frame_pixels"):
        policy.act(images={**obs["images"], "left": huge}, state=obs["state"])
    # Masks of any numeric dtype: non-zero is the object.
    as_u16 = {c: [m.astype(np.uint16) for m in ms] for c, ms in obs["masks"].items()}
    policy.set_seed(0)
    a = policy.act(images=obs["images"], masks=obs["masks"], state=obs["state"])
    policy.reset()
    policy.set_seed(0)
    np.testing.assert_array_equal(policy.act(images=obs["images"], masks=as_u16, state=obs["state"]), a)


def long_policy():
    """The tiny policy on a teacher sampler long enough (EDM Heun 1000: 1999 evaluations) to interrupt."""
    policy = imitdiff.Policy.load(TINY, backend="cpu")
    policy.set_sampler("edm_heun", steps=1000)
    return policy


def test_waiting_for_the_policy_leaves_other_python_threads_running():
    import threading
    import time
    policy, obs = long_policy(), observation(0)
    done = threading.Event()
    actor = threading.Thread(target=lambda: (policy.act(**obs), done.set()))
    actor.start()
    time.sleep(0.05)  # the actor holds the policy now
    waiter = threading.Thread(target=lambda: policy.backend)  # blocks on the policy until the act is done
    waiter.start()
    spins = 0
    while not done.is_set():
        spins += 1
    actor.join()
    waiter.join()
    # Had the waiter held the GIL while blocked, this thread could not have run until the act returned.
    assert spins > 10_000, spins


def test_ctrl_c_interrupts_a_long_act_and_the_policy_stays_usable():
    import _thread
    import threading
    import time
    policy, obs = long_policy(), observation(0)
    t0 = time.monotonic()
    policy.act(**obs)
    full = time.monotonic() - t0
    threading.Timer(0.05, _thread.interrupt_main).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        policy.act(**obs)
    assert time.monotonic() - t0 < full / 2, (time.monotonic() - t0, full)
    policy.set_sampler("ctm")  # waits for the interrupted step to finish in the background
    assert policy.act(**obs).shape == (8, 3)


def segmenter_policy(tmp_path):
    """The tiny policy with a small random segmenter beside it (the encoder preset of the segmenter fixture, a
    decoder at the neck's width); its weights are random tensors for whatever the load says is missing."""
    import json
    import re
    import shutil

    from safetensors import safe_open
    from safetensors.numpy import save_file

    d = tmp_path / "policy"
    shutil.copytree(TINY, d)
    with safe_open(str(ROOT / "tests" / "fixtures" / "segmenter.safetensors"), "np") as f:
        encoder = json.loads(f.metadata()["preset"])
    decoder = dict(embed_dim=256, image_size=encoder["image_size"], embedding_side=encoder["image_size"] // 16,
                   depth=1, heads=8, mlp_dim=64, iou_head_hidden=16)
    (d / "segmenter.json").write_text(json.dumps({"encoder": encoder, "decoder": decoder, "tracking": {"min_iou": -1}}))
    rng, tensors = np.random.default_rng(6), {}
    for _ in range(8):
        save_file(tensors, str(d / "segmenter.safetensors"))
        try:
            return imitdiff.Policy.load(str(d), backend="cpu")
        except imitdiff.ImitDiffError as e:
            missing = re.findall(r"missing `([^`]+)` \(expected shape \[([0-9, ]*)\]\)", str(e))
            assert missing, str(e)
            for name, shape in missing:
                dims = [int(x) for x in shape.split(", ")]
                if name.endswith("running_var") or (len(dims) == 1 and name.endswith(".weight")):
                    tensors[name] = np.ones(dims, np.float32)
                else:
                    fan_in = int(np.prod(dims[1:])) if len(dims) > 1 else 1
                    tensors[name] = (rng.standard_normal(dims) / np.sqrt(fan_in)).astype(np.float32)
    raise AssertionError("the load kept asking for more weights")


def test_a_policy_with_a_segmenter_takes_boxes_then_tracks_and_returns_the_masks(tmp_path):
    policy = segmenter_policy(tmp_path)
    assert policy.has_segmenter
    obs = observation(0)
    h, w = obs["images"]["left"].shape[:2]
    boxes = [[1.0, 2.0, w / 2, h / 2], [w / 4, h / 4, w - 1.0, h - 1.0]]
    chunk, objects = policy.act(images=obs["images"], state=obs["state"], masks={"right": obs["masks"]["right"]},
                                boxes={"left": np.array(boxes, np.float32)}, return_objects=True)
    assert chunk.shape == (8, 3) and np.isfinite(chunk).all()
    assert list(objects) == ["left"] and len(objects["left"]) == 2
    for o, b in zip(objects["left"], boxes):
        assert o["mask"].shape == (h, w) and o["mask"].dtype == np.uint8
        assert o["status"] == "tracked" and o["missed"] == 0 and o["prompt"] == pytest.approx(b)
    _, later = policy.act(images=obs["images"], state=obs["state"], masks={"left": "track"}, return_objects=True)
    assert len(later["left"]) == 2
    with pytest.raises(imitdiff.ImitDiffError, match="not both"):
        policy.act(images=obs["images"], state=obs["state"], masks={"left": "track"}, boxes={"left": boxes})
    with pytest.raises(imitdiff.ImitDiffError, match="x0, y0, x1, y1"):
        policy.act(images=obs["images"], state=obs["state"], boxes={"left": [[1, 2, 3]]})
    policy.reset()
    with pytest.raises(imitdiff.ImitDiffError, match="give its prompts"):
        policy.act(images=obs["images"], state=obs["state"], masks={"left": "track"})
    # One point per object instead of a box: the prompt comes back as (x, y).
    points = [[w / 4, h / 4], [w / 2, h / 2]]
    _, objects = policy.act(images=obs["images"], state=obs["state"], points={"left": np.array(points, np.float32)},
                            return_objects=True)
    assert [o["prompt"] for o in objects["left"]] == [pytest.approx(p) for p in points]
    with pytest.raises(imitdiff.ImitDiffError, match="boxes or points, not both"):
        policy.act(images=obs["images"], state=obs["state"], boxes={"left": boxes}, points={"left": points})
    with pytest.raises(imitdiff.ImitDiffError, match="x, y"):
        policy.act(images=obs["images"], state=obs["state"], points={"left": [[1, 2, 3]]})
    with pytest.raises(imitdiff.ImitDiffError, match=r"left\.prompts\[0\].*outside"):
        policy.act(images=obs["images"], state=obs["state"], points={"left": [[w, 0]]})
    plain = imitdiff.Policy.load(str(TINY), backend="cpu")
    assert not plain.has_segmenter
    with pytest.raises(imitdiff.ImitDiffError, match="segmenter.json"):
        plain.act(images=obs["images"], state=obs["state"], boxes={"left": boxes})
