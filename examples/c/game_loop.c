/*
 * A 30 Hz game loop against the tasktokens C API: one BFM, two task encoders, several
 * characters stepped in one batch per frame, a task switch mid-run (at FRAMES / 2, default 90
 * frames), per-frame step time.
 *
 * The "physics" is a trivial kinematic stand-in: each frame every body moves with the root's
 * velocity and the root turns a little with the mean PD target, where a real engine would drive
 * its joint motors to the PD targets and step its solver.
 *
 * Build (from the repository root, after `cargo build --release -p tasktokens-ffi`):
 *   cc -std=c99 -O2 -Iinclude examples/c/game_loop.c -Ltarget/release -ltasktokens \
 *      -Wl,-rpath,$PWD/target/release -lm -o game_loop
 * Models (untrained test models; see examples/c/README.md):
 *   cargo run -p tasktokens-ffi --example write_test_models -- /tmp/tt
 * Run:
 *   ./game_loop /tmp/tt/bfm.safetensors /tmp/tt/direction.safetensors /tmp/tt/reach.safetensors
 */
#ifndef _POSIX_C_SOURCE
#define _POSIX_C_SOURCE 200809L /* clock_gettime under -std=c99 */
#endif
#include "tasktokens.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define CHARACTERS 4
#define MAX_FRAMES 1000
#define MAX_BODIES 64
#define TASK_OBS 3

/* Prints the failed call, its status and the thread's last error message, then exits. */
static void check(tt_status s, const char *what) {
    if (s != TT_OK) {
        char msg[512];
        tt_last_error_message(msg, sizeof msg);
        fprintf(stderr, "%s failed: %s (%s)\n", what, tt_status_name(s), msg);
        exit(1);
    }
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e3 + (double)t.tv_nsec * 1e-6;
}

/* A standing pose: bodies stacked above the root at (x, 0), facing yaw, walking at 1 m/s. */
static void standing_pose(tt_body_state *bodies, uint32_t n, float x, float yaw) {
    uint32_t i;
    for (i = 0; i < n; i++) {
        tt_body_state *b = &bodies[i];
        memset(b, 0, sizeof *b);
        b->position[0] = x + 0.01f * (float)i;
        b->position[1] = 0.02f * (float)(i % 5) - 0.04f;
        b->position[2] = 0.9f + 0.03f * ((float)i - 8.0f);
        b->rotation[2] = sinf(yaw / 2.0f);
        b->rotation[3] = cosf(yaw / 2.0f);
        b->linear_velocity[0] = cosf(yaw);
        b->linear_velocity[1] = sinf(yaw);
    }
}

/* The stand-in for physics: integrate the root velocity, turn with the mean PD target. */
static void physics_step(tt_body_state *bodies, uint32_t n, const float *pd, uint32_t dofs,
                         float dt) {
    float turn = 0.0f, yaw;
    uint32_t i;
    for (i = 0; i < dofs; i++) turn += pd[i];
    turn = 0.05f * turn / (float)dofs;
    yaw = 2.0f * atan2f(bodies[0].rotation[2], bodies[0].rotation[3]) + turn * dt;
    for (i = 0; i < n; i++) {
        tt_body_state *b = &bodies[i];
        b->rotation[0] = b->rotation[1] = 0.0f;
        b->rotation[2] = sinf(yaw / 2.0f);
        b->rotation[3] = cosf(yaw / 2.0f);
        b->linear_velocity[0] = cosf(yaw);
        b->linear_velocity[1] = sinf(yaw);
        b->angular_velocity[2] = turn;
        b->position[0] += b->linear_velocity[0] * dt;
        b->position[1] += b->linear_velocity[1] * dt;
    }
}

