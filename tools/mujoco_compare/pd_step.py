#!/usr/bin/env python3
"""The PD's step response in MuJoCo, as `cargo run --release -p tasktokens-trainer --example
pd_step_response` prints it for our simulator: trainer/assets/humanoid.xml hanging with its root
fixed 0.5 m up, the targets jumping from the rest pose to the trainer's second test pose
(`bench::second_pose`), and every 30 Hz control step each joint's remaining error angle (the
rotation angle between the body's three-hinge rotation Rx Ry Rz and its target's).

PD as examples/mujoco/humanoid_mujoco.c sets it: a position actuator per hinge, kp = the joint's
stiffness, kv = damping + kp h, implicit integrator, h = 1/120 s, 4 steps per control step.

Contacts are off: the hanging character touches nothing but itself, and with its root welded to
the world MuJoCo would collide the pelvis with its own children (`--contacts` keeps them).

Usage:  python tools/mujoco_compare/pd_step.py [--steps 30] [--kp-scale 1.0] > mujoco_step.csv
"""

import argparse
import math
import sys

import numpy as np

try:
    import mujoco
except ImportError:  # pragma: no cover
    sys.exit("pip install mujoco")

from humanoid_pd import HUMANOID, add_pd_actuators

H = 1.0 / 120.0

# bench::second_pose (trainer/src/sim/bench.rs): per body, the x, y, z hinge targets (rad).
SECOND_POSE = {
    "L_Hip": [0.1, -0.6, 0.0], "R_Hip": [-0.1, -0.3, 0.1], "L_Knee": [0.0, 0.9, 0.0],
    "R_Knee": [0.0, 0.5, 0.0], "L_Ankle": [0.0, -0.3, 0.0], "Spine": [0.0, 0.2, 0.3],
    "Chest": [0.1, 0.1, 0.0], "Neck": [0.0, 0.3, 0.0], "L_Shoulder": [-1.2, 0.0, -0.3],
    "R_Shoulder": [1.0, 0.0, 0.5], "L_Elbow": [0.0, 0.0, -1.2], "R_Elbow": [0.0, 0.0, 1.0],
    "R_Wrist": [0.3, 0.0, 0.0],
}


def axis_quat(axis, angle):
    q = np.zeros(4)
    q[0] = math.cos(angle / 2)
    q[1 + axis] = math.sin(angle / 2)
    return q


def mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def rot(angles):
    return mul(mul(axis_quat(0, angles[0]), axis_quat(1, angles[1])), axis_quat(2, angles[2]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--kp-scale", type=float, default=1.0)
    ap.add_argument("--contacts", action="store_true",
                    help="keep contacts: with the root welded to the world, MuJoCo no longer "
                         "filters the pelvis's contacts with its children (its parent filter "
                         "skips the world's bodies), so the hips and torso collide with it")
    args = ap.parse_args()
    spec = mujoco.MjSpec.from_file(HUMANOID)
    pelvis = spec.body("Pelvis")
    for j in list(spec.joints):
        if j.type == mujoco.mjtJoint.mjJNT_FREE:
            spec.delete(j)
    pelvis.pos = [pelvis.pos[0], pelvis.pos[1], pelvis.pos[2] + 0.5]
    add_pd_actuators(spec, kv_step=H, kp_scale=args.kp_scale, unlimited=True)
    if not args.contacts:
        for g in spec.geoms:
            g.contype = 0
            g.conaffinity = 0
    spec.option.timestep = H
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
    m = spec.compile()
    d = mujoco.MjData(m)
    bodies = [m.body(i).name for i in range(2, m.nbody)]  # world, Pelvis, then the jointed bodies
    hinge = {}
    for b in bodies:
        hinge[b] = [m.joint(f"{b}_{a}") for a in "xyz"]
        for k, a in enumerate("xyz"):
            d.ctrl[m.actuator(f"pd_{b}_{a}").id] = SECOND_POSE.get(b, [0, 0, 0])[k]
    mujoco.mj_forward(m, d)
    print("step," + ",".join(bodies))
    for s in range(args.steps + 1):
        errs = []
        for b in bodies:
            cur = rot([d.qpos[j.qposadr[0]] for j in hinge[b]])
            tgt = rot(SECOND_POSE.get(b, [0, 0, 0]))
            c = min(1.0, abs(float(np.dot(cur, tgt))))
            errs.append(2 * math.acos(c))
        print(f"{s}," + ",".join(f"{e:.4f}" for e in errs))
        for _ in range(4):
            mujoco.mj_step(m, d)


if __name__ == "__main__":
    main()
