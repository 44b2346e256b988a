#!/usr/bin/env python3
"""Same-run throughput comparison: MuJoCo vs our rapier3d simulator on trainer/assets/humanoid.xml.

MuJoCo side: the file loaded as is, then per hinge joint a position actuator (PD) whose kp / kv are
the joint's stiffness / damping from the file (the joint's own stiffness and damping are zeroed so
they are not counted twice; armature kept), the implicit integrator, timestep 1/120 s, 4 physics
steps per control step, PD targets pi * clamp(action, -1, 1) clamped to the joint range. "Random"
draws actions uniformly in +-0.5 every control step (as `tasktokens bench-sim`); the world is reset
when the pelvis drops below 0.5 m (bench-sim resets on its fall detection). One environment, one
thread, stepped from Python (mj_step per physics step; the Python overhead is a few us per call).

rapier side: `tasktokens bench-sim --skip-pd --no-parallel --sizes 1 --steps S`, run in the same
process tree right after, and its 1-thread N = 1 rows parsed.

Usage (from the repository root):
    cargo build --release -p tasktokens-trainer
    python tools/mujoco_compare/compare.py [--binary target/release/tasktokens] [--steps 3000]
"""

import argparse
import math
import os
import re
import subprocess
import sys
import time

import numpy as np

try:
    import mujoco
except ImportError:  # pragma: no cover
    sys.exit("pip install mujoco")

from humanoid_pd import add_pd_actuators

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def build_model(path, integrator):
    try:
        spec = mujoco.MjSpec.from_file(path)
    except Exception as e:  # report exactly why MuJoCo cannot load the file
        sys.exit(f"MuJoCo {mujoco.__version__} cannot load {path}: {e}")
    hinges = add_pd_actuators(spec)
    spec.option.timestep = 1.0 / 120.0
    spec.option.integrator = integrator
    model = spec.compile()
    return model, len(hinges)


def mujoco_throughput(model, random, steps, substeps=4, seed=7):
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(seed)
    lo = model.jnt_range[model.actuator_trnid[:, 0], 0]
    hi = model.jnt_range[model.actuator_trnid[:, 0], 1]
    limited = model.jnt_limited[model.actuator_trnid[:, 0]].astype(bool)
    pelvis_z = model.jnt_qposadr[0] + 2  # free joint of the root
    nu = model.nu
    action = np.zeros(nu)
    resets = 0
    start = time.perf_counter()
    for _ in range(steps):
        if random:
            action = rng.uniform(-0.5, 0.5, nu)
        target = math.pi * np.clip(action, -1.0, 1.0)
        target = np.where(limited, np.clip(target, lo, hi), target)
        data.ctrl[:] = target
        for _ in range(substeps):
            mujoco.mj_step(model, data)
        if data.qpos[pelvis_z] < 0.5:
            mujoco.mj_resetData(model, data)
            resets += 1
    elapsed = time.perf_counter() - start
    return steps / elapsed, resets


def rapier_throughput(binary, steps):
    cmd = [binary, "bench-sim", "--skip-pd", "--no-parallel", "--sizes", "1", "--steps", str(steps)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    rows = {}
    for m in re.finditer(r"^\| 1 \| (idle|random) \| 1 \| (\d+) \|", out, re.M):
        rows[m.group(1)] = float(m.group(2))
    return rows, " ".join(cmd), out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=os.path.join(ROOT, "trainer", "assets", "humanoid.xml"))
    p.add_argument("--binary", default=os.path.join(ROOT, "target", "release", "tasktokens"))
    p.add_argument("--steps", type=int, default=3000, help="control steps per measurement")
    p.add_argument("--integrator", choices=["implicit", "implicitfast"], default="implicit")
    p.add_argument("--repeats", type=int, default=1, help="alternate MuJoCo / rapier this many times")
    args = p.parse_args()

    integ = {
        "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
        "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    }[args.integrator]
    model, nact = build_model(args.model, integ)
    print(
        f"MuJoCo {mujoco.__version__}: {model.nbody - 1} bodies, nq {model.nq}, nv {model.nv}, "
        f"{nact} PD actuators, integrator {args.integrator}, dt {model.opt.timestep:.6f} s x 4, "
        f"solver {mujoco.mjtSolver(model.opt.solver).name} iterations {model.opt.iterations}, "
        f"cone {mujoco.mjtCone(model.opt.cone).name}"
    )
    try:
        load = os.getloadavg()
        print(f"load average at start: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    except OSError:
        pass
    print("| actions | MuJoCo control steps/s | rapier (ours) control steps/s | ours / MuJoCo |")
    print("|---|---|---|---|")
    for _ in range(args.repeats):
        mj = {}
        for random in (False, True):
            mj["random" if random else "idle"] = mujoco_throughput(model, random, args.steps)
        ours, cmd, _ = rapier_throughput(args.binary, args.steps)
        for k in ("idle", "random"):
            sps, resets = mj[k]
            r = ours.get(k, float("nan"))
            print(f"| {k} | {sps:.0f} (resets {resets}) | {r:.0f} | {r / sps:.2f} |")
    print(f"rapier command: {cmd}")


if __name__ == "__main__":
    main()
