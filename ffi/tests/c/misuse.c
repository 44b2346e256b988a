/*
 * Misuse of the C API: NULL for every pointer argument, wrong struct sizes, out-of-range slots,
 * tasks, bodies and enum values, bad flags, misaligned and short buffers, truncated /
 * wrong-shape / wrong-BFM files, and a forced panic. Every call must return the expected error
 * code with a message, and never crash; outputs must be untouched on failure.
 *
 * usage: misuse BFM DIRECTION TRUNCATED WRONG_SHAPE OTHER_BFM
 */
#include "tasktokens.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* Hidden test-only entry point (not in the header). */
extern tt_status tt_test_force_panic(void);

static int checks = 0, failures = 0;
static char last_msg[1024];

static void expect_status(tt_status got, tt_status want, const char *expr, int line) {
    size_t n = tt_last_error_message(last_msg, sizeof last_msg);
    checks++;
    if (got != want) {
        fprintf(stderr, "line %d: %s returned %s, expected %s (message: %s)\n", line, expr,
                tt_status_name(got), tt_status_name(want), last_msg);
        failures++;
    } else if (want != TT_OK && (n == 0 || strlen(last_msg) == 0)) {
        fprintf(stderr, "line %d: %s failed without a message\n", line, expr);
        failures++;
    } else if (want == TT_OK && n != 0) {
        fprintf(stderr, "line %d: %s succeeded but left the message \"%s\"\n", line, expr,
                last_msg);
        failures++;
    } else if (want != TT_OK && getenv("TT_VERBOSE")) {
        printf("  %-28s %s\n", tt_status_name(got), last_msg);
    }
}

#define EXPECT(call, want) expect_status((call), (want), #call, __LINE__)
#define EXPECT_MSG(sub)                                                                   \
    do {                                                                                   \
        checks++;                                                                          \
        if (!strstr(last_msg, (sub))) {                                                    \
            fprintf(stderr, "line %d: message \"%s\" lacks \"%s\"\n", __LINE__, last_msg,  \
                    (sub));                                                                \
            failures++;                                                                    \
        }                                                                                  \
    } while (0)
