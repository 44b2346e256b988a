/*
 * The bundled models driving the humanoid in MuJoCo, through tasktokens.h: the 30 Hz loop a
 * game engine runs. N characters, each in its own MuJoCo world (one mjModel, N mjData), one
 * tasktokens session stepping all of them in one batch per frame, PD targets into MuJoCo
 * position actuators, 4 physics steps of 1/120 s per frame, tasks switched on a schedule
 * (Direction -> Steering -> Reach).
 *
 * The PD law. Our trainer's simulator drives each joint with an implicit PD,
 * tau = kp (q_target - q - h w') - kd w' (w' the end-of-step velocity, h = 1/120 s), kp and kd
 * the joint's `stiffness` and `damping` in the MJCF. Here every hinge gets a position actuator
 * with gain kp and velocity gain kv = kd + kp h under MuJoCo's implicit integrator, which treats
 * the velocity term implicitly: the same law per hinge. The joint's own stiffness and damping
 * are zeroed (else they would count twice) and hinges are unlimited, as in the trainer. The
 * trainer composes a body's three targets into one rotation for a spherical joint; `--joints
 * ball` does the same here: each body's three hinges become one ball joint, driven by
 * kp times the rotation vector of target * current^-1 (applied force) and the damping kd + kp h
 * (the joint's, implicit).
 *
 * The start pose. Characters start, and restart after a fall, in the pose the BFM file names
 * (`tt_bfm_standing_pose`: joint angles, pelvis height), at rest; a BFM distilled from motion
 * capture has seen people stand, never the MJCF's T-pose. A file without one starts from the
 * MJCF's rest pose.
 *
 * Tasks, targets and success follow the trainer's rules (docs/TASKS.md): Direction (a target
 * direction and speed, new every 199 steps, passing steps within 20% of the speed along it),
 * Steering (Direction's rule plus facing within 45 degrees, grace 79), Reach (a point near the
 * pelvis for 90-119 steps, the right hand within 0.2 m, grace 60). A segment passes when every
 * step after its grace passes; a fall (a non-foot body on the ground and a body too low) resets
 * the character where it stands and starts a new segment.
 *
 * Build (from the repository root; MJ = the mujoco wheel's folder, e.g. from `pip install
 * mujoco`, `python -c "import mujoco, os; print(os.path.dirname(mujoco.__file__))"`):
 *   cargo build --release -p tasktokens-ffi
 *   make -C examples/mujoco MUJOCO=$MJ
 * Run:
 *   examples/mujoco/humanoid_mujoco --characters 8 --seconds 20
 * Options: --models DIR (bfm, direction, steering, reach .safetensors; default models),
 *   --mjcf FILE (default trainer/assets/humanoid.xml), --characters N, --seconds S per task,
 *   --seed N, --record FILE (character 0 as a tasktokens recording, the safetensors file the
 *   trainer's demo writes: every body's state per frame, the task as the frame's label, Reach
 *   targets as markers; `tasktokens export` turns it into BVH, tools/render/render.py into a
 *   video),
 *   --idle (PD targets of the start pose instead of the model's: does the PD alone hold it?),
 *   --joints hinges|ball (default hinges; see the PD law above).
 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c99 */
#endif
#include "tasktokens.h"

#include <mujoco/mujoco.h>

#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define MAX_CHARACTERS 256
#define MAX_BODIES 64
#define MAX_DOFS 192
#define MAX_FRAMES 100000
#define PHYSICS_STEPS 4
#define CONTROL_DT (1.0 / 30.0)
#define PI 3.14159265358979323846

enum task { DIRECTION, STEERING, REACH, TASKS };
static const char *TASK_NAMES[TASKS] = {"direction", "steering", "reach"};

/* ---- errors, time, random numbers --------------------------------------------------------- */

static void check(tt_status s, const char *what) {
    if (s != TT_OK) {
        char msg[1024];
        tt_last_error_message(msg, sizeof msg);
        fprintf(stderr, "%s failed: %s (%s)\n", what, tt_status_name(s), msg);
        exit(1);
    }
}

static void die(const char *what, const char *detail) {
    fprintf(stderr, "%s: %s\n", what, detail);
    exit(1);
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e3 + (double)t.tv_nsec * 1e-6;
}

