/*
 * Several threads, each with its own session, sharing one BFM and one task encoder, produce
 * bitwise the same actions (means and samples) as one thread running the same characters.
 *
 * usage: threads BFM DIRECTION THREADS FRAMES
 */
#include "tasktokens.h"

#include <math.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#define CHARS 3
#define MAX_BODIES 64

static const tt_bfm *g_bfm;
static const tt_task_encoder *g_enc;
static uint32_t g_bodies, g_actions;
static int g_frames;

typedef struct {
    float *out; /* frames x 2 x CHARS x actions */
    int status;
} job;

static int fail(tt_status s, const char *what) {
    char msg[512];
    tt_last_error_message(msg, sizeof msg);
    fprintf(stderr, "%s: %s (%s)\n", what, tt_status_name(s), msg);
    return 1;
}

#define TRY(call)                                          \
    do {                                                   \
        tt_status s_ = (call);                             \
        if (s_ != TT_OK) {                                 \
            fail(s_, #call);                               \
            j->status = 1;                                 \
            goto done;                                     \
        }                                                  \
    } while (0)

static void *worker(void *arg) {
    job *j = (job *)arg;
    tt_session *s = NULL;
    tt_session_options so = tt_session_default_options();
    tt_body_state bodies[CHARS][MAX_BODIES];
    uint32_t ids[CHARS], task, c, i, len = CHARS * g_actions;
    float obs[3] = {1.0f, 0.0f, 1.5f};
    int f;
    j->status = 0;
    so.max_characters = CHARS;
    TRY(tt_session_create(g_bfm, &so, &s));
    TRY(tt_session_add_task(s, g_enc, &task));
    for (c = 0; c < CHARS; c++) {
        memset(bodies[c], 0, sizeof bodies[c]);
        for (i = 0; i < g_bodies; i++) {
            bodies[c][i].position[0] = 0.1f * (float)c + 0.01f * (float)i;
            bodies[c][i].position[2] = 0.9f + 0.03f * (float)i;
            bodies[c][i].rotation[3] = 1.0f;
            bodies[c][i].linear_velocity[0] = 1.0f;
        }
        TRY(tt_session_add_character(s, bodies[c], g_bodies, 100 + c, &ids[c]));
        TRY(tt_session_set_task(s, ids[c], c == 2 ? TT_NO_TASK : (int32_t)task));
    }
    for (f = 0; f < g_frames; f++) {
        float *means = j->out + (size_t)f * 2 * len, *sampled = means + len;
        if (f == g_frames / 2) TRY(tt_session_set_task(s, ids[1], TT_NO_TASK));
        for (c = 0; c < CHARS; c++) {
            int has_task = c == 0 || (c == 1 && f < g_frames / 2);
            TRY(tt_session_set_input(s, ids[c], bodies[c], g_bodies, 0.0f,
                                     has_task ? obs : NULL, has_task ? 3 : 0));
        }
        TRY(tt_session_step(s, NULL, means, NULL, sampled, len));
        for (c = 0; c < CHARS; c++)
            for (i = 0; i < g_bodies; i++)
                bodies[c][i].position[0] += 1.0f / 30.0f + 0.001f * means[c * g_actions + i % 8];
    }
done:
    tt_session_free(s);
    return NULL;
}

int main(int argc, char **argv) {
    tt_bfm_info info;
    int threads, t, equal = 1;
    size_t per_run;
    job ref, *jobs;
    pthread_t *tids;
    tt_status s;
    if (argc < 5) {
        fprintf(stderr, "usage: threads BFM DIRECTION THREADS FRAMES\n");
        return 2;
    }
    threads = atoi(argv[3]);
    g_frames = atoi(argv[4]);
    if ((s = tt_bfm_load_file(argv[1], &g_bfm)) != TT_OK) return fail(s, "load bfm");
    if ((s = tt_task_encoder_load_file(g_bfm, argv[2], &g_enc)) != TT_OK)
        return fail(s, "load encoder");
    memset(&info, 0, sizeof info);
    info.size = sizeof info;
    if ((s = tt_bfm_get_info(g_bfm, &info)) != TT_OK) return fail(s, "info");
    g_bodies = info.body_count;
    g_actions = info.action_size;
    per_run = (size_t)g_frames * 2 * CHARS * g_actions;

    ref.out = (float *)calloc(per_run, sizeof(float));
    worker(&ref);
    if (ref.status) return 1;

    jobs = (job *)calloc((size_t)threads, sizeof(job));
    tids = (pthread_t *)calloc((size_t)threads, sizeof(pthread_t));
    for (t = 0; t < threads; t++) {
        jobs[t].out = (float *)calloc(per_run, sizeof(float));
        pthread_create(&tids[t], NULL, worker, &jobs[t]);
    }
    for (t = 0; t < threads; t++) pthread_join(tids[t], NULL);
    for (t = 0; t < threads; t++) {
        if (jobs[t].status) return 1;
        if (memcmp(jobs[t].out, ref.out, per_run * sizeof(float)) != 0) {
            fprintf(stderr, "thread %d differs from the single-thread run\n", t);
            equal = 0;
        }
        free(jobs[t].out);
    }
    {
        size_t k;
        for (k = 0; k < per_run; k++)
            if (!isfinite(ref.out[k])) {
                fprintf(stderr, "non-finite output\n");
                return 1;
            }
    }
    free(ref.out);
    free(jobs);
    free(tids);
    tt_task_encoder_free(g_enc);
    tt_bfm_free(g_bfm);
    if (!equal) return 1;
    printf("threads: %d threads x %d frames x %d characters bitwise equal to one thread\n",
           threads, g_frames, CHARS);
    return 0;
}
