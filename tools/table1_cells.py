#!/usr/bin/env python3
"""Table 1's cells from a campaign of `tools/table1_equal_budget.sh`: per method, mean +- sample sd
over its seeds (each seed's value in brackets).

    python3 tools/table1_cells.py RUNS_DIR [EVAL_JSON_NAME]

First table: each run's last learning-curve point (`curve.jsonl`): updates, success, the best
point, strict per-episode success, return, and the share of episodes where a fall (or Strike's
forbidden contact) ended the strict rule. Second table: each run's Table 1 evaluation
(`eval_seed0.json` by default, the script's `eval`), with the motion quality of its recorded
episodes: success, strict, return, fell or failed, pose distance to the nearest motion-capture
pose (deg), pelvis height (m), foot skating (m/s), jerk (m/s^3). Standard library only.
"""
import glob
import json
import os
import statistics as st
import sys

NAMES = {
    "tt": "Task Tokens",
    "tt64": "Task Tokens, 64,64 encoder",
    "ttjc": "Task Tokens + J.C.",
    "ft": "fine-tune",
    "ftim": "fine-tune (imitated start)",
    "scratch": "PPO from scratch",
}


def cell(values, digits=1):
    if len(values) > 1:
        return f"{st.mean(values):.{digits}f} +- {st.stdev(values):.{digits}f}"
    return f"{values[0]:.{digits}f}"


def seeds(values):
    return ", ".join(f"{v:.1f}" for v in values)


def runs_of(root, method):
    return sorted(glob.glob(os.path.join(root, f"{method}-s*")))


def curve_rows(root):
    print("| row | seeds | updates | last curve point | best point | strict | return | fell or failed % |")
    print("|---|---|---|---|---|---|---|---|")
    for m, name in NAMES.items():
        last, best, ret, fell, strict, ups = [], [], [], [], [], []
        for run in runs_of(root, m):
            path = os.path.join(run, "curve.jsonl")
            if not os.path.exists(path):
                continue
            pts = [json.loads(l) for l in open(path) if l.strip()]
            if not pts:
                continue
            p = pts[-1]
            ups.append(p["update"])
            last.append(100 * p["success"]["rate"])
            best.append(max(100 * q["success"]["rate"] for q in pts))
            strict.append(100 * p["strict_episode"]["rate"])
            ret.append(p["mean_return"])
            fell.append(100 * p["rule_fired_rate"])
        if last:
            print(f"| {name} | {len(last)} | {min(ups)}-{max(ups)} | **{cell(last)}** ({seeds(last)}) "
                  f"| {cell(best)} | {cell(strict)} | {cell(ret)} | {cell(fell)} |")


def unscaled(results):
    """The sweep's unscaled point (or the only result)."""
    for r in results:
        if r["parameter"] == "none" or abs(r["scale"] - 1.0) < 1e-6:
            return r["result"]
    raise ValueError("no unscaled result")


def eval_rows(root, name_of_json):
    print("| row | seeds | success | strict | return | fell or failed % | pose distance | pelvis | skating | jerk |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    nan = float("nan")
    for m, name in NAMES.items():
        rows = []
        for run in runs_of(root, m):
            path = os.path.join(run, name_of_json)
            if not os.path.exists(path):
                continue
            r = unscaled(json.load(open(path)))
            q = r.get("quality") or {}
            rows.append((100 * r["success"]["rate"], 100 * r["strict_episode"]["rate"],
                         r["mean_return"], 100 * r["rule_fired_rate"],
                         q.get("pose_distance", nan), q.get("pelvis_height", nan),
                         q.get("skating", nan), q.get("jerk", nan)))
        if not rows:
            continue
        c = list(zip(*rows))
        print(f"| {name} | {len(rows)} | **{cell(c[0])}** ({seeds(c[0])}) | {cell(c[1])} | {cell(c[2])} "
              f"| {cell(c[3])} | {cell(c[4])} | {cell(c[5], 3)} | {cell(c[6], 3)} | {cell(c[7], 0)} |")


def main():
    if len(sys.argv) < 2 or sys.argv[1] in ("-h", "--help"):
        print(__doc__)
        sys.exit(0 if len(sys.argv) >= 2 else 2)
    root = sys.argv[1]
    curve_rows(root)
    print()
    eval_rows(root, sys.argv[2] if len(sys.argv) > 2 else "eval_seed0.json")


if __name__ == "__main__":
    main()
