"""Our PD on MuJoCo's humanoid, shared by the scripts of this folder: one position actuator per
hinge with the joint's MJCF stiffness as kp and damping as kd (the joint's own stiffness and
damping zeroed so that they are not counted twice)."""

import os

import mujoco
import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
HUMANOID = os.path.join(ROOT, "trainer", "assets", "humanoid.xml")


def add_pd_actuators(spec, kv_step=0.0, kp_scale=1.0, unlimited=False):
    """Adds a `pd_<joint>` position actuator to every hinge of `spec` and returns the hinges.

    The velocity gain is kd + kp * `kv_step`: 0 gives MuJoCo's plain PD, the physics step h gives
    the trainer's implicit PD law (tau = kp (q* - q - h w') - kd w') under MuJoCo's implicit
    integrator. `unlimited` drops the hinges' ranges, as the trainer's spherical joints have none.
    """
    hinges = [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]
    for j in hinges:
        # Recent MuJoCo stores stiffness / damping as arrays (polynomial coefficients); [0] is kp / kd.
        kp = float(np.atleast_1d(j.stiffness)[0]) * kp_scale
        kd = float(np.atleast_1d(j.damping)[0])
        j.stiffness = np.zeros_like(np.atleast_1d(j.stiffness))
        j.damping = np.zeros_like(np.atleast_1d(j.damping))
        if unlimited:
            j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        a = spec.add_actuator()
        a.name = "pd_" + j.name
        a.target = j.name
        a.trntype = mujoco.mjtTrn.mjTRN_JOINT
        a.gaintype = mujoco.mjtGain.mjGAIN_FIXED
        a.biastype = mujoco.mjtBias.mjBIAS_AFFINE
        a.gainprm[0] = kp
        a.biasprm[0] = 0.0
        a.biasprm[1] = -kp
        a.biasprm[2] = -(kd + kp * kv_step)
    return hinges
