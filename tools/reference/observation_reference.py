#!/usr/bin/env python3
"""Independent numpy reference of the runtime's observations, and writer of golden fixtures.

Written from the specifications (HUMANOID.md section 3, BFM.md sections 2-4), not from the Rust code:
quaternions (stored x, y, z, w) are turned into rotation matrices here and all geometry is done with
matrices in float64. The inputs are rounded to float32 first, so that the Rust side (which computes
in f32) sees exactly the same numbers.

Usage:
    python tools/reference/observation_reference.py [--out runtime/tests/fixtures/observation]

Writes `golden.json` with self observations, history tokens (after a known push sequence) and
target-pose tokens for the 24-body SMPL humanoid, plus one object token.
"""

import argparse
import json
import math
import os

import numpy as np

SMPL_BODY_NAMES = [
    "Pelvis", "L_Hip", "L_Knee", "L_Ankle", "L_Toe", "R_Hip", "R_Knee", "R_Ankle", "R_Toe",
    "Torso", "Spine", "Chest", "Neck", "Head", "L_Thorax", "L_Shoulder", "L_Elbow", "L_Wrist",
    "L_Hand", "R_Thorax", "R_Shoulder", "R_Elbow", "R_Wrist", "R_Hand",
]
CONDITIONING = ["L_Ankle", "R_Ankle", "Pelvis", "Head", "L_Hand", "R_Hand"]
N = len(SMPL_BODY_NAMES)
CONTROL_DT = float(np.float32(1.0 / 30.0))


# ---------------------------------------------------------------- rotation math (matrices)

