#!/usr/bin/env python3
"""Tables of closed-loop results (tools/eval/evaluate.py's JSON lines) in the paper's layout, as Markdown and a PNG
chart: success rate per task x distraction level for each model (masks on / off), each model beside its no-mask
ablation (`X` against `no-X`), the EDM teacher against the CTM student with the action-head time beside each, how
near the hand came to the object in successes and in failures, success by where the object started, and the
held-out object variants.

Usage: python tools/eval/report.py results/eval.jsonl [--out results/report]   -> report.md, report.png
"""
import argparse
import collections
import json
import os

import numpy as np


def load(path):
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def cell(r):
    return f"{100 * r['success_rate']:.0f}% ({r['successes']}/{r['episodes']})"


def table(rows, row_key, col_key, title):
    cols = sorted({col_key(r) for r in rows}, key=str)
    groups = collections.OrderedDict()
    for r in rows:
        groups.setdefault(row_key(r), {})[col_key(r)] = r
    out = [f"**{title}**", "", "| | " + " | ".join(map(str, cols)) + " |", "|---" * (len(cols) + 1) + "|"]
    for k, by_col in groups.items():
        out.append(f"| {k} | " + " | ".join(cell(by_col[c]) if c in by_col else "" for c in cols) + " |")
    return "\n".join(out) + "\n"


def mask_pairs(rows):
    """Each model `X` beside `no-X`, the same recipe trained and run without masks, cell by cell."""
    by_key = {(r["name"], r["task"], r["sampler"], r["level"]): r for r in rows}
    out = ["**Masks on against masks off (the same recipe)**", "",
           "| model / task | sampler | level | masks | no masks | difference | seeds only one solved (masks / none) |",
           "|---|---|---|---|---|---|---|"]
    for (name, task, sampler, level), off in by_key.items():
        on = by_key.get((name[len("no-"):], task, sampler, level)) if name.startswith("no-") else None
        if on:
            points = 100 * (on["success_rate"] - off["success_rate"])
            # The same seeds are the same scenes: the episodes that split the two models (older rows lack outcomes).
            split = ""
            if "outcomes" in on and "outcomes" in off:
                pairs = list(zip(on["outcomes"], off["outcomes"]))
                split = f"{pairs.count(('1', '0'))} / {pairs.count(('0', '1'))}"
            out.append(f"| {on['name']} / {task} | {sampler} | {level} | {cell(on)} | {cell(off)} | {points:+.0f} "
                       f"| {split} |")
    return "\n".join(out) + "\n" if len(out) > 4 else None


def approaches(rows):
    """How near the hand came to the task object, in successes and in failures (rows that recorded it)."""
    rows = [r for r in rows if "closest_approach_m" in r]
    if not rows:
        return None
    out = ["**Closest approach of the hand to the task object: median cm (episodes)**", "",
           "| model / task | sampler | level | successes | failures |", "|---|---|---|---|---|"]
    for r in rows:
        near = {k: [100 * d for o, d in zip(r["outcomes"], r["closest_approach_m"]) if o == k] for k in "10"}
        med = {k: f"{np.median(v):.1f} ({len(v)})" if v else "" for k, v in near.items()}
        out.append(f"| {r['name']} / {r['task']} | {r['sampler']} | {r['level']} | {med['1']} | {med['0']} |")
    return "\n".join(out) + "\n"


OFFSET_SPLIT_M = 0.05  # half of Meta-World's +-10 cm lateral placement range (button-press, pick-place, drawer-open)


