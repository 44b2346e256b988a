#!/usr/bin/env python3
"""MuJoCo's side of `tasktokens bench-sim`'s random-target stress figure, on any MJCF humanoid.

The character is free on a ground plane, its pelvis at the given height; every hinge gets our PD
as a position actuator (`humanoid_pd.add_pd_actuators`, the file's own actuators removed); every
control step (4 physics steps of 1/120 s) draws each hinge's target uniformly in +-1.5 rad, for
10 s. Printed per seed: the largest body centre-of-mass speed (finite difference per physics
step) and the body that reached it. bench-sim's bound on that speed
(`trainer::sim::bench::STRESS_SPEED_LIMIT`) was chosen from these figures: what MuJoCo's stable
integrator reaches is physics, what a diverging one reaches is not.

Usage (from the repository root):
    python tools/mujoco_compare/stress.py trainer/assets/humanoid.xml --pelvis-z 0.89
    python tools/mujoco_compare/stress.py smpl_humanoid.xml --pelvis-z 0.937 --integrator implicitfast
"""

import argparse

import mujoco
import numpy as np

from humanoid_pd import add_pd_actuators

INTEGRATORS = {
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mjcf")
    ap.add_argument("--pelvis-z", type=float, required=True, help="spawn height of the root (m)")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--integrator", choices=sorted(INTEGRATORS), default="implicit")
    ap.add_argument("--amplitude", type=float, default=1.5)
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()

    spec = mujoco.MjSpec.from_file(args.mjcf)
    for a in list(spec.actuators):
        spec.delete(a)
    dt = 1.0 / 120.0
    add_pd_actuators(spec, kv_step=dt)
    ground = spec.worldbody.add_geom()
    ground.type = mujoco.mjtGeom.mjGEOM_PLANE
    ground.size = [0, 0, 1]
    spec.option.timestep = dt
    spec.option.integrator = INTEGRATORS[args.integrator]
    model = spec.compile()
    data = mujoco.MjData(model)
    control_steps = round(args.seconds / (4 * dt))
    for seed in range(args.seeds):
        mujoco.mj_resetData(model, data)
        data.qpos[2] = args.pelvis_z
        mujoco.mj_forward(model, data)
        rng = np.random.default_rng(seed)
        best, fastest = 0.0, ""
        previous = data.xipos.copy()
        for _ in range(control_steps):
            data.ctrl[:] = rng.uniform(-args.amplitude, args.amplitude, model.nu)
            for _ in range(4):
                mujoco.mj_step(model, data)
                speed = np.linalg.norm(data.xipos - previous, axis=1) / dt
                previous = data.xipos.copy()
                i = int(np.argmax(speed[1:])) + 1  # body 0 is the world
                if speed[i] > best:
                    best, fastest = float(speed[i]), model.body(i).name
        print(f"seed {seed}: max body speed {best:.2f} m/s ({fastest})")


if __name__ == "__main__":
    main()
