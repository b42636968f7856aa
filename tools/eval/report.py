#!/usr/bin/env python3
"""Tables of closed-loop results (tools/eval/evaluate.py's JSON lines) in the paper's layout, as Markdown: success rate
per task x distraction level for each model (masks on / off), each model beside its no-mask ablation (`X` against
`no-X`), the EDM teacher against the CTM student with the action-head time beside each, how near the hand came to the
object in successes and in failures, success by where the object started, and the held-out object variants. The PNG
is a few small panels, one column per task: masks against no masks per distraction level (for the EDM teacher and
the CTM student), and the CTM student against its EDM teacher, with 95% Wilson intervals.

Usage: python tools/eval/report.py results/eval.jsonl [--out results/report]   -> report.md, report.png
"""
import argparse
import collections
import json
import os
import textwrap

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


LEVELS = ("clean", "mild", "severe")
# The comparisons docs/results.md makes, per task: the masked model against its no-mask twin (the same recipe, the
# same seeds) for the EDM teacher and for the CTM student, and the shipped CTM student against its EDM teacher. A row
# `X-x150` is X over 150 episodes. A task not named here, or a name missing from the rows, falls back to the pairs
# auto_pairs() finds.
CHART = {
    "button-press": {"masks": {"edm_heun": ("masks-teacher-7k", "no-masks-teacher-7k"),
                               "ctm": ("masks-7k-student-3k", "no-masks-7k-student-3k")},
                     "samplers": ("masks-teacher-7k", "masks-7k-student-3k")},
    "drawer-open": {"masks": {"edm_heun": ("masks", "no-masks"), "ctm": ("masks-student-3k", "no-masks-student-3k")},
                    "samplers": ("masks", "masks-student-dagger")},
    "pick-place": {"masks": {"edm_heun": ("masks", "no-masks"), "ctm": ("masks", "no-masks")},
                   "samplers": ("masks", "masks")},
}
SAMPLER_NAMES = {"edm_heun": "EDM teacher", "ctm": "CTM student"}