/* splitmix64: one stream per character. */
static uint64_t next_u64(uint64_t *s) {
    uint64_t z = (*s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static double uniform(uint64_t *s, double lo, double hi) {
    return lo + (hi - lo) * ((double)(next_u64(s) >> 11) * (1.0 / 9007199254740992.0));
}

static double wrap_angle(double a) {
    while (a >= PI) a -= 2.0 * PI;
    while (a < -PI) a += 2.0 * PI;
    return a;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double median(double *v, int n) {
    if (n == 0) return 0.0;
    qsort(v, (size_t)n, sizeof *v, cmp_double);
    return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

/* ---- the MuJoCo model ---------------------------------------------------------------------- */

/* Loads the MJCF and sets up the trainer's PD law: with `ball` 0, a position actuator per hinge;
 * with `ball` 1, each body's three hinges replaced by one ball joint (named as the body) whose
 * damping is kd + kp h, the stiffness term applied as a torque by `ball_pd` every physics step. */
/* The stiffness of each ball joint (by body name), for `ball_pd`. */
typedef struct {
    int count;
    char body[MAX_BODIES][64];
    double kp[MAX_BODIES];
} ball_gains;

static mjModel *load_model(const char *path, double dt, int ball, ball_gains *gains) {
    char err[1024] = "";
    mjSpec *spec = mj_parseXML(path, NULL, err, sizeof err);
    mjsElement *el, *hinges[MAX_DOFS];
    double hinge_kp[MAX_DOFS], hinge_kd[MAX_DOFS];
    int n = 0, i;
    mjModel *m;
    if (!spec) die(path, err);
    for (el = mjs_firstElement(spec, mjOBJ_JOINT); el; el = mjs_nextElement(spec, el)) {
        mjsJoint *j = mjs_asJoint(el);
        double kp = j->stiffness[0], kd = j->damping[0];
        char name[256];
        if (j->type != mjJNT_HINGE) continue;
        if (n == MAX_DOFS) die(path, "too many hinges");
        hinge_kp[n] = kp;
        hinge_kd[n] = kd;
        hinges[n++] = el;
        j->stiffness[0] = 0.0;
        j->damping[0] = 0.0;
        j->limited = mjLIMITED_FALSE;
        if (ball) continue;
        {
            mjsActuator *a = mjs_addActuator(spec, NULL);
            snprintf(name, sizeof name, "pd_%s", mjs_getString(mjs_getName(el)));
            mjs_setName(a->element, name);
            mjs_setString(a->target, mjs_getString(mjs_getName(el)));
            a->trntype = mjTRN_JOINT;
            a->gaintype = mjGAIN_FIXED;
            a->gainprm[0] = kp;
            a->biastype = mjBIAS_AFFINE;
            a->biasprm[0] = 0.0;
            a->biasprm[1] = -kp;
            a->biasprm[2] = -(kd + kp * dt);
        }
    }
    if (ball) {
        /* Every body's hinges are `{Body}_x`, `_y`, `_z` in a row: one ball joint per three. */
        for (i = 0; i + 2 < n; i += 3) {
            mjsJoint *hx = mjs_asJoint(hinges[i]);
            mjsBody *body = mjs_getParent(hinges[i]);
            mjsJoint *b = mjs_addJoint(body, NULL);
            const char *name = mjs_getString(mjs_getName(body->element));
            if (gains->count == MAX_BODIES) die(path, "too many bodies");
            snprintf(gains->body[gains->count], sizeof gains->body[0], "%s", name);
            gains->kp[gains->count++] = hinge_kp[i];
            b->type = mjJNT_BALL;
            mjs_setName(b->element, name);
            b->armature = hx->armature;
            b->damping[0] = hinge_kd[i] + hinge_kp[i] * dt;
            b->limited = mjLIMITED_FALSE;
        }
        for (i = 0; i < n; i++) mjs_delete(spec, hinges[i]);
    }
    spec->option.timestep = dt;
    spec->option.integrator = mjINT_IMPLICIT;
    m = mj_compile(spec, NULL);
    if (!m) die(path, mjs_getError(spec));
    mj_deleteSpec(spec);
    return m;
}

/* Where each of the BFM's bodies and degrees of freedom is in the MuJoCo model. */
typedef struct {
    uint32_t bodies, dofs;
    int body[MAX_BODIES];     /* MuJoCo body id of BFM body i */
    int actuator[MAX_DOFS];   /* actuator of BFM dof k: body k/3 + 1, hinge "xyz"[k % 3] */
    int ball;                 /* ball joints instead of hinges (see load_model) */
    int qpos[MAX_BODIES], qvel[MAX_BODIES]; /* ball joint of BFM body i: qpos and dof address */
    int hinge_qpos[MAX_DOFS]; /* hinge of BFM dof k: qpos address */
    double kp[MAX_BODIES];
    int pelvis, head, right_hand;
    int is_foot[MAX_BODIES];  /* by MuJoCo body id: ankles and toes may touch the ground */
} mapping;

static int body_id(const mjModel *m, const char *name) {
    int id = mj_name2id(m, mjOBJ_BODY, name);
    if (id < 0) die("the MJCF has no body", name);
    return id;
}

static void map_model(const mjModel *m, const tt_bfm *bfm, const tt_bfm_info *info,
                      const ball_gains *gains, int ball, mapping *map) {
    uint32_t i, k;
    memset(map, 0, sizeof *map);
    map->ball = ball;
    map->bodies = info->body_count;
    map->dofs = info->action_size;
    if (map->bodies > MAX_BODIES || map->dofs > MAX_DOFS || map->dofs != 3 * (map->bodies - 1))
        die("the BFM", "expects a skeleton of 3-dof joints this example does not handle");
    for (i = 0; i < map->bodies; i++) {
        char name[128];
        check(tt_bfm_body_name(bfm, i, name, sizeof name, NULL), "tt_bfm_body_name");
        map->body[i] = body_id(m, name);
        if (strstr(name, "Ankle") || strstr(name, "Toe")) map->is_foot[map->body[i]] = 1;
        if (i == 0) continue;
        if (ball) {
            int j = mj_name2id(m, mjOBJ_JOINT, name), g;
            if (j < 0 || m->jnt_type[j] != mjJNT_BALL) die("no ball joint for", name);
            map->qpos[i] = m->jnt_qposadr[j];
            map->qvel[i] = m->jnt_dofadr[j];
            for (g = 0; g < gains->count; g++)
                if (!strcmp(gains->body[g], name)) map->kp[i] = gains->kp[g];
            continue;
        }
        for (k = 0; k < 3; k++) {
            char act[160];
            snprintf(act, sizeof act, "pd_%s_%c", name, "xyz"[k]);
            map->actuator[3 * (i - 1) + k] = mj_name2id(m, mjOBJ_ACTUATOR, act);
            if (map->actuator[3 * (i - 1) + k] < 0) die("the MJCF has no hinge for", act);
            map->hinge_qpos[3 * (i - 1) + k] =
                m->jnt_qposadr[m->actuator_trnid[2 * map->actuator[3 * (i - 1) + k]]];
        }
    }
    map->pelvis = map->body[0];
    map->head = body_id(m, "Head");
    map->right_hand = body_id(m, "R_Hand");
}

static void quat_mul(const double *a, const double *b, double *out) { /* w x y z */
    double r[4];
    r[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
    r[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
    r[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
    r[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
    memcpy(out, r, sizeof r);
}

/* The rotation Rx(t0) Ry(t1) Rz(t2) of a body's three hinge angles (w x y z). */
static void hinge_rotation(const float *t, double *out) {
    double qx[4] = {cos(t[0] / 2.0), sin(t[0] / 2.0), 0, 0};
    double qy[4] = {cos(t[1] / 2.0), 0, sin(t[1] / 2.0), 0};
    double qz[4] = {cos(t[2] / 2.0), 0, 0, sin(t[2] / 2.0)};
    quat_mul(qx, qy, out);
    quat_mul(out, qz, out);
}

/* The trainer's PD on a ball joint: the three targets of body i make the rotation
 * Rx(t0) Ry(t1) Rz(t2); the torque is kp times the rotation vector of target * current^-1 (in the
 * child's axes, as MuJoCo's ball dofs are); the joint's damping (kd + kp h) is implicit. */
static void ball_pd(const mapping *map, mjData *d, const float *targets) {
    uint32_t i;
    for (i = 1; i < map->bodies; i++) {
        double target[4], inv[4], e[4], local[4], tmp[4], v, angle, scale;
        const mjtNum *q = d->qpos + map->qpos[i];
        int k;
        hinge_rotation(targets + 3 * (i - 1), target);
        inv[0] = q[0];
        inv[1] = -q[1];
        inv[2] = -q[2];
        inv[3] = -q[3];
        quat_mul(target, inv, e); /* error in the parent's axes */
        if (e[0] < 0) for (k = 0; k < 4; k++) e[k] = -e[k];
        v = sqrt(e[1] * e[1] + e[2] * e[2] + e[3] * e[3]);
        angle = 2.0 * atan2(v, e[0]);
        scale = v > 1e-12 ? angle / v : 2.0;
        /* into the child's axes: current^-1 * e * current */
        e[0] = 0.0;
        for (k = 1; k < 4; k++) e[k] *= scale;
        quat_mul(inv, e, tmp);
        quat_mul(tmp, q, local);
        for (k = 0; k < 3; k++) d->qfrc_applied[map->qvel[i] + k] = map->kp[i] * local[1 + k];
    }
}

/* Body states as the trainer reports them: body origins, rotations x y z w, world velocities of
 * the centres of mass. `mj_step` leaves the positions and velocities of `mjData` at the start of
 * its step (it integrates last), so they are recomputed for the state it ended in. */
static void read_bodies(const mjModel *m, mjData *d, const mapping *map, tt_body_state *out) {
    uint32_t i;
    mj_kinematics(m, d);
    mj_comPos(m, d);
    mj_comVel(m, d);
    for (i = 0; i < map->bodies; i++) {
        int b = map->body[i], k;
        mjtNum v[6];
        mj_objectVelocity(m, d, mjOBJ_BODY, b, v, 0);
        for (k = 0; k < 3; k++) {
            out[i].position[k] = (float)d->xpos[3 * b + k];
            out[i].angular_velocity[k] = (float)v[k];
            out[i].linear_velocity[k] = (float)v[3 + k];
        }
        out[i].rotation[0] = (float)d->xquat[4 * b + 1];
        out[i].rotation[1] = (float)d->xquat[4 * b + 2];
        out[i].rotation[2] = (float)d->xquat[4 * b + 3];
        out[i].rotation[3] = (float)d->xquat[4 * b + 0];
    }
}

/* The pose a character starts from and is reset to: the BFM's standing pose
 * (`tt_bfm_standing_pose`), or the MJCF's rest pose for a BFM file without one. */
typedef struct {
    int standing;
    float angles[MAX_DOFS]; /* joint angles in action order */
    float pelvis_height;
} start_pose;

static void read_start_pose(const tt_bfm *bfm, start_pose *pose) {
    tt_status s;
    memset(pose, 0, sizeof *pose); /* the rest pose; a failed call writes nothing */
    s = tt_bfm_standing_pose(bfm, pose->angles, MAX_DOFS, &pose->pelvis_height);
    if (s == TT_OK) pose->standing = 1;
    else if (s != TT_ERROR_NOT_PRESENT) check(s, "tt_bfm_standing_pose");
}

/* The start pose at (x, y) facing yaw, at rest: the standing pose's joint angles and pelvis
 * height, or the rest pose standing on the ground as the MJCF places it. */
static void place(const mjModel *m, mjData *d, const mapping *map, const start_pose *pose,
                  double x, double y, double yaw) {
    uint32_t i, k;
    mj_resetData(m, d);
    d->qpos[0] = x;
    d->qpos[1] = y;
    if (pose->standing) d->qpos[2] = pose->pelvis_height;
    d->qpos[3] = cos(yaw / 2.0);
    d->qpos[4] = 0.0;
    d->qpos[5] = 0.0;
    d->qpos[6] = sin(yaw / 2.0);
    if (pose->standing) {
        for (i = 1; i < map->bodies; i++) {
            if (map->ball) {
                double q[4];
                hinge_rotation(pose->angles + 3 * (i - 1), q);
                for (k = 0; k < 4; k++) d->qpos[map->qpos[i] + k] = q[k];
            } else {
                for (k = 0; k < 3; k++)
                    d->qpos[map->hinge_qpos[3 * (i - 1) + k]] = pose->angles[3 * (i - 1) + k];
            }
        }
    }
    mj_forward(m, d);
}

/* The trainer's fall test: a body other than the feet touches the ground while some body is
 * below 0.15 m or the head below 0.3 m. */
static int fallen(const mjModel *m, const mjData *d, const mapping *map) {
    int c, touching = 0;
    uint32_t i;
    for (c = 0; c < d->ncon && !touching; c++) {
        int b1 = m->geom_bodyid[d->contact[c].geom[0]];
        int b2 = m->geom_bodyid[d->contact[c].geom[1]];
        int other = b1 == 0 ? b2 : (b2 == 0 ? b1 : -1);
        if (other > 0 && !map->is_foot[other]) touching = 1;
    }
    if (!touching) return 0;
    if (d->xpos[3 * map->head + 2] < 0.3) return 1;
    for (i = 0; i < map->bodies; i++) {
        int b = map->body[i];
        if (!map->is_foot[b] && d->xpos[3 * b + 2] < 0.15) return 1;
    }
    return 0;
}

static double heading(const mjData *d, int pelvis) {
    const mjtNum *q = d->xquat + 4 * pelvis; /* w x y z: the body's x axis in the world */
    double xx = 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]);
    double xy = 2.0 * (q[1] * q[2] + q[0] * q[3]);
    return atan2(xy, xx);
}

/* ---- tasks ------------------------------------------------------------------------------- */

typedef struct {
    enum task task;
    double angle, speed, facing; /* Direction and Steering */
    double target[3];            /* Reach */
    int steps_in_segment, segment_length, grace, failed, measured;
    double last_xy[2];
    uint64_t rng;
} task_state;

typedef struct {
    int segments, passed, falls, frames, standing_frames;
    double speed_sum, speed_along_sum, height_sum;
} outcome;

static void new_target(task_state *t, const mjData *d, const mapping *map, int fresh) {
    t->steps_in_segment = 0;
    t->failed = 0;
    t->measured = 0;
    if (t->task == REACH) {
        const mjtNum *p = d->xpos + 3 * map->pelvis;
        t->target[0] = p[0] + uniform(&t->rng, -0.75, 0.75);
        t->target[1] = p[1] + uniform(&t->rng, -0.75, 0.75);
        t->target[2] = uniform(&t->rng, 0.05, 1.6);
        t->segment_length = 90 + (int)(next_u64(&t->rng) % 30);
        t->grace = 60;
        return;
    }
    if (fresh || uniform(&t->rng, 0.0, 1.0) < 0.2) {
        t->angle = uniform(&t->rng, -PI, PI);
        t->speed = uniform(&t->rng, 1.2, 6.0);
    } else {
        t->angle = wrap_angle(t->angle + uniform(&t->rng, -1.57, 1.57));
        t->speed = fmin(6.0, fmax(1.2, t->speed + uniform(&t->rng, -0.3, 0.3)));
    }
    if (uniform(&t->rng, 0.0, 1.0) < 0.05) t->speed = 0.0;
    if (fresh || uniform(&t->rng, 0.0, 1.0) < 0.2)
        t->facing = uniform(&t->rng, -PI, PI);
    else
        t->facing = wrap_angle(t->facing + uniform(&t->rng, -1.57, 1.57));
    t->segment_length = 199;
    t->grace = t->task == STEERING ? 79 : 59;
}

/* The task observation, in the pelvis's heading frame (the runtime appends the pose part). */
static uint32_t task_obs(const task_state *t, const mjData *d, const mapping *map, float *obs) {
    double h = heading(d, map->pelvis);
    if (t->task == REACH) {
        const mjtNum *p = d->xpos + 3 * map->pelvis;
        double dx = t->target[0] - p[0], dy = t->target[1] - p[1];
        obs[0] = (float)(cos(h) * dx + sin(h) * dy);
        obs[1] = (float)(-sin(h) * dx + cos(h) * dy);
        obs[2] = (float)(t->target[2] - p[2]);
        return 3;
    }
    obs[0] = (float)cos(t->angle - h);
    obs[1] = (float)sin(t->angle - h);
    obs[2] = (float)t->speed;
    if (t->task == DIRECTION) return 3;
    obs[3] = (float)cos(t->facing - h);
    obs[4] = (float)sin(t->facing - h);
    return 5;
}

/* Scores the step just taken; closes the segment at its end. */
static void score_step(task_state *t, const mjData *d, const mapping *map, outcome *o) {
    const mjtNum *p = d->xpos + 3 * map->pelvis;
    double vx = (p[0] - t->last_xy[0]) / CONTROL_DT, vy = (p[1] - t->last_xy[1]) / CONTROL_DT;
    int pass;
    o->frames++;
    o->speed_sum += sqrt(vx * vx + vy * vy);
    o->height_sum += p[2];
    if (p[2] > 0.7) o->standing_frames++;
    if (t->task == REACH) {
        const mjtNum *r = d->xpos + 3 * map->right_hand;
        double dx = r[0] - t->target[0], dy = r[1] - t->target[1], dz = r[2] - t->target[2];
        pass = sqrt(dx * dx + dy * dy + dz * dz) <= 0.2;
    } else {
        double along = vx * cos(t->angle) + vy * sin(t->angle);
        double e = t->speed > 1e-4 ? (t->speed - along) / t->speed : sqrt(vx * vx + vy * vy);
        o->speed_along_sum += along;
        pass = fabs(e) <= 0.2;
        if (t->task == STEERING) {
            double h = heading(d, map->pelvis);
            pass = pass && cos(t->facing - h) >= cos(PI / 4.0);
        }
    }
    t->last_xy[0] = p[0];
    t->last_xy[1] = p[1];
    t->steps_in_segment++;
    if (t->steps_in_segment > t->grace) {
        t->measured++;
        if (!pass) t->failed = 1;
    }
}

static void close_segment(task_state *t, outcome *o) {
    if (t->measured >= (t->task == REACH ? 1 : 2)) {
        o->segments++;
        if (!t->failed) o->passed++;
    }
}

/* ---- the recording ---------------------------------------------------------------------- */

/* One character's frames in the trainer's recording layout (trainer/src/export/recording.rs,
 * format "tasktokens-recording" version 1): a safetensors file, that is an 8-byte little-endian
 * header length, a JSON header naming each tensor's dtype, shape and byte range, and the raw
 * little-endian data (this program assumes a little-endian host, as x86-64 and AArch64 are). */
typedef struct {
    uint32_t bodies;
    int frames, markers;
    tt_body_state *states; /* frames x bodies */
    int32_t *label;        /* per frame: the task */
    float *marker;         /* markers x 3: Reach targets */
    int32_t *marker_frame;
} recording;

static void recording_init(recording *r, uint32_t bodies, int max_frames) {
    memset(r, 0, sizeof *r);
    r->bodies = bodies;
    r->states = calloc((size_t)max_frames * bodies, sizeof *r->states);
    r->label = calloc((size_t)max_frames, sizeof *r->label);
    r->marker = calloc((size_t)max_frames * 3, sizeof *r->marker);
    r->marker_frame = calloc((size_t)max_frames, sizeof *r->marker_frame);
    if (!r->states || !r->label || !r->marker || !r->marker_frame) die("calloc", "out of memory");
}

static void recording_push(recording *r, const tt_body_state *states, enum task task,
                           const double *target) {
    memcpy(r->states + (size_t)r->frames * r->bodies, states, r->bodies * sizeof *states);
    r->label[r->frames] = (int32_t)task;
    if (target) {
        int k;
        for (k = 0; k < 3; k++) r->marker[3 * r->markers + k] = (float)target[k];
        r->marker_frame[r->markers++] = r->frames;
    }
    r->frames++;
}

static void recording_free(recording *r) {
    free(r->states);
    free(r->label);
    free(r->marker);
    free(r->marker_frame);
}

/* Appends `fmt` to the header buffer; dies when it would not fit. */
static void append(char *buf, size_t cap, size_t *len, const char *fmt, ...) {
    va_list ap;
    int n;
    va_start(ap, fmt);
    n = vsnprintf(buf + *len, cap - *len, fmt, ap);
    va_end(ap);
    if (n < 0 || (size_t)n >= cap - *len) die("the recording", "header too long");
    *len += (size_t)n;
}

/* The skeleton the recording needs, from the MuJoCo model: each BFM body's parent (as a BFM
 * index), its offset in the parent, and for a leaf the end point the trainer's Skeleton uses
 * (twice its first geom's centre, or 5 cm along its offset). */
static void skeleton(const mjModel *m, const mapping *map, int32_t *parent, float *offset,
                     float *end_site) {
    uint32_t i, j;
    for (i = 0; i < map->bodies; i++) {
        int b = map->body[i], k, leaf = 1;
        parent[i] = -1;
        for (j = 0; j < map->bodies; j++) {
            if (i > 0 && map->body[j] == m->body_parentid[b]) parent[i] = (int32_t)j;
            if (m->body_parentid[map->body[j]] == b && j != i) leaf = 0;
        }
        for (k = 0; k < 3; k++) offset[3 * i + k] = (float)m->body_pos[3 * b + k];
        memset(end_site + 3 * i, 0, 3 * sizeof *end_site);
        if (!leaf) continue;
        {
            const mjtNum *c = m->body_geomnum[b] ? m->geom_pos + 3 * m->body_geomadr[b] : NULL;
            const mjtNum *o = m->body_pos + 3 * b;
            double cn = c ? sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2]) : 0.0;
            double on = sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]);
            for (k = 0; k < 3; k++) {
                if (cn > 0.01) end_site[3 * i + k] = (float)(2.0 * c[k]);
                else if (on > 1e-6) end_site[3 * i + k] = (float)(0.05 * o[k] / on);
                else end_site[3 * i + k] = k == 2 ? 0.05f : 0.0f;
            }
        }
    }
}

/* Writes the recording to `path` through a temporary file and a rename, so that a reader never
 * sees half a file. */
static void recording_save(const recording *r, const mjModel *m, const mapping *map,
                           const tt_bfm *bfm, const char *path) {
    enum { POS, ROT, LINVEL, ANGVEL, PARENT, OFFSET, END_SITE, LABEL, MARKER, MARKER_FRAME, N };
    static const char *names[N] = {"position", "rotation", "linear_velocity",
                                   "angular_velocity", "parent", "rest_offset", "end_site",
                                   "label", "marker", "marker_frame"};
    size_t f = (size_t)r->frames, b = r->bodies, mk = (size_t)r->markers;
    size_t counts[N] = {f * b * 3, f * b * 4, f * b * 3, f * b * 3, b, b * 3, b * 3, f, mk * 3, mk};
    char header[16384], tmp[1100], name[128];
    size_t len = 0, offset = 0, i, k;
    uint64_t header_len;
    int32_t parent[MAX_BODIES];
    float rest_offset[3 * MAX_BODIES], end_site[3 * MAX_BODIES];
    FILE *out;
    int t;

    skeleton(m, map, parent, rest_offset, end_site);
    append(header, sizeof header, &len,
           "{\"__metadata__\":{\"format\":\"tasktokens-recording\",\"version\":\"1\","
           "\"frame_time\":\"%.17g\",\"labels\":\"[", CONTROL_DT);
    for (t = 0; t < TASKS; t++) append(header, sizeof header, &len, "%s\\\"%s\\\"", t ? "," : "",
                                       TASK_NAMES[t]);
    append(header, sizeof header, &len, "]\",\"body_names\":\"[");
    for (i = 0; i < b; i++) {
        check(tt_bfm_body_name(bfm, (uint32_t)i, name, sizeof name, NULL), "tt_bfm_body_name");
        append(header, sizeof header, &len, "%s\\\"%s\\\"", i ? "," : "", name);
    }
    append(header, sizeof header, &len, "]\"}");
    for (t = 0; t < N; t++) {
        int is_int = t == PARENT || t == LABEL || t == MARKER_FRAME;
        append(header, sizeof header, &len, ",\"%s\":{\"dtype\":\"%s\",\"shape\":[", names[t],
               is_int ? "I32" : "F32");
        if (t <= ANGVEL) append(header, sizeof header, &len, "%zu,%zu,%d", f, b, t == ROT ? 4 : 3);
        else if (t == PARENT) append(header, sizeof header, &len, "%zu", b);
        else if (t <= END_SITE) append(header, sizeof header, &len, "%zu,3", b);
        else if (t == LABEL) append(header, sizeof header, &len, "%zu", f);
        else if (t == MARKER) append(header, sizeof header, &len, "%zu,3", mk);
        else append(header, sizeof header, &len, "%zu", mk);
        append(header, sizeof header, &len, "],\"data_offsets\":[%zu,%zu]}", offset,
               offset + 4 * counts[t]);
        offset += 4 * counts[t];
    }
    append(header, sizeof header, &len, "}");
    while (len % 8) append(header, sizeof header, &len, " "); /* the data starts 8-aligned */

    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    if (!(out = fopen(tmp, "wb"))) die("cannot write", tmp);
    header_len = len;
    for (k = 0; k < 8; k++) fputc((int)((header_len >> (8 * k)) & 0xff), out);
    fwrite(header, 1, len, out);
    for (i = 0; i < f * b; i++) fwrite(r->states[i].position, sizeof(float), 3, out);
    for (i = 0; i < f * b; i++) fwrite(r->states[i].rotation, sizeof(float), 4, out);
    for (i = 0; i < f * b; i++) fwrite(r->states[i].linear_velocity, sizeof(float), 3, out);
    for (i = 0; i < f * b; i++) fwrite(r->states[i].angular_velocity, sizeof(float), 3, out);
    fwrite(parent, sizeof(int32_t), b, out);
    fwrite(rest_offset, sizeof(float), 3 * b, out);
    fwrite(end_site, sizeof(float), 3 * b, out);
    fwrite(r->label, sizeof(int32_t), f, out);
    fwrite(r->marker, sizeof(float), 3 * mk, out);
    fwrite(r->marker_frame, sizeof(int32_t), mk, out);
    if (ferror(out) | fclose(out)) die("cannot write", tmp);
    if (rename(tmp, path)) die("cannot rename the recording to", path);
}

/* ---- the game loop ----------------------------------------------------------------------- */

static const char *arg_value(int argc, char **argv, int *i) {
    if (*i + 1 >= argc) die(argv[*i], "needs a value");
    return argv[++*i];
}

int main(int argc, char **argv) {
    const char *models = "models", *mjcf = "trainer/assets/humanoid.xml", *record = NULL;
    int characters = 4, i, c, idle = 0, ball = 0;
    ball_gains gains;
    start_pose pose;
    double seconds = 10.0;
    uint64_t seed = 1;
    char path[1024];
    const char *files[TASKS] = {"direction", "steering", "reach"};
    const tt_bfm *bfm = NULL;
    const tt_task_encoder *enc[TASKS];
    tt_bfm_info info;
    tt_session *session = NULL;
    tt_session_options opts;
    uint32_t task_ids[TASKS], slots[MAX_CHARACTERS];
    mjModel *m;
    mjData *data[MAX_CHARACTERS];
    mapping map;
    task_state tasks[MAX_CHARACTERS];
    outcome out[TASKS];
    tt_body_state bodies[MAX_BODIES];
    float *means, *pd, obs[8];
    double *step_ms, *physics_ms;
    int frames_per_task, frame, frames, t;
    recording rec;

    for (i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--models")) models = arg_value(argc, argv, &i);
        else if (!strcmp(argv[i], "--mjcf")) mjcf = arg_value(argc, argv, &i);
        else if (!strcmp(argv[i], "--characters")) characters = atoi(arg_value(argc, argv, &i));
        else if (!strcmp(argv[i], "--seconds")) seconds = atof(arg_value(argc, argv, &i));
        else if (!strcmp(argv[i], "--seed")) seed = strtoull(arg_value(argc, argv, &i), NULL, 10);
        else if (!strcmp(argv[i], "--record")) record = arg_value(argc, argv, &i);
        else if (!strcmp(argv[i], "--idle")) idle = 1;
        else if (!strcmp(argv[i], "--joints")) {
            const char *v = arg_value(argc, argv, &i);
            if (!strcmp(v, "ball")) ball = 1;
            else if (strcmp(v, "hinges")) die("--joints", "is hinges or ball");
        }
        else die("unknown option (see the comment at the top of humanoid_mujoco.c)", argv[i]);
    }
    if (characters < 1 || characters > MAX_CHARACTERS) die("--characters", "must be 1 to 256");
    frames_per_task = (int)(seconds / CONTROL_DT + 0.5);
    frames = TASKS * frames_per_task;
    if (frames < 1 || frames > MAX_FRAMES) die("--seconds", "gives no frames or too many");

    /* The models, one session, one character per MuJoCo world. */
    snprintf(path, sizeof path, "%s/bfm.safetensors", models);
    check(tt_bfm_load_file(path, &bfm), "tt_bfm_load_file");
    info.size = sizeof info;
    check(tt_bfm_get_info(bfm, &info), "tt_bfm_get_info");
    opts = tt_session_default_options();
    opts.max_characters = (uint32_t)characters;
    check(tt_session_create(bfm, &opts, &session), "tt_session_create");
    for (t = 0; t < TASKS; t++) {
        snprintf(path, sizeof path, "%s/%s.safetensors", models, files[t]);
        check(tt_task_encoder_load_file(bfm, path, &enc[t]), "tt_task_encoder_load_file");
        check(tt_session_add_task(session, enc[t], &task_ids[t]), "tt_session_add_task");
    }
    memset(&gains, 0, sizeof gains);
    m = load_model(mjcf, CONTROL_DT / PHYSICS_STEPS, ball, &gains);
    map_model(m, bfm, &info, &gains, ball, &map);
    read_start_pose(bfm, &pose);
    printf("MuJoCo %s, %s: %d bodies, %s; %d characters, %.0f s per task, from %s\n",
           mj_versionString(), mjcf, (int)m->nbody,
           ball ? "ball joints, PD on the rotation" : "hinges, position actuators", characters,
           seconds, pose.standing ? "the BFM's standing pose" : "the MJCF's rest pose");
    for (c = 0; c < characters; c++) {
        uint64_t s = seed * 1000003u + (uint64_t)c;
        data[c] = mj_makeData(m);
        if (!data[c]) die("mj_makeData", "out of memory");
        place(m, data[c], &map, &pose, 0.0, 0.0, uniform(&s, -PI, PI));
        read_bodies(m, data[c], &map, bodies);
        check(tt_session_add_character(session, bodies, map.bodies, seed + (uint64_t)c,
                                       &slots[c]),
              "tt_session_add_character");
        memset(&tasks[c], 0, sizeof tasks[c]);
        tasks[c].rng = s;
    }
    memset(out, 0, sizeof out);
    means = calloc((size_t)characters * info.action_size, sizeof *means);
    pd = calloc((size_t)characters * info.action_size, sizeof *pd);
    step_ms = calloc((size_t)frames, sizeof *step_ms);
    physics_ms = calloc((size_t)frames, sizeof *physics_ms);
    if (!means || !pd || !step_ms || !physics_ms) die("calloc", "out of memory");
    if (record) recording_init(&rec, map.bodies, frames);
    else memset(&rec, 0, sizeof rec);

    for (frame = 0; frame < frames; frame++) {
        enum task task = (enum task)(frame / frames_per_task);
        double t0, t1, t2;
        if (frame % frames_per_task == 0) { /* the schedule: switch every character's task */
            for (c = 0; c < characters; c++) {
                if (frame > 0) close_segment(&tasks[c], &out[tasks[c].task]);
                tasks[c].task = task;
                new_target(&tasks[c], data[c], &map, 1);
                tasks[c].last_xy[0] = data[c]->xpos[3 * map.pelvis];
                tasks[c].last_xy[1] = data[c]->xpos[3 * map.pelvis + 1];
                check(tt_session_set_task(session, slots[c], (int32_t)task_ids[task]),
                      "tt_session_set_task");
            }
        }
        for (c = 0; c < characters; c++) {
            uint32_t n = task_obs(&tasks[c], data[c], &map, obs);
            read_bodies(m, data[c], &map, bodies);
            check(tt_session_set_input(session, slots[c], bodies, map.bodies, 0.0f, obs, n),
                  "tt_session_set_input");
        }
        t0 = now_ms();
        check(tt_session_step(session, NULL, means, pd,
                              NULL, (uint32_t)characters * info.action_size),
              "tt_session_step");
        t1 = now_ms();
        for (c = 0; c < characters; c++) {
            const float *row = pd + (size_t)slots[c] * info.action_size;
            uint32_t k;
            int s;
            if (idle) row = pose.angles;
            if (map.ball) {
                for (s = 0; s < PHYSICS_STEPS; s++) {
                    ball_pd(&map, data[c], row);
                    mj_step(m, data[c]);
                }
            } else {
                for (k = 0; k < map.dofs; k++) data[c]->ctrl[map.actuator[k]] = row[k];
                for (s = 0; s < PHYSICS_STEPS; s++) mj_step(m, data[c]);
            }
        }
        t2 = now_ms();
        step_ms[frame] = t1 - t0;
        physics_ms[frame] = t2 - t1;
        for (c = 0; c < characters; c++) {
            task_state *ts = &tasks[c];
            mjData *d = data[c];
            score_step(ts, d, &map, &out[task]);
            if (record && c == 0) {
                read_bodies(m, d, &map, bodies);
                recording_push(&rec, bodies, task, task == REACH ? ts->target : NULL);
            }
            if (fallen(m, d, &map)) {
                out[task].falls++;
                close_segment(ts, &out[task]);
                place(m, d, &map, &pose, d->xpos[3 * map.pelvis], d->xpos[3 * map.pelvis + 1],
                      heading(d, map.pelvis));
                read_bodies(m, d, &map, bodies);
                check(tt_session_reset_character(session, slots[c], bodies, map.bodies),
                      "tt_session_reset_character");
                new_target(ts, d, &map, 1);
                ts->last_xy[0] = d->xpos[3 * map.pelvis];
                ts->last_xy[1] = d->xpos[3 * map.pelvis + 1];
            } else if (ts->steps_in_segment >= ts->segment_length) {
                close_segment(ts, &out[task]);
                new_target(ts, d, &map, 0);
            }
        }
    }
    for (c = 0; c < characters; c++) close_segment(&tasks[c], &out[tasks[c].task]);

    printf("task        segments  passed  passed %%  falls/min  standing %%  pelvis m  speed m/s  "
           "along target m/s\n");
    for (t = 0; t < TASKS; t++) {
        const outcome *o = &out[t];
        double minutes = o->frames * CONTROL_DT / 60.0, n = o->frames ? o->frames : 1;
        char along[32] = "-";
        if (t != REACH) snprintf(along, sizeof along, "%.3f", o->speed_along_sum / n);
        printf("%-10s %9d %7d %9.1f %10.2f %11.1f %9.3f %10.3f %17s\n", TASK_NAMES[t],
               o->segments, o->passed, o->segments ? 100.0 * o->passed / o->segments : 0.0,
               minutes > 0 ? o->falls / minutes : 0.0, 100.0 * o->standing_frames / n,
               o->height_sum / n, o->speed_sum / n, along);
    }
    {
        double mean_step = 0.0, mean_phys = 0.0;
        for (frame = 0; frame < frames; frame++) {
            mean_step += step_ms[frame];
            mean_phys += physics_ms[frame];
        }
        mean_step /= frames;
        mean_phys /= frames;
        printf("per frame, %d characters: tt_session_step median %.3f ms (mean %.3f), "
               "MuJoCo %d x mj_step median %.3f ms (mean %.3f)\n",
               characters, median(step_ms, frames), mean_step, PHYSICS_STEPS,
               median(physics_ms, frames), mean_phys);
    }

    if (record) {
        recording_save(&rec, m, &map, bfm, record);
        printf("wrote %s (character 0, %d frames)\n", record, rec.frames);
        recording_free(&rec);
    }
    free(means);
    free(pd);
    free(step_ms);
    free(physics_ms);
    for (c = 0; c < characters; c++) mj_deleteData(data[c]);
    mj_deleteModel(m);
    tt_session_free(session);
    for (t = 0; t < TASKS; t++) tt_task_encoder_free(enc[t]);
    tt_bfm_free(bfm);
    return 0;
}
