/*
 * One game frame of many characters on several worker threads, through the C API, the way an
 * engine's job system would run it: the BFM and the task encoder are loaded once and shared; each
 * worker owns one session holding a disjoint range of the characters; every frame, each worker
 * feeds its characters (tt_session_set_input) and steps its session (tt_session_step), and the
 * frame ends when the last worker is done. No lock is taken: sessions share only the read-only
 * weights.
 *
 * Prints the kernel the library chose and, per thread count, the median and p99 frame time, the
 * cost per character and the scaling over one thread. The pose is a synthetic standing pose moved
 * forward kinematically (the cost does not depend on it).
 *
 * Build (after `cargo build --release -p tasktokens-ffi`), from the repository root:
 *   cc -std=c99 -O2 -Iinclude examples/c/frame_threads.c -Ltarget/release -ltasktokens \
 *      -Wl,-rpath,$PWD/target/release -lpthread -lm -o frame_threads
 * Run:
 *   ./frame_threads models/bfm.safetensors models/direction.safetensors [CHARACTERS [FRAMES [T...]]]
 * (defaults: 64 characters, 300 frames, 1 2 4 threads).
 */
#define _POSIX_C_SOURCE 200809L
#include "tasktokens.h"

#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define MAX_BODIES 64
#define MAX_THREADS 16
#define MAX_TASK_OBS 64
#define WARMUP 10

static const tt_bfm *g_bfm;
static const tt_task_encoder *g_enc;
static uint32_t g_bodies, g_actions, g_obs;
static int g_total_frames;
static pthread_barrier_t g_start, g_end;

typedef struct {
    tt_session *session;
    uint32_t count;              /* characters of this worker */
    uint32_t first;              /* index of its first character in the frame */
    tt_body_state *bodies;       /* count x g_bodies */
    float *means;                /* count x g_actions */
    int status;
} worker;

static int report(tt_status s, const char *what) {
    char msg[512];
    tt_last_error_message(msg, sizeof msg);
    fprintf(stderr, "%s: %s (%s)\n", what, tt_status_name(s), msg);
    return 1;
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e3 + (double)t.tv_nsec * 1e-6;
}

static void standing_pose(tt_body_state *b, uint32_t n, float yaw) {
    uint32_t i;
    for (i = 0; i < n; i++) {
        memset(&b[i], 0, sizeof b[i]);
        b[i].position[0] = 0.01f * (float)i;
        b[i].position[1] = 0.02f * (float)(i % 5) - 0.04f;
        b[i].position[2] = 0.9f + 0.03f * ((float)i - 8.0f);
        b[i].rotation[2] = sinf(0.5f * yaw);
        b[i].rotation[3] = cosf(0.5f * yaw);
        b[i].linear_velocity[0] = 1.0f;
    }
}

/* Creates the worker's session with its characters, all on the Direction task. */
static int setup(worker *w) {
    tt_session_options so = tt_session_default_options();
    uint32_t task, c, id;
    tt_status s;
    so.max_characters = w->count;
    if ((s = tt_session_create(g_bfm, &so, &w->session)) != TT_OK) return report(s, "create");
    if ((s = tt_session_add_task(w->session, g_enc, &task)) != TT_OK) return report(s, "add_task");
    w->bodies = malloc(sizeof(tt_body_state) * w->count * g_bodies);
    w->means = malloc(sizeof(float) * w->count * g_actions);
    if (!w->bodies || !w->means) return 1;
    for (c = 0; c < w->count; c++) {
        tt_body_state *b = w->bodies + (size_t)c * g_bodies;
        standing_pose(b, g_bodies, 0.01f * (float)(w->first + c));
        s = tt_session_add_character(w->session, b, g_bodies, w->first + c, &id);
        if (s != TT_OK) return report(s, "add_character");
        if ((s = tt_session_set_task(w->session, id, (int32_t)task)) != TT_OK)
            return report(s, "set_task");
    }
    return 0;
}

/* One frame of one worker: inputs, the step, the kinematic stand-in for physics. */
static int frame(worker *w) {
    float obs[MAX_TASK_OBS];
    uint32_t c, i;
    tt_status s;
    for (i = 0; i < g_obs; i++) obs[i] = (i % 3 == 2) ? 1.5f : (i % 3 == 0 ? 1.0f : 0.0f);
    for (c = 0; c < w->count; c++) {
        s = tt_session_set_input(w->session, c, w->bodies + (size_t)c * g_bodies, g_bodies, 0.0f,
                                 obs, g_obs);
        if (s != TT_OK) return report(s, "set_input");
    }
    s = tt_session_step(w->session, NULL, w->means, NULL, NULL, w->count * g_actions);
    if (s != TT_OK) return report(s, "step");
    for (c = 0; c < w->count * g_bodies; c++) w->bodies[c].position[0] += 1.0f / 30.0f;
    return 0;
}