def wilson(k, n, z=1.96):
    """The 95% Wilson score interval of k successes in n episodes, as fractions."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def model_of(name):
    """`X-x150` (X re-run over 150 episodes) is model X."""
    head, _, tail = name.rpartition("-x")
    return head if head and tail.isdigit() else name


def cells_by_model(rows):
    """{(model, task, sampler, level): {episodes: row}} of the rows on the stock objects."""
    cells = collections.defaultdict(dict)
    for r in rows:
        if r["variant"] == "none":
            cells[(model_of(r["name"]), r["task"], r["sampler"], r["level"])][r["episodes"]] = r
    return cells


def side_by_side(cells, keys):
    """The rows of `keys` to compare, on the most episodes they all have (so on the same seeds); where they share
    no count, each its longest run. A key without rows gives None."""
    runs = [cells.get(k, {}) for k in keys]
    common = set.intersection(*[set(r) for r in runs if r]) if any(runs) else set()
    return [(r[max(common)] if common else r[max(r)]) if r else None for r in runs]


def auto_pairs(cells, task):
    """The chart's pairs for a task CHART does not name: per sampler the `X` / `no-X` pair with the most cells, and
    the model with the most cells under both samplers."""
    models = {m for (m, t, _, _) in cells if t == task}
    def count(m, s):
        return sum(1 for (m2, t, s2, _) in cells if (m2, t, s2) == (m, task, s))
    masks = {}
    for s in SAMPLER_NAMES:
        pairs = [(m[3:], m) for m in models if m.startswith("no-") and count(m, s) and count(m[3:], s)]
        if pairs:
            masks[s] = max(pairs, key=lambda p: (count(p[0], s) + count(p[1], s), p))
    both = [m for m in models if all(count(m, s) for s in SAMPLER_NAMES)]
    samplers = max(both, key=lambda m: (sum(count(m, s) for s in SAMPLER_NAMES), m)) if both else None
    return {"masks": masks, "samplers": (samplers, samplers) if samplers else None}


def chart_pairs(cells, task):
    spec, auto = CHART.get(task, {}), auto_pairs(cells, task)
    have = {(m, s) for (m, t, s, _) in cells if t == task}
    masks = {s: pair for s, pair in spec.get("masks", {}).items() if all((m, s) in have for m in pair)}
    samplers = spec.get("samplers")
    if samplers and not all((m, s) in have for m, s in zip(samplers, SAMPLER_NAMES)):
        samplers = None
    return {"masks": masks or auto["masks"], "samplers": samplers or auto["samplers"]}


def bars(ax, groups, colours):
    """One group of bars per level: success with its 95% interval, successes/episodes above each bar, and `not run`
    where a cell has no row (so that a missing bar does not read as 0%)."""
    width = 0.8 / max(1, len(colours))
    for i, level_rows in enumerate(groups):
        for j, r in enumerate(level_rows):
            x = i + (j - (len(colours) - 1) / 2) * width
            if r is None:
                ax.text(x, 1.5, "not run", rotation=90, ha="center", va="bottom", fontsize=8, color="0.45")
                continue
            k, n = r["successes"], r["episodes"]
            lo, hi = wilson(k, n)
            ax.bar(x, 100 * k / n, width * 0.92, color=colours[j])
            ax.errorbar(x, 100 * k / n, yerr=[[100 * (k / n - lo)], [100 * (hi - k / n)]], fmt="none",
                        ecolor="0.15", elinewidth=1.2, capsize=3)
            ax.text(x, 100 * hi + 2, f"{k}/{n}", rotation=90, ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(groups)), LEVELS, fontsize=10)
    ax.set_xlim(-0.55, len(groups) - 0.45)
    ax.set_ylim(0, 122)
    ax.set_yticks(range(0, 101, 20))
    ax.grid(axis="y", color="0.88", linewidth=0.8)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)


def chart(rows, path):
    """Two rows of small panels, one column per task: masks against no masks per distraction level (the EDM teacher
    and the CTM student), and the CTM student against its EDM teacher, with 95% Wilson intervals."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    cells = cells_by_model(rows)
    tasks = sorted({t for (_, t, _, _) in cells})
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.6 * len(tasks) + 2.4, 9.2), squeeze=False, sharey=True)
    mask_colours = {("edm_heun", 0): "#1f5fa8", ("edm_heun", 1): "#d9620b", ("ctm", 0): "#86b6e8",
                    ("ctm", 1): "#f6b57f"}
    sampler_colours = {"edm_heun": "#4d4d4d", "ctm": "#2a9d8f"}
    shown = set()
    for col, task in enumerate(tasks):
        pairs = chart_pairs(cells, task)
        shown |= set(pairs["masks"])
        ax = axes[0][col]
        keys, colours, named = [], [], []
        for s, (on, off) in pairs["masks"].items():
            for j, m in enumerate((on, off)):
                keys.append((m, s))
                colours.append(mask_colours[(s, j)])
            named.append(f"{SAMPLER_NAMES[s].split()[0]}: {on} / {off}")
        groups = []
        for lv in LEVELS:
            level_rows = []
            for s in pairs["masks"]:  # each pair on its own common episodes
                level_rows += side_by_side(cells, [(m, task, s2, lv) for (m, s2) in keys if s2 == s])
            groups.append(level_rows)
        bars(ax, groups, colours)
        ax.set_title(f"{task}: masks against no masks\n" + "\n".join(named), fontsize=10.5, loc="left")
        ax = axes[1][col]
        teacher, student = pairs["samplers"] or (None, None)
        groups = [side_by_side(cells, [(teacher, task, "edm_heun", lv), (student, task, "ctm", lv)]) for lv in LEVELS]
        bars(ax, groups, [sampler_colours["edm_heun"], sampler_colours["ctm"]])
        names = (f"EDM: {teacher}, CTM: {student}" if teacher != student else f"{teacher}, both samplers") \
            if teacher else "no model run with both samplers"
        ax.set_title(f"{task}: EDM teacher against CTM student\n{names}", fontsize=10.5, loc="left")
    for row in axes:
        row[0].set_ylabel("success (%)", fontsize=10)
    legends = [[Patch(color=mask_colours[(s, j)], label=f"{SAMPLER_NAMES[s]}, {'masks' if j == 0 else 'no masks'}")
                for s in SAMPLER_NAMES if s in shown for j in (0, 1)],
               [Patch(color=sampler_colours[s], label=lab) for s, lab in
                (("edm_heun", "EDM teacher\n(Heun, 18 steps)"), ("ctm", "CTM student\n(1 step)"))]]
    fig.suptitle("Closed-loop success in Meta-World through the Rust runtime", fontsize=14, x=0.01, ha="left")
    notes = ["Bars: success rate; whiskers: 95% Wilson interval; above each bar: successes/episodes (the bars of a "
             "pair on the same seeds)."]
    if set(tasks) & set(CHART):
        notes.append("mild is zero-shot for button-press and drawer-open (trained on clean + severe); pick-place is "
                     "trained on clean scenes only.")
    fig.text(0.01, 0.008, "\n".join(textwrap.fill(n, int(15 * fig.get_figwidth())) for n in notes), fontsize=9,
             color="0.3")
    fig.tight_layout(rect=(0, 0.04, 1 - 2.3 / fig.get_figwidth(), 0.97))
    for row, handles in zip(axes, legends):
        box = row[-1].get_position()
        fig.legend(handles=handles, loc="center left", bbox_to_anchor=(box.x1 + 0.01, (box.y0 + box.y1) / 2),
                   fontsize=9.5, frameon=False)
    fig.savefig(path, dpi=100)
    plt.close(fig)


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

    chart(rows, args.out + ".png")
    print(f"wrote {args.out}.md and {args.out}.png")


if __name__ == "__main__":
    main()
