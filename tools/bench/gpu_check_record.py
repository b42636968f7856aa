#!/usr/bin/env python3
"""Gathers tools/bench/gpu_check.sh's step outputs into one JSON record (rewritten after every step).
Usage: python tools/bench/gpu_check_record.py WORK_DIR OUT.json [--summary]"""
import glob
import json
import os
import sys


def parsed(path):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def main():
    work, dest = sys.argv[1], sys.argv[2]
    with open(os.path.join(work, "steps.jsonl")) as f:
        record = {"steps": [json.loads(line) for line in f]}
    for name in ["nvidia_smi", "info"] + [f"test_{t}" for t in ("backend_ops", "perception", "action_head", "policy", "segmenter")]:
        path = os.path.join(work, f"{name}.out")
        record[name] = open(path).read()[-4000:] if os.path.exists(path) else None
    for path in sorted(glob.glob(os.path.join(work, "*.out"))):
        name = os.path.basename(path)[:-4]
        if name.startswith(("bench_", "profile_", "kernels_", "torch_")):
            record[name] = parsed(path)
    for path in sorted(glob.glob(os.path.join(work, "segmenter_*.json"))):  # bench_segmenter.py's --json
        record[os.path.basename(path)[:-5]] = parsed(path)
    with open(dest, "w") as f:
        json.dump(record, f, indent=1)
    if "--summary" in sys.argv:
        failed = [s["step"] for s in record["steps"] if s["rc"] != "0"]
        print(f"wrote {dest}; steps failed or skipped: {failed or 'none'}")


if __name__ == "__main__":
    main()