static void *run_worker(void *arg) {
    worker *w = (worker *)arg;
    int f;
    for (f = 0; f < g_total_frames; f++) {
        pthread_barrier_wait(&g_start);
        if (w->status == 0) w->status = frame(w);
        pthread_barrier_wait(&g_end);
    }
    return NULL;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* Median and p99 frame time of `characters` characters over `threads` workers. */
static int measure(uint32_t characters, uint32_t threads, int frames, double *median, double *p99) {
    worker workers[MAX_THREADS];
    pthread_t tids[MAX_THREADS];
    double *times = malloc(sizeof(double) * (size_t)frames);
    uint32_t t;
    int f, rc = 0;
    if (!times) return 1;
    memset(workers, 0, sizeof workers);
    g_total_frames = WARMUP + frames;
    for (t = 0; t < threads; t++) {
        workers[t].first = characters * t / threads;
        workers[t].count = characters * (t + 1) / threads - workers[t].first;
        if (setup(&workers[t]) != 0) return 1;
    }
    pthread_barrier_init(&g_start, NULL, threads);
    pthread_barrier_init(&g_end, NULL, threads);
    for (t = 1; t < threads; t++) pthread_create(&tids[t], NULL, run_worker, &workers[t]);
    for (f = 0; f < g_total_frames; f++) {
        double t0;
        pthread_barrier_wait(&g_start);
        t0 = now_ms();
        if (workers[0].status == 0) workers[0].status = frame(&workers[0]);
        pthread_barrier_wait(&g_end);
        if (f >= WARMUP) times[f - WARMUP] = now_ms() - t0;
    }
    for (t = 1; t < threads; t++) pthread_join(tids[t], NULL);
    pthread_barrier_destroy(&g_start);
    pthread_barrier_destroy(&g_end);
    for (t = 0; t < threads; t++) {
        rc |= workers[t].status;
        tt_session_free(workers[t].session);
        free(workers[t].bodies);
        free(workers[t].means);
    }
    qsort(times, (size_t)frames, sizeof(double), cmp_double);
    *median = times[frames / 2];
    *p99 = times[(frames - 1) * 99 / 100];
    free(times);
    return rc;
}

int main(int argc, char **argv) {
    tt_bfm_info info;
    tt_task_encoder_info einfo;
    char kernel[32];
    uint32_t characters = 64, threads[MAX_THREADS] = {1, 2, 4}, nthreads = 3, i;
    int frames = 300;
    double base = 0.0;
    tt_status s;
    if (argc < 3) {
        fprintf(stderr, "usage: %s BFM ENCODER [CHARACTERS [FRAMES [THREADS...]]]\n", argv[0]);
        return 2;
    }
    if (argc > 3) characters = (uint32_t)strtoul(argv[3], NULL, 10);
    if (argc > 4) frames = atoi(argv[4]);
    if (argc > 5) {
        nthreads = 0;
        for (i = 5; i < (uint32_t)argc && nthreads < MAX_THREADS; i++)
            threads[nthreads++] = (uint32_t)strtoul(argv[i], NULL, 10);
    }
    if (characters == 0 || frames < 1) {
        fprintf(stderr, "need at least one character and one frame\n");
        return 2;
    }
    if ((s = tt_bfm_load_file(argv[1], &g_bfm)) != TT_OK) return report(s, argv[1]);
    if ((s = tt_task_encoder_load_file(g_bfm, argv[2], &g_enc)) != TT_OK) return report(s, argv[2]);
    memset(&info, 0, sizeof info);
    info.size = sizeof info;
    memset(&einfo, 0, sizeof einfo);
    einfo.size = sizeof einfo;
    if ((s = tt_bfm_get_info(g_bfm, &info)) != TT_OK) return report(s, "get_info");
    if ((s = tt_task_encoder_get_info(g_enc, &einfo)) != TT_OK) return report(s, "encoder info");
    if ((s = tt_bfm_kernel_name(g_bfm, kernel, sizeof kernel, NULL)) != TT_OK)
        return report(s, "kernel_name");
    g_bodies = info.body_count;
    g_actions = info.action_size;
    g_obs = einfo.obs_size;
    if (g_bodies > MAX_BODIES || g_obs > MAX_TASK_OBS) {
        fprintf(stderr, "model larger than this example's buffers\n");
        return 1;
    }
    printf("%u characters, kernel %s, %d frames per row\n", characters, kernel, frames);
    printf("| characters | threads | frame median ms | frame p99 ms | per character ms | "
           "scaling over 1 thread |\n|---|---|---|---|---|---|\n");
    for (i = 0; i < nthreads; i++) {
        double med, p99;
        uint32_t t = threads[i];
        if (t < 1 || t > MAX_THREADS || t > characters) {
            fprintf(stderr, "skipping %u threads\n", t);
            continue;
        }
        if (measure(characters, t, frames, &med, &p99) != 0) return 1;
        if (base == 0.0) base = med;
        printf("| %u | %u | %.3f | %.3f | %.4f | %.2fx |\n", characters, t, med, p99,
               med / characters, base / med);
    }
    tt_task_encoder_free(g_enc);
    tt_bfm_free(g_bfm);
    printf("done\n");
    return 0;
}
