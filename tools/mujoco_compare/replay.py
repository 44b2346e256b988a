#!/usr/bin/env python3
"""Open-loop replay in MuJoCo of actions recorded in our simulator
(`cargo run --release -p tasktokens-trainer --example bfm_open_loop > walk.csv`): the same
humanoid (trainer/assets/humanoid.xml) from the same rest pose at the origin, the recorded action
means turned into PD targets as the runtime does (pi * clamp(a, -1, 1)), the PD of
examples/mujoco/humanoid_mujoco.c (position actuators, kp = stiffness, kv = damping + kp h,
implicit, 1/120 s, 4 steps per control step). Prints, every 10 control steps, the pelvis in both
simulators.

Usage:  python tools/mujoco_compare/replay.py walk.csv [--kp-scale 1.0] [--friction F]
"""

import argparse
import csv
import math
import sys


try:
    import mujoco
except ImportError:  # pragma: no cover
    sys.exit("pip install mujoco")

from humanoid_pd import HUMANOID, add_pd_actuators

H = 1.0 / 120.0


def build(kp_scale, friction):
    spec = mujoco.MjSpec.from_file(HUMANOID)
    add_pd_actuators(spec, kv_step=H, kp_scale=kp_scale, unlimited=True)
    if friction is not None:
        for g in spec.geoms:
            g.friction = [friction, g.friction[1], g.friction[2]]
    spec.option.timestep = H
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICIT
    return spec.compile()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("recording")
    ap.add_argument("--kp-scale", type=float, default=1.0)
    ap.add_argument("--friction", type=float, default=None)
    args = ap.parse_args()
    rows = list(csv.DictReader(open(args.recording)))
    m = build(args.kp_scale, args.friction)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    # BFM dof k drives hinge "xyz"[k % 3] of body k // 3 + 1 in the BFM's (the file's) order.
    bodies = [m.body(i).name for i in range(2, m.nbody)]
    acts = [m.actuator(f"pd_{b}_{a}").id for b in bodies for a in "xyz"]
    pelvis = m.body("Pelvis").id
    print("step  rapier x y z            mujoco x y z")
    for s, r in enumerate(rows):
        if s % 10 == 0:
            p = d.xpos[pelvis]
            print(f"{s:4d}  {float(r['pelvis_x']):6.3f} {float(r['pelvis_y']):6.3f} "
                  f"{float(r['pelvis_z']):6.3f}    {p[0]:6.3f} {p[1]:6.3f} {p[2]:6.3f}")
        for k, act in enumerate(acts):
            d.ctrl[act] = math.pi * max(-1.0, min(1.0, float(r[f"a{k}"])))
        for _ in range(4):
            mujoco.mj_step(m, d)


if __name__ == "__main__":
    main()