/* Reads a whole file into a malloc'd buffer (the engine's asset system, in a real game). */
static unsigned char *read_all(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    unsigned char *data;
    long n;
    if (!f) return NULL;
    fseek(f, 0, SEEK_END);
    n = ftell(f);
    fseek(f, 0, SEEK_SET);
    data = (unsigned char *)malloc(n > 0 ? (size_t)n : 1);
    if (data && fread(data, 1, (size_t)n, f) != (size_t)n) {
        free(data);
        data = NULL;
    }
    fclose(f);
    *len = (size_t)n;
    return data;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int main(int argc, char **argv) {
    const tt_bfm *bfm = NULL;
    const tt_task_encoder *direction = NULL, *reach = NULL;
    tt_session *session = NULL;
    tt_bfm_info info;
    tt_task_encoder_info dir_info;
    tt_session_options opts = tt_session_default_options();
    tt_step_options step_opts = tt_step_default_options();
    static tt_body_state bodies[CHARACTERS][MAX_BODIES];
    uint32_t ids[CHARACTERS], dir_task, reach_task, c, i;
    float *means, *pd, *sampled;
    uint32_t buffer_len;
    static double times[MAX_FRAMES];
    unsigned char *reach_bytes, *state;
    size_t reach_len, state_size, written;
    char name[64];
    int frame, frames, switch_at;

    if (argc < 4) {
        fprintf(stderr, "usage: %s BFM DIRECTION_ENCODER REACH_ENCODER [FRAMES]\n", argv[0]);
        return 2;
    }
    frames = argc > 4 ? atoi(argv[4]) : 90;
    if (frames < 2 || frames > MAX_FRAMES) {
        fprintf(stderr, "FRAMES must be 2 to %d\n", MAX_FRAMES);
        return 2;
    }
    switch_at = frames / 2;
    if (tt_version_number() != TT_VERSION_NUMBER) {
        fprintf(stderr, "header %d and library %u disagree\n", TT_VERSION_NUMBER,
                tt_version_number());
        return 1;
    }
    printf("tasktokens %s\n", tt_version());

    /* Loading, before the game loop: the BFM from a path, one encoder from a path and one from
     * memory (as an engine's asset system would hand it over). */
    check(tt_bfm_load_file(argv[1], &bfm), "tt_bfm_load_file");
    check(tt_task_encoder_load_file(bfm, argv[2], &direction), "tt_task_encoder_load_file");
    reach_bytes = read_all(argv[3], &reach_len);
    if (!reach_bytes) {
        fprintf(stderr, "cannot read %s\n", argv[3]);
        return 1;
    }
    check(tt_task_encoder_load_memory(bfm, reach_bytes, reach_len, &reach),
          "tt_task_encoder_load_memory");
    free(reach_bytes); /* the library copied what it needs */

    memset(&info, 0, sizeof info);
    info.size = sizeof info;
    check(tt_bfm_get_info(bfm, &info), "tt_bfm_get_info");
    memset(&dir_info, 0, sizeof dir_info);
    dir_info.size = sizeof dir_info;
    check(tt_task_encoder_get_info(direction, &dir_info), "tt_task_encoder_get_info");
    check(tt_bfm_body_name(bfm, 0, name, sizeof name, NULL), "tt_bfm_body_name");
    printf("BFM: %u bodies (root %s), %u actions, %u prompt targets, task obs %u\n",
           info.body_count, name, info.action_size, info.max_prompt_targets, dir_info.obs_size);
    check(tt_bfm_kernel_name(bfm, name, sizeof name, NULL), "tt_bfm_kernel_name");
    printf("kernel on this CPU: %s\n", name);
    if (info.body_count > MAX_BODIES || dir_info.obs_size != TASK_OBS) {
        fprintf(stderr, "unexpected model sizes\n");
        return 1;
    }

    /* One session for this (the only) worker thread. */
    opts.max_characters = CHARACTERS;
    check(tt_session_create(bfm, &opts, &session), "tt_session_create");
    tt_bfm_free(bfm); /* the session and encoders hold their own references */
    check(tt_session_add_task(session, direction, &dir_task), "tt_session_add_task");
    check(tt_session_add_task(session, reach, &reach_task), "tt_session_add_task");

    for (c = 0; c < CHARACTERS; c++) {
        standing_pose(bodies[c], info.body_count, 0.0f, 0.3f * (float)c);
        check(tt_session_add_character(session, bodies[c], info.body_count, c, &ids[c]),
              "tt_session_add_character");
        check(tt_session_set_task(session, ids[c], (int32_t)dir_task), "tt_session_set_task");
    }
    /* Character 3 also gets a joint-conditioning prompt: its head 1.6 m up, in one second. */
    {
        tt_joint_target head;
        tt_pose_target target;
        memset(&head, 0, sizeof head);
        head.body = -1;
        head.body_name = "Head";
        head.position[0] = 1.0f;
        head.position[2] = 1.6f;
        head.has_position = 1;
        memset(&target, 0, sizeof target);
        target.time_offset = 1.0f;
        target.bodies = &head;
        target.body_count = 1;
        check(tt_session_set_prompt(session, ids[3], &target, 1, NULL, 0),
              "tt_session_set_prompt");
    }

    buffer_len = CHARACTERS * info.action_size;
    means = (float *)calloc(buffer_len, sizeof(float));
    pd = (float *)calloc(buffer_len, sizeof(float));
    sampled = (float *)calloc(buffer_len, sizeof(float));
    step_opts.pd_source = TT_PD_FROM_SAMPLED;
    printf("%d characters at 30 Hz, task direction; character 0 switches to reach at frame %d\n",
           CHARACTERS, switch_at);

    for (frame = 0; frame < frames; frame++) {
        double t0, t1, rms = 0.0;
        if (frame == switch_at) {
            check(tt_session_set_task(session, ids[0], (int32_t)reach_task),
                  "tt_session_set_task");
            printf("frame %d: character 0 switches to task reach\n", frame);
        }
        for (c = 0; c < CHARACTERS; c++) {
            /* direction: heading-frame direction xy and speed; reach: a target offset. */
            float obs[TASK_OBS] = {1.0f, 0.0f, 1.5f};
            if (c == 0 && frame >= switch_at) {
                obs[0] = 0.5f;
                obs[1] = -0.2f;
                obs[2] = 0.4f;
            }
            check(tt_session_set_input(session, ids[c], bodies[c], info.body_count, 0.0f, obs,
                                       TASK_OBS),
                  "tt_session_set_input");
        }
        t0 = now_ms();
        check(tt_session_step(session, &step_opts, means, pd, sampled, buffer_len),
              "tt_session_step");
        t1 = now_ms();
        times[frame] = t1 - t0;
        for (c = 0; c < CHARACTERS; c++) {
            physics_step(bodies[c], info.body_count, pd + ids[c] * info.action_size,
                         info.action_size, info.control_dt);
        }
        for (i = 0; i < buffer_len; i++) {
            if (!isfinite(means[i]) || !isfinite(pd[i])) {
                fprintf(stderr, "non-finite output at frame %d\n", frame);
                return 1;
            }
            rms += (double)means[i] * (double)means[i];
        }
        printf("frame %3d: step %7.3f ms, rms action %.6f, character 0 at x = %.3f\n", frame,
               times[frame], sqrt(rms / buffer_len), bodies[0][0].position[0]);
    }

    /* Save and restore a character (rollback netcode, save games). */
    check(tt_session_character_state_size(session, &state_size),
          "tt_session_character_state_size");
    state = (unsigned char *)malloc(state_size);
    check(tt_session_save_character(session, ids[0], state, state_size, &written),
          "tt_session_save_character");
    check(tt_session_restore_character(session, ids[1], state, written),
          "tt_session_restore_character");
    printf("saved character 0 (%zu of %zu bytes) and restored it into character 1\n", written,
           state_size);
    free(state);

    qsort(times, (size_t)frames, sizeof times[0], cmp_double);
    printf("step time over %d frames, %d characters: median %.3f ms, max %.3f ms\n", frames,
           CHARACTERS, times[frames / 2], times[frames - 1]);

    free(means);
    free(pd);
    free(sampled);
    tt_session_free(session);
    tt_task_encoder_free(direction);
    tt_task_encoder_free(reach);
    printf("done\n");
    return 0;
}