#define CHECK(cond)                                                                       \
    do {                                                                                   \
        checks++;                                                                          \
        if (!(cond)) {                                                                     \
            fprintf(stderr, "line %d: %s is false\n", __LINE__, #cond);                    \
            failures++;                                                                    \
        }                                                                                  \
    } while (0)

static unsigned char *read_all(const char *path, size_t *len) {
    FILE *f = fopen(path, "rb");
    unsigned char *data;
    long n;
    if (!f) {
        fprintf(stderr, "cannot open %s\n", path);
        exit(2);
    }
    fseek(f, 0, SEEK_END);
    n = ftell(f);
    fseek(f, 0, SEEK_SET);
    data = (unsigned char *)malloc((size_t)n + 1);
    if (fread(data, 1, (size_t)n, f) != (size_t)n) exit(2);
    fclose(f);
    *len = (size_t)n;
    return data;
}

static void pose(tt_body_state *b, uint32_t n) {
    uint32_t i;
    memset(b, 0, n * sizeof *b);
    for (i = 0; i < n; i++) {
        b[i].position[2] = 0.9f + 0.02f * (float)i;
        b[i].rotation[3] = 1.0f;
    }
}

int main(int argc, char **argv) {
    const char *bfm_path, *dir_path, *trunc_path, *shape_path, *other_path, *bare_path;
    static int sentinel_storage;
    const tt_bfm *bfm = NULL, *b2 = NULL;
    const tt_task_encoder *enc = NULL, *e2 = NULL;
    tt_session *s = NULL, *s2 = NULL;
    tt_bfm_info info;
    tt_task_encoder_info einfo;
    tt_session_options so;
    tt_step_options st;
    tt_body_state bodies[64];
    uint32_t n, a, u, c0, c1, c2, task;
    int32_t failed = 7, active = 7;
    size_t len, state_size, written;
    char buf[128];
    unsigned char *bytes, *state;
    float *means, *pd, *sampled, obs[3] = {1.0f, 0.0f, 1.5f}, text[1024];
    float *aligned_block;
    uint32_t buffer_len;
    tt_joint_target jt;
    tt_pose_target pt, many[64];
    int i;

    if (argc < 7) {
        fprintf(stderr,
                "usage: misuse BFM DIRECTION TRUNCATED WRONG_SHAPE OTHER_BFM BARE_BFM\n");
        return 2;
    }
    bfm_path = argv[1];
    dir_path = argv[2];
    trunc_path = argv[3];
    shape_path = argv[4];
    other_path = argv[5];
    bare_path = argv[6];

    /* ---- version, status names, messages ---- */
    CHECK(tt_version_number() == TT_VERSION_NUMBER);
    CHECK(tt_version() != NULL);
    CHECK(strcmp(tt_status_name(TT_OK), "TT_OK") == 0);
    CHECK(strcmp(tt_status_name(TT_ERROR_PANIC), "TT_ERROR_PANIC") == 0);
    CHECK(strcmp(tt_status_name(12345), "TT_UNKNOWN_STATUS") == 0);
    CHECK(tt_last_error_message(NULL, 0) == 0);
    CHECK(tt_last_error_message(NULL, 100) == 0);

    /* ---- NULL-safe destroy ---- */
    tt_bfm_free(NULL);
    tt_task_encoder_free(NULL);
    tt_session_free(NULL);

    /* ---- loading the BFM ---- */
    bfm = (const tt_bfm *)(const void *)&sentinel_storage;
    EXPECT(tt_bfm_load_file(NULL, &bfm), TT_ERROR_NULL_ARGUMENT);
    EXPECT_MSG("path");
    CHECK(bfm == NULL); /* out-pointer cleared on failure */
    EXPECT(tt_bfm_load_file(bfm_path, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT_MSG("out_bfm");
    EXPECT(tt_bfm_load_file("/nonexistent/bfm.safetensors", &bfm), TT_ERROR_IO);
    EXPECT(tt_bfm_load_file(dir_path, &bfm), TT_ERROR_INVALID_FILE); /* an encoder, not a BFM */
    EXPECT(tt_bfm_load_file(trunc_path, &bfm), TT_ERROR_INVALID_FILE);
    EXPECT(tt_bfm_load_file("\xff\xfe", &bfm), TT_ERROR_INVALID_ARGUMENT); /* not UTF-8 */
    EXPECT(tt_bfm_load_memory(NULL, 10, &bfm), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_load_memory((const uint8_t *)"abc", 0, &bfm), TT_ERROR_INVALID_FILE);
    EXPECT(tt_bfm_load_memory((const uint8_t *)"garbage garbage", 15, &bfm),
           TT_ERROR_INVALID_FILE);
    EXPECT(tt_bfm_load_memory((const uint8_t *)"abc", 3, NULL), TT_ERROR_NULL_ARGUMENT);
    CHECK(bfm == NULL);
    bytes = read_all(bfm_path, &len);
    EXPECT(tt_bfm_load_memory(bytes, len / 2, &bfm), TT_ERROR_INVALID_FILE); /* truncated */
    EXPECT(tt_bfm_load_memory(bytes, len, &b2), TT_OK);
    free(bytes);
    EXPECT(tt_bfm_load_file(bfm_path, &bfm), TT_OK);
    CHECK(bfm != NULL && b2 != NULL);
    tt_bfm_free(b2);

    /* ---- BFM queries ---- */
    memset(&info, 0, sizeof info);
    EXPECT(tt_bfm_get_info(bfm, &info), TT_ERROR_STRUCT_SIZE); /* size 0 */
    info.size = 3;
    EXPECT(tt_bfm_get_info(bfm, &info), TT_ERROR_STRUCT_SIZE);
    info.size = sizeof info + 4;
    EXPECT(tt_bfm_get_info(bfm, &info), TT_ERROR_STRUCT_SIZE);
    CHECK(info.action_size == 0); /* untouched on failure */
    info.size = sizeof info;
    EXPECT(tt_bfm_get_info(NULL, &info), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_get_info(bfm, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_get_info(bfm, &info), TT_OK);
    n = info.body_count;
    a = info.action_size;
    CHECK(n == 24 && a == 69 && info.text_size > 0 && info.max_prompt_targets > 0);

    EXPECT(tt_bfm_body_name(NULL, 0, buf, sizeof buf, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_body_name(bfm, 0, NULL, 5, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_body_name(bfm, n, buf, sizeof buf, &len), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_bfm_body_name(bfm, 0xffffffffu, buf, sizeof buf, &len), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_bfm_body_name(bfm, 0, NULL, 0, &len), TT_OK); /* size query */
    CHECK(len == 6);
    EXPECT(tt_bfm_body_name(bfm, 0, buf, 3, &len), TT_ERROR_BUFFER_TOO_SMALL);
    CHECK(strcmp(buf, "Pe") == 0 && len == 6);
    EXPECT(tt_bfm_body_name(bfm, 0, buf, sizeof buf, NULL), TT_OK);
    CHECK(strcmp(buf, "Pelvis") == 0);
    EXPECT(tt_bfm_body_index(NULL, "Head", &u), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_body_index(bfm, NULL, &u), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_body_index(bfm, "Head", NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_body_index(bfm, "Tail", &u), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_bfm_body_index(bfm, "Head", &u), TT_OK);
    CHECK(u == 13);
    EXPECT(tt_bfm_conditioning_body(NULL, 0, &u), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_conditioning_body(bfm, 0, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_conditioning_body(bfm, info.conditioning_body_count, &u),
           TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_bfm_conditioning_body(bfm, 0, &u), TT_OK);
    EXPECT(tt_bfm_content_hash(NULL, buf, sizeof buf, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_content_hash(bfm, NULL, 10, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_content_hash(bfm, buf, 10, &len), TT_ERROR_BUFFER_TOO_SMALL);
    EXPECT(tt_bfm_content_hash(bfm, buf, sizeof buf, &len), TT_OK);
    CHECK(len == 64 && strlen(buf) == 64);

    /* The standing pose (ffi/tests/common: angle k = k / 100, pelvis 0.93 m); nothing is written
     * on failure, and a file without one says so. */
    {
        float angles[70], height = -1.0f;
        const tt_bfm *bare = NULL;
        for (i = 0; i < 70; i++) angles[i] = -7.0f;
        EXPECT(tt_bfm_standing_pose(NULL, angles, a, &height), TT_ERROR_NULL_ARGUMENT);
        EXPECT(tt_bfm_standing_pose(bfm, NULL, a, &height), TT_ERROR_NULL_ARGUMENT);
        EXPECT(tt_bfm_standing_pose(bfm, angles, a, NULL), TT_ERROR_NULL_ARGUMENT);
        EXPECT(tt_bfm_standing_pose(bfm, angles, a - 1, &height), TT_ERROR_BUFFER_TOO_SMALL);
        CHECK(angles[0] == -7.0f && height == -1.0f);
        EXPECT(tt_bfm_standing_pose(bfm, angles, 70, &height), TT_OK);
        for (i = 0; i < (int)a; i++) CHECK(fabsf(angles[i] - (float)i / 100.0f) < 1e-6f);
        CHECK(angles[a] == -7.0f && fabsf(height - 0.93f) < 1e-6f);
        EXPECT(tt_bfm_load_file(bare_path, &bare), TT_OK);
        EXPECT(tt_bfm_standing_pose(bare, angles, a, &height), TT_ERROR_NOT_PRESENT);
        CHECK(strstr(last_msg, "no standing pose") != NULL);
        tt_bfm_free(bare);
    }
    EXPECT(tt_bfm_kernel_name(NULL, buf, sizeof buf, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_kernel_name(bfm, NULL, 10, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_bfm_kernel_name(bfm, NULL, 0, &len), TT_OK); /* size query */
    CHECK(len >= 4);
    EXPECT(tt_bfm_kernel_name(bfm, buf, 2, &len), TT_ERROR_BUFFER_TOO_SMALL);
    EXPECT(tt_bfm_kernel_name(bfm, buf, sizeof buf, &len), TT_OK);
    CHECK(strcmp(buf, "avx512") == 0 || strcmp(buf, "avx2") == 0 || strcmp(buf, "neon") == 0 ||
          strcmp(buf, "portable") == 0);
    CHECK(strlen(buf) == len);

    /* ---- task encoders ---- */
    enc = (const tt_task_encoder *)(const void *)&sentinel_storage;
    EXPECT(tt_task_encoder_load_file(NULL, dir_path, &enc), TT_ERROR_NULL_ARGUMENT);
    CHECK(enc == NULL);
    EXPECT(tt_task_encoder_load_file(bfm, NULL, &enc), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_load_file(bfm, dir_path, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_load_file(bfm, "/nonexistent.safetensors", &enc), TT_ERROR_IO);
    EXPECT(tt_task_encoder_load_file(bfm, trunc_path, &enc), TT_ERROR_INVALID_FILE);
    EXPECT(tt_task_encoder_load_file(bfm, shape_path, &enc), TT_ERROR_INVALID_FILE);
    EXPECT(tt_task_encoder_load_file(bfm, other_path, &enc), TT_ERROR_INCOMPATIBLE);
    EXPECT_MSG("trained for BFM");
    EXPECT(tt_task_encoder_load_file(bfm, bfm_path, &enc), TT_ERROR_INVALID_FILE);
    EXPECT(tt_task_encoder_load_memory(NULL, (const uint8_t *)"x", 1, &enc),
           TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_load_memory(bfm, NULL, 1, &enc), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_load_memory(bfm, (const uint8_t *)"x", 1, NULL),
           TT_ERROR_NULL_ARGUMENT);
    bytes = read_all(trunc_path, &len);
    EXPECT(tt_task_encoder_load_memory(bfm, bytes, len, &enc), TT_ERROR_INVALID_FILE);
    free(bytes);
    CHECK(enc == NULL);
    bytes = read_all(dir_path, &len);
    EXPECT(tt_task_encoder_load_memory(bfm, bytes, len, &e2), TT_OK);
    free(bytes);
    EXPECT(tt_task_encoder_load_file(bfm, dir_path, &enc), TT_OK);
    memset(&einfo, 0, sizeof einfo);
    EXPECT(tt_task_encoder_get_info(enc, &einfo), TT_ERROR_STRUCT_SIZE);
    einfo.size = sizeof einfo;
    EXPECT(tt_task_encoder_get_info(NULL, &einfo), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_get_info(enc, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_get_info(enc, &einfo), TT_OK);
    CHECK(einfo.obs_size == 3 && einfo.input_size == 9);
    EXPECT(tt_task_encoder_name(NULL, buf, sizeof buf, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_name(enc, NULL, 4, &len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_task_encoder_name(enc, buf, sizeof buf, &len), TT_OK);
    CHECK(strcmp(buf, "direction") == 0 && len == 9);

    /* ---- sessions ---- */
    so = tt_session_default_options();
    CHECK(so.size == sizeof so && so.max_characters > 0);
    so.max_characters = 2;
    EXPECT(tt_session_create(NULL, &so, &s), TT_ERROR_NULL_ARGUMENT);
    CHECK(s == NULL);
    EXPECT(tt_session_create(bfm, &so, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT_MSG("out_session");
    so.size = 0;
    EXPECT(tt_session_create(bfm, &so, &s), TT_ERROR_STRUCT_SIZE);
    so.size = sizeof so - 1;
    EXPECT(tt_session_create(bfm, &so, &s), TT_ERROR_STRUCT_SIZE);
    so.size = sizeof so;
    so.max_characters = 0;
    EXPECT(tt_session_create(bfm, &so, &s), TT_ERROR_OUT_OF_RANGE);
    so.max_characters = TT_MAX_CHARACTERS + 1;
    EXPECT(tt_session_create(bfm, &so, &s), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_create(bfm, NULL, &s2), TT_OK); /* NULL options: the defaults */
    tt_session_free(s2);
    so.max_characters = 2;
    EXPECT(tt_session_create(bfm, &so, &s), TT_OK);

    EXPECT(tt_session_add_task(NULL, enc, &task), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_add_task(s, NULL, &task), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_add_task(s, enc, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_add_task(s, enc, &task), TT_OK);
    CHECK(task == 0);
    EXPECT(tt_session_add_task(s, enc, &task), TT_OK); /* same encoder: same index */
    CHECK(task == 0);

    pose(bodies, n);
    EXPECT(tt_session_add_character(NULL, bodies, n, 1, &c0), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_add_character(s, NULL, n, 1, &c0), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_add_character(s, bodies, n, 1, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_add_character(s, bodies, 3, 1, &c0), TT_ERROR_INVALID_ARGUMENT);
    EXPECT(tt_session_add_character(s, bodies, 0, 1, &c0), TT_ERROR_INVALID_ARGUMENT);
    bodies[5].position[1] = (float)NAN;
    EXPECT(tt_session_add_character(s, bodies, n, 1, &c0), TT_ERROR_INVALID_ARGUMENT);
    pose(bodies, n);
    bodies[0].rotation[3] = 0.0f; /* a zero quaternion */
    EXPECT(tt_session_add_character(s, bodies, n, 1, &c0), TT_ERROR_INVALID_ARGUMENT);
    pose(bodies, n);
    EXPECT(tt_session_add_character(s, bodies, n, 1, &c0), TT_OK);
    EXPECT(tt_session_add_character(s, bodies, n, 2, &c1), TT_OK);
    EXPECT(tt_session_add_character(s, bodies, n, 3, &c2), TT_ERROR_SESSION_FULL);
    CHECK(c0 == 0 && c1 == 1);

    EXPECT(tt_session_remove_character(NULL, c0), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_remove_character(s, 2), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_remove_character(s, 0xffffffffu), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_remove_character(s, c1), TT_OK);
    EXPECT(tt_session_remove_character(s, c1), TT_ERROR_OUT_OF_RANGE); /* already empty */
    EXPECT(tt_session_add_character(s, bodies, n, 2, &c1), TT_OK);
    CHECK(c1 == 1);

    EXPECT(tt_session_reset_character(NULL, c0, bodies, n), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_reset_character(s, c0, NULL, n), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_reset_character(s, 7, bodies, n), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_reset_character(s, c0, bodies, n + 1), TT_ERROR_INVALID_ARGUMENT);
    EXPECT(tt_session_reset_character(s, c0, bodies, n), TT_OK);

    EXPECT(tt_session_set_task(NULL, c0, 0), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_task(s, 9, 0), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_set_task(s, c0, 1), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_set_task(s, c0, -2), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_set_task(s, c0, 2147483647), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_set_task(s, c0, TT_NO_TASK), TT_OK);
    EXPECT(tt_session_set_task(s, c0, 0), TT_OK);

    /* ---- prompts ---- */
    memset(&jt, 0, sizeof jt);
    memset(&pt, 0, sizeof pt);
    jt.body = 13; /* Head */
    jt.has_position = 1;
    jt.position[2] = 1.6f;
    pt.time_offset = 0.5f;
    pt.bodies = &jt;
    pt.body_count = 1;
    EXPECT(tt_session_set_prompt(NULL, c0, &pt, 1, NULL, 0), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_prompt(s, c0, NULL, 1, NULL, 0), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_prompt(s, 5, &pt, 1, NULL, 0), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, info.text_size), TT_ERROR_NULL_ARGUMENT);
    pt.bodies = NULL;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_NULL_ARGUMENT);
    pt.bodies = &jt;
    jt.body = 99;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_OUT_OF_RANGE);
    jt.body = -5;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_OUT_OF_RANGE);
    jt.body = -1;
    jt.body_name = NULL;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_NULL_ARGUMENT);
    jt.body_name = "Tail";
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_OUT_OF_RANGE);
    jt.body_name = "L_Knee"; /* a body, but not a conditioning body */
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
    jt.body_name = "Head";
    jt.has_position = 2;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
    jt.has_position = 1;
    jt.position[0] = (float)INFINITY;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
    jt.position[0] = 0.0f;
    jt.has_rotation = 1; /* a zero quaternion */
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
    jt.has_rotation = 0;
    pt.time_offset = (float)NAN;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
    pt.time_offset = 0.5f;
    pt.has_root_heading = 7;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
    pt.has_root_heading = 0;
    for (i = 0; i < 64; i++) many[i] = pt;
    EXPECT(tt_session_set_prompt(s, c0, many, info.max_prompt_targets + 1, NULL, 0),
           TT_ERROR_INVALID_ARGUMENT);
    for (i = 0; i < 1024; i++) text[i] = 0.01f * (float)i;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, text, info.text_size - 1),
           TT_ERROR_INVALID_ARGUMENT);
    text[3] = (float)NAN;
    EXPECT(tt_session_set_prompt(s, c0, &pt, 1, text, info.text_size),
           TT_ERROR_INVALID_ARGUMENT);
    text[3] = 0.03f;
    /* Counts above the model's limits are refused before the arrays are read: each array
     * below holds exactly the limit (heap blocks, so that AddressSanitizer sees any read past
     * their end). */
    {
        tt_pose_target *exact = malloc(sizeof *exact * info.max_prompt_targets);
        float *exact_text = malloc(sizeof *exact_text * info.text_size);
        tt_joint_target *exact_joints = malloc(sizeof *exact_joints * info.conditioning_body_count);
        CHECK(exact != NULL && exact_text != NULL && exact_joints != NULL);
        for (i = 0; i < (int)info.max_prompt_targets; i++) exact[i] = pt;
        for (i = 0; i < (int)info.text_size; i++) exact_text[i] = 0.0f;
        for (i = 0; i < (int)info.conditioning_body_count; i++) exact_joints[i] = jt;
        EXPECT(tt_session_set_prompt(s, c0, exact, info.max_prompt_targets + 1, NULL, 0),
               TT_ERROR_INVALID_ARGUMENT);
        EXPECT_MSG("target_count");
        EXPECT(tt_session_set_prompt(s, c0, &pt, 1, exact_text, info.text_size + 1),
               TT_ERROR_INVALID_ARGUMENT);
        EXPECT_MSG("text_len");
        pt.bodies = exact_joints;
        pt.body_count = info.conditioning_body_count + 1;
        EXPECT(tt_session_set_prompt(s, c0, &pt, 1, NULL, 0), TT_ERROR_INVALID_ARGUMENT);
        EXPECT_MSG("body_count");
        pt.bodies = &jt;
        pt.body_count = 1;
        free(exact);
        free(exact_text);
        free(exact_joints);
    }
    EXPECT(tt_session_set_prompt(s, c0, many, info.max_prompt_targets, text, info.text_size),
           TT_OK);
    EXPECT(tt_session_set_prompt(s, c1, &pt, 1, NULL, 0), TT_OK);
    EXPECT(tt_session_set_prompt(s, c1, NULL, 0, NULL, 0), TT_OK); /* clear */

    /* ---- inputs ---- */
    EXPECT(tt_session_set_input(NULL, c0, bodies, n, 0.0f, obs, 3), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_input(s, c0, NULL, n, 0.0f, obs, 3), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_input(s, c0, bodies, n, 0.0f, NULL, 3), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_input(s, 2, bodies, n, 0.0f, obs, 3), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_set_input(s, c0, bodies, n - 1, 0.0f, obs, 3), TT_ERROR_INVALID_ARGUMENT);
    EXPECT(tt_session_set_input(s, c0, bodies, n, (float)NAN, obs, 3),
           TT_ERROR_INVALID_ARGUMENT);
    EXPECT(tt_session_set_input(s, c0, bodies, n, 0.0f, text, 100), TT_ERROR_INVALID_ARGUMENT);
    bodies[3].angular_velocity[0] = (float)INFINITY;
    EXPECT(tt_session_set_input(s, c0, bodies, n, 0.0f, obs, 3), TT_ERROR_INVALID_ARGUMENT);
    pose(bodies, n);

    /* ---- step ---- */
    buffer_len = so.max_characters * a;
    means = (float *)calloc(buffer_len, sizeof(float));
    pd = (float *)calloc(buffer_len, sizeof(float));
    sampled = (float *)calloc(buffer_len, sizeof(float));
    aligned_block = (float *)calloc(buffer_len + 1, sizeof(float));
    st = tt_step_default_options();
    CHECK(st.size == sizeof st && st.pd_source == TT_PD_FROM_MEANS && st.skip_unfed == 0);
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_MISSING_INPUT);
    EXPECT(tt_session_set_input(s, c0, bodies, n, 0.0f, obs, 3), TT_OK);
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_MISSING_INPUT);
    EXPECT_MSG("character 1");
    /* The failing character's slot is machine-readable too. */
    EXPECT(tt_session_failed_character(NULL, &failed), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_failed_character(s, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_failed_character(s, &failed), TT_OK);
    CHECK(failed == (int32_t)c1);
    /* Character 1 has no task but gets task values: the step fails and writes nothing. */
    EXPECT(tt_session_set_input(s, c1, bodies, n, 0.0f, obs, 3), TT_OK);
    for (u = 0; u < buffer_len; u++) means[u] = 42.0f;
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_INVALID_ARGUMENT);
    for (u = 0; u < buffer_len; u++) CHECK(means[u] == 42.0f);
    EXPECT(tt_session_failed_character(s, &failed), TT_OK);
    CHECK(failed == (int32_t)c1);
    EXPECT(tt_session_set_input(s, c1, bodies, n, 0.0f, NULL, 0), TT_OK);
    EXPECT(tt_session_step(NULL, &st, means, pd, sampled, buffer_len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_step(s, &st, NULL, pd, sampled, buffer_len), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len - 1),
           TT_ERROR_BUFFER_TOO_SMALL);
    EXPECT(tt_session_failed_character(s, &failed), TT_OK);
    CHECK(failed == -1); /* a buffer, not a character */
    EXPECT(tt_session_step(s, &st, (float *)(void *)((char *)aligned_block + 1), NULL, NULL,
                           buffer_len),
           TT_ERROR_INVALID_ARGUMENT); /* misaligned */
    st.size = 4;
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_STRUCT_SIZE);
    st = tt_step_default_options();
    st.pd_source = 7;
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_OUT_OF_RANGE);
    st.pd_source = -1;
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_OUT_OF_RANGE);
    st = tt_step_default_options();
    st.skip_unfed = 2;
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_ERROR_INVALID_ARGUMENT);
    for (u = 0; u < buffer_len; u++) CHECK(means[u] == 42.0f);
    st = tt_step_default_options();
    EXPECT(tt_session_step(s, &st, means, pd, sampled, buffer_len), TT_OK);
    EXPECT(tt_session_failed_character(s, &failed), TT_OK);
    CHECK(failed == -1);
    for (u = 0; u < buffer_len; u++) {
        CHECK(isfinite(means[u]) && means[u] != 42.0f);
        CHECK(fabsf(pd[u] - 3.14159265f * fmaxf(-1.0f, fminf(1.0f, means[u]))) < 1e-5f);
    }
    /* Inputs are consumed: a second step needs new ones, unless unfed characters are skipped. */
    EXPECT(tt_session_step(s, NULL, means, NULL, NULL, buffer_len), TT_ERROR_MISSING_INPUT);
    st.skip_unfed = 1;
    EXPECT(tt_session_step(s, &st, means, NULL, NULL, buffer_len), TT_OK);
    st.pd_source = TT_PD_FROM_SAMPLED; /* sampling without a sampled buffer is fine */
    EXPECT(tt_session_set_input(s, c0, bodies, n, 0.0f, obs, 3), TT_OK);
    EXPECT(tt_session_step(s, &st, means, pd, NULL, buffer_len), TT_OK);

    /* ---- save / restore ---- */
    EXPECT(tt_session_character_state_size(NULL, &state_size), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_character_state_size(s, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_character_state_size(s, &state_size), TT_OK);
    state = (unsigned char *)malloc(state_size);
    EXPECT(tt_session_save_character(NULL, c0, state, state_size, &written),
           TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_save_character(s, c0, NULL, state_size, &written),
           TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_save_character(s, c0, state, state_size, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_save_character(s, 3, state, state_size, &written), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_save_character(s, c0, state, 16, &written), TT_ERROR_BUFFER_TOO_SMALL);
    EXPECT(tt_session_save_character(s, c0, state, state_size, &written), TT_OK);
    CHECK(written > 0 && written <= state_size);
    EXPECT(tt_session_restore_character(NULL, c1, state, written), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_restore_character(s, c1, NULL, written), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_restore_character(s, 9, state, written), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_restore_character(s, c1, state, 10), TT_ERROR_INVALID_ARGUMENT);
    EXPECT(tt_session_restore_character(s, c1, state, 0), TT_ERROR_INVALID_ARGUMENT);
    state[0] ^= 0xff;
    EXPECT(tt_session_restore_character(s, c1, state, written), TT_ERROR_INVALID_ARGUMENT);
    state[0] ^= 0xff;
    /* A session whose tasks lack the saved task cannot restore it. */
    EXPECT(tt_session_create(bfm, &so, &s2), TT_OK);
    EXPECT(tt_session_add_character(s2, bodies, n, 5, &c2), TT_OK);
    EXPECT(tt_session_restore_character(s2, c2, state, written), TT_ERROR_INVALID_ARGUMENT);
    EXPECT(tt_session_add_task(s2, e2, &task), TT_OK); /* same task name, another encoder */
    EXPECT(tt_session_restore_character(s2, c2, state, written), TT_OK);
    tt_session_free(s2);
    EXPECT(tt_session_restore_character(s, c1, state, written), TT_OK);
    free(state);

    /* ---- utilities ---- */
    EXPECT(tt_pd_targets(NULL, pd, 3), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_pd_targets(means, NULL, 3), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_pd_targets(NULL, NULL, 0), TT_OK);
    means[0] = 2.0f;
    means[1] = -0.5f;
    EXPECT(tt_pd_targets(means, means, 2), TT_OK); /* in place */
    CHECK(fabsf(means[0] - 3.14159265f) < 1e-6f && fabsf(means[1] + 1.5707963f) < 1e-6f);
    pd[0] = 7.0f;
    means[0] = 0.25f;
    means[1] = (float)NAN; /* refused, and nothing is written */
    EXPECT(tt_pd_targets(means, pd, 2), TT_ERROR_INVALID_ARGUMENT);
    EXPECT_MSG("actions[1]");
    CHECK(pd[0] == 7.0f);
    means[1] = (float)INFINITY;
    EXPECT(tt_pd_targets(means, pd, 2), TT_ERROR_INVALID_ARGUMENT);

    /* ---- a panic inside an entry point: an error code, and the process lives ---- */
    EXPECT(tt_test_force_panic(), TT_ERROR_PANIC);
    EXPECT_MSG("panic");
    EXPECT_MSG("forced panic");
    EXPECT_MSG("(at "); /* where, for the bug report */
    EXPECT(tt_test_force_panic(), TT_ERROR_PANIC);
    EXPECT(tt_bfm_get_info(bfm, &info), TT_OK);
    EXPECT(tt_session_set_input(s, c0, bodies, n, 0.0f, obs, 3), TT_OK);
    /* Character 1 was restored from character 0's state: it now has task `direction`. */
    EXPECT(tt_session_get_task(s, c1, &active), TT_OK);
    CHECK(active == (int32_t)task);
    EXPECT(tt_session_get_task(s, 99, &active), TT_ERROR_OUT_OF_RANGE);
    EXPECT(tt_session_get_task(s, c1, NULL), TT_ERROR_NULL_ARGUMENT);
    EXPECT(tt_session_set_input(s, c1, bodies, n, 0.0f, obs, 3), TT_OK);
    EXPECT(tt_session_step(s, NULL, means, NULL, NULL, buffer_len), TT_OK);

    free(means);
    free(pd);
    free(sampled);
    free(aligned_block);
    tt_session_free(s);
    tt_task_encoder_free(enc);
    tt_task_encoder_free(e2);
    tt_bfm_free(bfm);
    printf("misuse: %d checks, %d failures\n", checks, failures);
    return failures == 0 ? 0 : 1;
}