def quat_to_matrix(q):
    """Rotation matrix of a quaternion [x, y, z, w] (normalised here)."""
    q = np.asarray(q, dtype=np.float64)
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rot_z(angle):
    """Rotation matrix about world z."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def heading_yaw(rot):
    """Yaw of a rotation matrix from its rotated x axis (first column)."""
    return math.atan2(rot[1, 0], rot[0, 0])


def six_d(rot):
    """Tangent-normal 6-D: R (1,0,0) then R (0,0,1), i.e. the first and last columns."""
    return np.concatenate([rot[:, 0], rot[:, 2]])


def random_quat(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def matrix_to_quat(m):
    """A quaternion [x, y, z, w] of a rotation matrix (for writing inputs)."""
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return np.array([x, y, z, w])


def f32(a):
    """Round to float32 and back, so both implementations see identical inputs."""
    return np.asarray(a, dtype=np.float32).astype(np.float64)


# ---------------------------------------------------------------- inputs

def random_bodies(rng, yaw=None, tilt=0.3, scale_quats=False):
    """A random 24-body state, array [N, 13]: position 3, rotation xyzw 4, lin vel 3, ang vel 3."""
    b = np.zeros((N, 13))
    yaw = rng.uniform(-math.pi, math.pi) if yaw is None else yaw
    tilt_axis = rng.normal(size=3)
    tilt_axis /= np.linalg.norm(tilt_axis)
    angle = rng.uniform(-tilt, tilt)
    k = np.array([[0, -tilt_axis[2], tilt_axis[1]], [tilt_axis[2], 0, -tilt_axis[0]],
                  [-tilt_axis[1], tilt_axis[0], 0]])
    tilt_m = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    root = rng.uniform(-3, 3, size=3)
    root[2] = rng.uniform(0.6, 1.0)
    b[0, 0:3] = root
    b[0, 3:7] = matrix_to_quat(rot_z(yaw) @ tilt_m)
    for i in range(1, N):
        b[i, 0:3] = root + rng.uniform(-0.9, 0.9, size=3)
        b[i, 3:7] = random_quat(rng)
    if scale_quats:
        b[:, 3:7] *= rng.uniform(0.8, 1.25, size=(N, 1))
    b[:, 7:10] = rng.normal(scale=1.5, size=(N, 3))
    b[:, 10:13] = rng.normal(scale=3.0, size=(N, 3))
    return f32(b)


# ---------------------------------------------------------------- observations

def self_observation(bodies, ground):
    root_pos = bodies[0, 0:3]
    h_inv = rot_z(-heading_yaw(quat_to_matrix(bodies[0, 3:7])))
    parts = [[bodies[0, 2] - ground]]
    parts += [h_inv @ (bodies[i, 0:3] - root_pos) for i in range(1, N)]
    parts += [six_d(h_inv @ quat_to_matrix(bodies[i, 3:7])) for i in range(N)]
    parts += [h_inv @ bodies[i, 7:10] for i in range(N)]
    parts += [h_inv @ bodies[i, 10:13] for i in range(N)]
    return np.concatenate(parts)


def history_tokens(past, current, stride, count, dt):
    """`past[k]` is the pose k+1 steps ago (past[0] = the latest pushed)."""
    root_pos = current[0, 0:3]
    h_inv = rot_z(-heading_yaw(quat_to_matrix(current[0, 3:7])))
    positions, rotations = [], []
    for i in range(count):
        frame = past[stride * i]
        positions.append(np.concatenate([h_inv @ (frame[b, 0:3] - root_pos) for b in range(N)]))
        rotations.append(np.concatenate([six_d(h_inv @ quat_to_matrix(frame[b, 3:7])) for b in range(N)]))
    flat = np.concatenate([np.concatenate(positions), np.concatenate(rotations)])
    rows = flat.reshape(count, 9 * N)
    times = np.array([[(1 + stride * i) * dt] for i in range(count)])
    return np.concatenate([rows, times], axis=1).reshape(-1)


def target_pose_token(current, target):
    """target: dict with time_offset, bodies {index: {position?, rotation?}}, root_heading?, root_velocity?"""
    root_pos = current[0, 0:3]
    root_m = quat_to_matrix(current[0, 3:7])
    yaw = heading_yaw(root_m)
    h_inv = rot_z(-yaw)
    out = []
    for name in CONDITIONING:
        idx = SMPL_BODY_NAMES.index(name)
        t = target["bodies"].get(idx, {})
        trans = np.zeros(12)
        tmask = 0.0
        if "position" in t:
            p = np.asarray(t["position"])
            trans[0:3] = h_inv @ (p - current[idx, 0:3])
            trans[6:9] = h_inv @ (p - root_pos)
            tmask = 1.0
        rot = np.zeros(12)
        rmask = 0.0
        if "rotation" in t:
            qt = quat_to_matrix(t["rotation"])
            qc = quat_to_matrix(current[idx, 3:7])
            rot[0:6] = six_d(qc.T @ qt)
            rot[6:12] = six_d(h_inv @ qt)
            rmask = 1.0
        out += [trans * tmask, [tmask], rot * rmask, [rmask]]
    trans = np.zeros(12)
    tmask = 0.0
    if target.get("root_heading") is not None:
        rel = six_d(rot_z(target["root_heading"] - yaw))
        trans = np.concatenate([rel, rel])
        tmask = 1.0
    rot = np.zeros(12)
    rmask = 0.0
    if target.get("root_velocity") is not None:
        vx, vy = target["root_velocity"]
        v = h_inv @ np.array([vx, vy, 0.0])
        rot = np.concatenate([v, np.zeros(3), v, np.zeros(3)])
        rmask = 1.0
    out += [trans, [tmask], rot, [rmask], [target["time_offset"], 1.0]]
    visible = tmask > 0 or rmask > 0 or any(
        "position" in t or "rotation" in t for t in target["bodies"].values())
    return np.concatenate([np.asarray(o, dtype=np.float64) for o in out]), bool(visible)


def object_token(bodies, position, rotation, half_extents, cls):
    root_pos = bodies[0, 0:3]
    h_inv = rot_z(-heading_yaw(quat_to_matrix(bodies[0, 3:7])))
    r = quat_to_matrix(rotation)
    corners = []
    for c in range(8):
        s = np.array([1.0 if c & 1 else -1.0, 1.0 if c & 2 else -1.0, 1.0 if c & 4 else -1.0])
        corners.append(h_inv @ (np.asarray(position) + r @ (s * np.asarray(half_extents)) - root_pos))
    one_hot = np.zeros(7)
    one_hot[cls] = 1.0
    return np.concatenate(corners + [six_d(h_inv @ r), one_hot])


# ---------------------------------------------------------------- fixtures

def num(v):
    return float("%.9g" % v)


def nums(a):
    return [num(v) for v in np.asarray(a, dtype=np.float64).reshape(-1)]


def bodies_json(b):
    return [nums(row) for row in b]


def main():
    ap = argparse.ArgumentParser()
    here = os.path.dirname(os.path.abspath(__file__))
    default_out = os.path.join(here, "..", "..", "runtime", "tests", "fixtures", "observation")
    ap.add_argument("--out", default=default_out)
    ap.add_argument("--seed", type=int, default=20240611)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    # Self observation.
    self_cases = []
    for kind in ["plain", "tilted", "unnormalised_quats"]:
        b = random_bodies(rng, tilt=1.2 if kind == "tilted" else 0.3,
                          scale_quats=kind == "unnormalised_quats")
        ground = float(f32(rng.uniform(-0.2, 0.2)))
        self_cases.append({"name": kind, "bodies": bodies_json(b), "ground_height": num(ground),
                           "expected": nums(self_observation(b, ground))})

    # History: a small pool of poses and a push sequence of indices into it.
    pool = [random_bodies(rng) for _ in range(6)]
    history_cases = []
    for frames, stride, count, pushes, checkpoints in [(120, 8, 15, 130, [0, 37, 130]),
                                                       (10, 3, 3, 23, [5, 23])]:
        reset = int(rng.integers(len(pool)))
        seq = [int(v) for v in rng.integers(len(pool), size=pushes)]
        snapshots = []
        for cp in checkpoints:
            current = int(rng.integers(len(pool)))
            # past[k] = frame k+1 steps ago, the reset pose fills everything older than the pushes.
            pushed = [pool[reset]] * frames + [pool[i] for i in seq[:cp]]
            past = pushed[::-1][:frames]
            snapshots.append({"after_pushes": cp, "current": current,
                              "expected": nums(history_tokens(past, pool[current], stride, count,
                                                              CONTROL_DT))})
        history_cases.append({"frames": frames, "stride": stride, "count": count,
                              "control_dt": num(CONTROL_DT), "reset": reset, "pushes": seq,
                              "snapshots": snapshots})

    # Target-pose tokens.
    current = random_bodies(rng)
    idx = {name: SMPL_BODY_NAMES.index(name) for name in SMPL_BODY_NAMES}

    def rand_pos():
        return nums(f32(current[0, 0:3] + rng.uniform(-1.5, 1.5, size=3)))

    def rand_rot():
        return nums(f32(random_quat(rng)))

    targets = [
        {"time_offset": 0.3,
         "bodies": {idx[n]: {"position": rand_pos(), "rotation": rand_rot()} for n in CONDITIONING},
         "root_heading": num(f32(rng.uniform(-3, 3))),
         "root_velocity": nums(f32(rng.uniform(-3, 3, size=2)))},
        {"time_offset": 1.0, "bodies": {idx["Pelvis"]: {"position": rand_pos()}},
         "root_heading": num(f32(rng.uniform(-3, 3))), "root_velocity": None},
        {"time_offset": 0.5, "bodies": {idx["R_Hand"]: {"position": rand_pos()}},
         "root_heading": None, "root_velocity": None},
        {"time_offset": 0.0666667, "bodies": {idx["Head"]: {"rotation": rand_rot()},
                                              idx["L_Ankle"]: {"position": rand_pos()}},
         "root_heading": None, "root_velocity": nums(f32(rng.uniform(-3, 3, size=2)))},
        {"time_offset": 0.2, "bodies": {}, "root_heading": None, "root_velocity": None},
    ]
    target_cases = []
    for t in targets:
        token, visible = target_pose_token(current, t)
        target_cases.append({
            "time_offset": num(f32(t["time_offset"])),
            "bodies": [{"body": k, "position": v.get("position"), "rotation": v.get("rotation")}
                       for k, v in t["bodies"].items()],
            "root_heading": t["root_heading"],
            "root_velocity": t["root_velocity"],
            "expected": nums(token),
            "visible": visible,
        })

    # Object token.
    obj_pos = nums(f32(current[0, 0:3] + rng.uniform(-2, 2, size=3)))
    obj_rot = rand_rot()
    obj_half = nums(f32(rng.uniform(0.1, 1.0, size=3)))
    object_case = {"position": obj_pos, "rotation": obj_rot, "half_extents": obj_half, "class": 3,
                   "expected": nums(object_token(current, np.array(obj_pos), np.array(obj_rot),
                                                 np.array(obj_half), 3))}

    golden = {
        "generator": "tools/reference/observation_reference.py",
        "seed": args.seed,
        "body_names": SMPL_BODY_NAMES,
        "self_observation": self_cases,
        "history": {"pool": [bodies_json(p) for p in pool], "cases": history_cases},
        "target_pose": {"current": bodies_json(current), "cases": target_cases},
        "object": {"current": bodies_json(current), **object_case},
    }
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, "golden.json")
    with open(path, "w") as f:
        json.dump(golden, f, separators=(",", ":"))
        f.write("\n")
    print(f"wrote {path} ({os.path.getsize(path)} bytes)")


if __name__ == "__main__":
    main()