def by_object_offset(rows):
    """Successes split by the task object's lateral start offset |x| from the table's midline (rows that recorded
    it): scenes nearer the edge of the placement range ask the policy to reach further sideways."""
    rows = [r for r in rows if "object_start_m" in r]
    if not rows:
        return None
    cm = f"{100 * OFFSET_SPLIT_M:.0f} cm"
    out = ["**Success by where the task object started: lateral offset from the midline**", "",
           f"| model / task | sampler | level | offset < {cm} | offset >= {cm} |", "|---|---|---|---|---|"]
    for r in rows:
        wide = [abs(xyz[0]) >= OFFSET_SPLIT_M for xyz in r["object_start_m"]]
        split = {w: [o == "1" for o, wi in zip(r["outcomes"], wide) if wi == w] for w in (False, True)}
        share = {w: f"{100 * np.mean(v):.0f}% ({sum(v)}/{len(v)})" if v else "" for w, v in split.items()}
        out.append(f"| {r['name']} / {r['task']} | {r['sampler']} | {r['level']} | {share[False]} | {share[True]} |")
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("results")
    ap.add_argument("--out", default="results/report")
    args = ap.parse_args()
    rows = load(args.results)
    order = {"clean": 0, "mild": 1, "severe": 2}
    rows.sort(key=lambda r: (r["name"], r["sampler"], r["task"], order.get(r["level"], 9), r["variant"]))
    md = []
    base = [r for r in rows if r["variant"] == "none"]
    ctm = [r for r in base if r["sampler"] == "ctm"]
    if ctm:
        md.append(table(ctm, lambda r: f"{r['name']} / {r['task']}", lambda r: r["level"],
                        "Success by distraction level (CTM student)"))
    pairs = mask_pairs(base)
    if pairs:
        md.append(pairs)
    # Every level at which some model was run with more than one sampler.
    levels = {lv for lv in order if len({r["sampler"] for r in base if r["level"] == lv}) > 1}
    by_sampler = [r for r in base if r["level"] in levels]
    if by_sampler:
        md.append(table(by_sampler, lambda r: f"{r['name']} / {r['task']}", lambda r: f"{r['sampler']} {r['level']}",
                        "EDM teacher against CTM student"))
        md.append("| model / task | sampler | action head (median ms) | backend |\n|---|---|---|---|")
        # One row per model and sampler, from its first level (the head's time does not depend on the scene).
        first = {}
        for r in by_sampler:
            first.setdefault((r["name"], r["task"], r["sampler"]), r)
        md.extend(f"| {r['name']} / {r['task']} | {r['sampler']} | {r['action_head_ms_median']:.2f} | {r['backend']} |"
                  for r in first.values())
        md.append("")
    near = approaches(base)
    if near:
        md.append(near)
    offsets = by_object_offset(base)
    if offsets:
        md.append(offsets)
    zero = [r for r in rows if r["variant"] != "none"]
    if zero:
        md.append(table(zero, lambda r: f"{r['name']} / {r['task']} / {r['level']}", lambda r: r["variant"],
                        "Held-out objects (zero-shot)"))
    # What each model is, as its policy's config describes it (rows from before evaluate.py recorded it: none).
    models = {f"{r['name']} / {r['task']} ({r['sampler']})": r["trained_as"] for r in rows if r.get("trained_as")}
    if models:
        md.append("**Models**\n\n" + "\n".join(f"- {k}: {v}" for k, v in models.items()) + "\n")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out + ".md", "w") as f:
        f.write("\n".join(md))
    print("\n".join(md))

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    labels = [f"{r['name']}\n{r['task']}\n{r['sampler']} {r['level']}"
              + ("" if r["variant"] == "none" else f" {r['variant']}") for r in rows]
    fig, ax = plt.subplots(figsize=(max(6, 0.9 * len(rows)), 4))
    ax.bar(range(len(rows)), [100 * r["success_rate"] for r in rows],
           color=["tab:blue" if "no" not in r["name"] else "tab:orange" for r in rows])
    ax.set_xticks(range(len(rows)), labels, fontsize=7)
    ax.set_ylabel("success %")
    ax.set_ylim(0, 100)
    ax.set_title("Closed-loop success in Meta-World through the Rust runtime")
    fig.tight_layout()
    fig.savefig(args.out + ".png", dpi=110)
    print(f"wrote {args.out}.md and {args.out}.png")


if __name__ == "__main__":
    main()
