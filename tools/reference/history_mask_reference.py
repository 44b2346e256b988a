#!/usr/bin/env python3
"""Reference of MaskedMimic's history-token masks after a reset (golden file for the runtime).

MaskedMimic's environments keep one validity flag per stored history frame (`valid_hist_buf`, a
history buffer of `frames + 1` booleans whose index 0 is the current frame). As read from
ProtoMotions v1 (`phys_anim/envs/masked_mimic/common.py`, `envs/env_utils/general.py`,
`masked_mimic_utils.build_historical_body_poses`):

- a reset at the start of a motion (motion time 0, so no earlier reference frames exist) clears
  every flag but the current frame's;
- a step computes the observation first, then shifts the buffer by one frame (the oldest drops
  out) and marks the new current frame valid;
- the history tokens read the stored frames 1..frames, every `stride`-th one (1, 1 + stride,
  ...), and a token is visible exactly when the flag of the frame it reads is set.

This script replays that with plain lists (no ProtoMotions code) for the runtime's model sizes
and writes, for k = 0..frames + 10 steps after a reset, the visibility of each history token at
the observation of step k.

Usage:  python tools/reference/history_mask_reference.py --out runtime/tests/fixtures/history_masks.json
"""

import argparse
import json

SIZES = [
    {"name": "v1", "frames": 120, "stride": 8, "tokens": 15},
    {"name": "small", "frames": 12, "stride": 4, "tokens": 3},
]


def replay(frames, stride, tokens, steps):
    valid = [False] * (frames + 1)
    valid[0] = True  # reset: only the current frame exists
    masks = []
    for _ in range(steps + 1):
        hist = valid[1:]  # frames 1..frames ago
        masks.append([int(hist[stride * i]) for i in range(tokens)])
        valid = [True] + valid[:-1]  # shift by one frame, the new current frame is valid
    return masks


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    out = {"generator": "tools/reference/history_mask_reference.py", "sizes": []}
    for s in SIZES:
        masks = replay(s["frames"], s["stride"], s["tokens"], s["frames"] + 10)
        out["sizes"].append(dict(s, masks_after_steps=masks))
    with open(args.out, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
