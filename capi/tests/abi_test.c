/* abi_test.c: the C ABI from C, meant to run under AddressSanitizer (capi/test.sh builds it with
 * -fsanitize=address and runs it with leak detection) and, for the first part, under Valgrind.
 *
 *   abi_test POLICY_DIR SAMPLE_DIR errors      every error path: null pointers, impossible sizes, a wrong camera
 *                                              count, a short output buffer, bad names; strides and mask images
 *   abi_test POLICY_DIR SAMPLE_DIR threads     separate handles on several threads at once, and one shared handle
 *   abi_test POLICY_DIR SAMPLE_DIR segmenter   (a policy with a segmenter) boxes, then tracking, the objects found,
 *                                              and the prompts' error paths
 *   abi_test POLICY_DIR SAMPLE_DIR soak N [MAX_GROWTH_KIB]
 *                                              N acts on one handle; resident memory at act 100 and act N must
 *                                              differ by at most MAX_GROWTH_KIB (default 1024; -1: not checked)
 *
 * The CPU backend throughout, so that no GPU driver is involved (nor its allocations in the leak report). */
#include "imitdiff.h"
#include "sample.h"

#include <math.h>
#include <pthread.h>
#include <stdbool.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static const char *policy_dir, *sample_dir;
static Sample sample;
static float reference[1024]; /* the chunk of a fresh handle's first act with seed 0 */
static size_t chunk_floats;
static int failures;

#define CHECK(cond, ...)                                   \
  do {                                                     \
    if (!(cond)) {                                         \
      fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__); \
      fprintf(stderr, __VA_ARGS__);                        \
      fprintf(stderr, "\n");                               \
      ++failures;                                          \
    }                                                      \
  } while (0)

/* `call` returns `want`, and a failure leaves a non-empty message containing `needle` (NULL: any text). */
#define EXPECT(call, want, needle) expect((call), (want), (needle), #call, __LINE__)

static void expect(ImitdiffStatus got, ImitdiffStatus want, const char *needle, const char *call, int line) {
  const char *msg = imitdiff_last_error();
  if (got != want) {
    fprintf(stderr, "FAIL line %d: %s returned %d, expected %d (last error: %s)\n", line, call, (int)got, (int)want,
            msg);
    ++failures;
  } else if (want != IMITDIFF_STATUS_OK && (msg[0] == 0 || (needle && !strstr(msg, needle)))) {
    fprintf(stderr, "FAIL line %d: %s: message `%s` lacks `%s`\n", line, call, msg, needle ? needle : "");
    ++failures;
  }
}

static ImitdiffPolicy *load(void) {
  ImitdiffPolicy *p = NULL;
  if (imitdiff_policy_load(policy_dir, "cpu", &p) != IMITDIFF_STATUS_OK) {
    fprintf(stderr, "cannot load %s: %s\n", policy_dir, imitdiff_last_error());
    exit(1);
  }
  return p;
}

static float max_diff(const float *a, const float *b, size_t n) {
  float m = 0.0f;
  size_t i;
  for (i = 0; i < n; ++i) m = fmaxf(m, fabsf(a[i] - b[i]));
  return m;
}

/* Acts once with seed 0 after a reset: the reference chunk, whatever happened on the handle before. */
static ImitdiffStatus act_fresh(ImitdiffPolicy *p, const ImitdiffObservation *obs, float *out) {
  ImitdiffStatus s = imitdiff_policy_reset(p);
  if (s == IMITDIFF_STATUS_OK) s = imitdiff_policy_set_seed(p, 0);
  if (s == IMITDIFF_STATUS_OK) s = imitdiff_policy_act(p, obs, out, chunk_floats, NULL);
  return s;
}

static long rss_kib(void) {
  long pages = 0, resident = 0;
  FILE *f = fopen("/proc/self/statm", "r");
  if (!f) return -1;
  if (fscanf(f, "%ld %ld", &pages, &resident) != 2) resident = -1;
  fclose(f);
  return resident * (sysconf(_SC_PAGESIZE) / 1024);
}

static void test_errors(void) {
  ImitdiffPolicy *p = (ImitdiffPolicy *)&sample; /* a non-null sentinel: a failed load must reset it */
  ImitdiffChunkInfo info;
  SampleObservation so, so2;
  ImitdiffObservation obs;
  ImitdiffCamera cams[SAMPLE_MAX_CAMERAS];
  ImitdiffImage masks[SAMPLE_MAX_MASKS], big, mask_images[SAMPLE_MAX_CAMERAS];
  float out[1024], small[4];
  size_t n = 0, i, k;
  const char *name = NULL;
  unsigned char *padded_frames[SAMPLE_MAX_CAMERAS] = {0}, *padded_masks[SAMPLE_MAX_CAMERAS][SAMPLE_MAX_MASKS];
  unsigned char *composed[SAMPLE_MAX_CAMERAS] = {0};
  float state[SAMPLE_MAX_STATE];
  ImitdiffTimings t;

  CHECK(imitdiff_version()[0] != 0, "empty version");

  /* The CPU tier: lowered to scalar and back; unknown and foreign names refused. */
  {
    char detected[16];
    snprintf(detected, sizeof detected, "%s", imitdiff_cpu_tier());
    EXPECT(imitdiff_set_cpu_tier("scalar"), IMITDIFF_STATUS_OK, NULL);
    CHECK(strcmp(imitdiff_cpu_tier(), "scalar") == 0, "tier is %s after setting scalar", imitdiff_cpu_tier());
    EXPECT(imitdiff_set_cpu_tier(detected), IMITDIFF_STATUS_OK, NULL);
    EXPECT(imitdiff_set_cpu_tier("sse9"), IMITDIFF_STATUS_CONFIG, "sse9");
    const char *foreign = strcmp(detected, "neon") == 0 ? "avx2" : "neon";
    EXPECT(imitdiff_set_cpu_tier(foreign), IMITDIFF_STATUS_CONFIG, "does not run");
    EXPECT(imitdiff_set_cpu_tier(NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "name");
    CHECK(strcmp(imitdiff_cpu_tier(), detected) == 0, "a refused tier changed the tier to %s", imitdiff_cpu_tier());
  }

  /* Loading. */
  EXPECT(imitdiff_policy_load("/no/such/policy", "cpu", &p), IMITDIFF_STATUS_POLICY, "config.json");
  CHECK(p == NULL, "a failed load left *out non-null");
  EXPECT(imitdiff_policy_load(NULL, "cpu", &p), IMITDIFF_STATUS_INVALID_ARGUMENT, "dir");
  EXPECT(imitdiff_policy_load(policy_dir, "cpu", NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "out");
  EXPECT(imitdiff_policy_load(policy_dir, "tpu", &p), IMITDIFF_STATUS_CONFIG, "tpu");
  EXPECT(imitdiff_policy_load(sample_dir, "cpu", &p), IMITDIFF_STATUS_POLICY, "config.json");
  imitdiff_policy_free(NULL); /* allowed */

  p = load();
  EXPECT(imitdiff_policy_chunk_info(p, &info), IMITDIFF_STATUS_OK, NULL);
  chunk_floats = info.chunk_len * info.action_dim;
  CHECK(chunk_floats > 0 && chunk_floats <= 1024, "chunk of %zu floats", chunk_floats);
  CHECK(info.execute_start < info.execute_end && info.execute_end <= info.chunk_len, "execute range");

  /* Getters. */
  EXPECT(imitdiff_policy_chunk_info(NULL, &info), IMITDIFF_STATUS_INVALID_ARGUMENT, "policy");
  EXPECT(imitdiff_policy_chunk_info(p, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "out");
  EXPECT(imitdiff_policy_state_dim(p, &n), IMITDIFF_STATUS_OK, NULL);
  CHECK(n == sample.state_len, "state_dim %zu, the sample has %zu", n, sample.state_len);
  EXPECT(imitdiff_policy_camera_count(p, &n), IMITDIFF_STATUS_OK, NULL);
  CHECK(n == 2, "demo policy has %zu cameras", n);
  EXPECT(imitdiff_policy_camera_name(p, 0, &name), IMITDIFF_STATUS_OK, NULL);
  CHECK(name && strcmp(name, "front") == 0, "camera 0 is `%s`", name ? name : "(null)");
  EXPECT(imitdiff_policy_camera_name(p, 2, &name), IMITDIFF_STATUS_INVALID_ARGUMENT, "out of range");
  EXPECT(imitdiff_policy_backend_name(p, &name), IMITDIFF_STATUS_OK, NULL);
  CHECK(strncmp(name, "cpu", 3) == 0, "backend `%s`", name);
  EXPECT(imitdiff_policy_timings(p, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "out");

  /* The reference. */
  CHECK(sample_observation(&sample, p, &so) == 0, "sample");
  EXPECT(imitdiff_policy_act(p, &so.obs, reference, chunk_floats, &info), IMITDIFF_STATUS_OK, NULL);
  for (i = 0; i < chunk_floats; ++i) CHECK(isfinite(reference[i]), "reference[%zu] = %g", i, reference[i]);
  EXPECT(imitdiff_policy_timings(p, &t), IMITDIFF_STATUS_OK, NULL);
  CHECK(t.segment_ms == 0 && t.preprocess_ms >= 0 && t.perception_ms > 0 && t.action_head_ms > 0,
        "timings %g %g %g %g", t.segment_ms, t.preprocess_ms, t.perception_ms, t.action_head_ms);
  EXPECT(act_fresh(p, &so.obs, out), IMITDIFF_STATUS_OK, NULL);
  CHECK(max_diff(out, reference, chunk_floats) == 0.0f, "reset + seed 0 differs by %g",
        max_diff(out, reference, chunk_floats));

  /* Acting: every rejected call below must leave the noise generator as it was. */
  EXPECT(imitdiff_policy_reset(p), IMITDIFF_STATUS_OK, NULL);
  EXPECT(imitdiff_policy_set_seed(p, 0), IMITDIFF_STATUS_OK, NULL);
  EXPECT(imitdiff_policy_act(NULL, &so.obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "policy");
  EXPECT(imitdiff_policy_act(p, NULL, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "obs");
  EXPECT(imitdiff_policy_act(p, &so.obs, NULL, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "out");
  memset(&info, 0, sizeof info);
  EXPECT(imitdiff_policy_act(p, &so.obs, small, 4, &info), IMITDIFF_STATUS_BUFFER_TOO_SMALL, "out_len");
  CHECK(info.chunk_len * info.action_dim == chunk_floats, "BUFFER_TOO_SMALL did not fill the chunk info");

  obs = so.obs;
  obs.cameras_len = 1;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "cameras");
  obs.cameras_len = 3; /* a third camera: copy the first into a larger array */
  memcpy(cams, so.cameras, sizeof cams);
  cams[2] = cams[0];
  obs.cameras = cams;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "cameras");
  obs = so.obs;
  obs.cameras = NULL;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "cameras");
  obs = so.obs;
  obs.state_len = sample.state_len - 1;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "state");
  obs.state_len = sample.state_len;
  obs.state = NULL;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "state");
  memcpy(state, sample.state, sizeof state);
  state[1] = NAN;
  obs.state = state;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "state");

  /* Images: a stride below the row, a null pixel pointer, a size whose bytes overflow, an empty frame, a mask
   * not the frame's size, masks and a mask image together. */
  memcpy(cams, so.cameras, sizeof cams);
  obs = so.obs;
  obs.cameras = cams;
  cams[0].frame.stride = cams[0].frame.width * 3 - 1;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "stride");
  cams[0] = so.cameras[0];
  cams[0].frame.data = NULL;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "data");
  cams[0] = so.cameras[0];
  big = cams[0].frame;
  big.width = 0xffffffffu;
  big.height = 0xffffffffu;
  cams[0].frame = big;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "memory");
  cams[0].frame.width = 0;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "empty");
  cams[0] = so.cameras[0];
  memcpy(masks, so.masks[0], sizeof masks);
  cams[0].masks = masks;
  masks[1].stride = masks[1].width - 1;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "masks[1]");
  masks[1] = so.masks[0][1];
  masks[1].width -= 1; /* still inside the buffer: the runtime finds the size mismatch */
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "frame's size");
  masks[1] = so.masks[0][1];
  cams[0].masks = NULL;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "masks");
  cams[0].masks = masks;
  cams[0].mask_image = &cams[0].frame;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "not both");

  /* None of that moved the noise: the next act is the reference. */
  EXPECT(imitdiff_policy_act(p, &so.obs, out, chunk_floats, NULL), IMITDIFF_STATUS_OK, NULL);
  CHECK(max_diff(out, reference, chunk_floats) == 0.0f, "rejected calls shifted the noise (%g)",
        max_diff(out, reference, chunk_floats));

  /* Samplers: bad names and settings are CONFIG errors and keep the current sampler. */
  EXPECT(imitdiff_policy_set_sampler(p, "bogus", 0, 0.0), IMITDIFF_STATUS_CONFIG, "bogus");
  EXPECT(imitdiff_policy_set_sampler(p, NULL, 0, 0.0), IMITDIFF_STATUS_INVALID_ARGUMENT, "name");
  EXPECT(imitdiff_policy_set_sampler(p, "ctm", 1, 2.0), IMITDIFF_STATUS_CONFIG, "gamma");
  EXPECT(imitdiff_policy_set_sampler(p, "ddim", 4, 0.5), IMITDIFF_STATUS_CONFIG, "gamma");
  EXPECT(imitdiff_policy_set_sampler(p, "ddpm", 1000, 0.0), IMITDIFF_STATUS_CONFIG, "steps");
  EXPECT(act_fresh(p, &so.obs, out), IMITDIFF_STATUS_OK, NULL);
  CHECK(max_diff(out, reference, chunk_floats) == 0.0f, "a rejected sampler changed the chunk");
  EXPECT(imitdiff_policy_set_sampler(p, "edm_heun", 2, 0.0), IMITDIFF_STATUS_OK, NULL); /* the teacher */
  EXPECT(act_fresh(p, &so.obs, out), IMITDIFF_STATUS_OK, NULL);
  CHECK(max_diff(out, reference, chunk_floats) > 0.0f, "the teacher gave the student's chunk");
  EXPECT(imitdiff_policy_set_sampler(p, "ctm", 0, 0.0), IMITDIFF_STATUS_OK, NULL);

  /* Padded rows (stride > width * channels) and a prepared mask image give the packed observation's chunk. */
  CHECK(sample_observation(&sample, p, &so2) == 0, "sample");
  for (i = 0; i < so2.obs.cameras_len; ++i) {
    ImitdiffCamera *c = &so2.cameras[i];
    const uint32_t w = c->frame.width, h = c->frame.height;
    const size_t fs = (size_t)w * 3 + 13, ms = (size_t)w + 7;
    uint32_t y;
    size_t x;
    padded_frames[i] = (unsigned char *)malloc(fs * h);
    composed[i] = (unsigned char *)calloc((size_t)w * h * 3, 1);
    for (y = 0; y < h; ++y) memcpy(padded_frames[i] + y * fs, c->frame.data + (size_t)y * w * 3, (size_t)w * 3);
    for (k = 0; k < c->masks_len; ++k) {
      padded_masks[i][k] = (unsigned char *)malloc(ms * h);
      for (y = 0; y < h; ++y) memcpy(padded_masks[i][k] + y * ms, c->masks[k].data + (size_t)y * w, w);
      /* The demo policy's mask style is masked_frame: the frame's pixels where any object is, black elsewhere. */
      for (x = 0; x < (size_t)w * h; ++x)
        if (c->masks[k].data[x]) memcpy(composed[i] + 3 * x, c->frame.data + 3 * x, 3);
    }
    c->frame.data = padded_frames[i];
    c->frame.stride = fs;
    for (k = 0; k < c->masks_len; ++k) {
      so2.masks[i][k].data = padded_masks[i][k];
      so2.masks[i][k].stride = ms;
    }
    mask_images[i].data = composed[i];
    mask_images[i].width = w;
    mask_images[i].height = h;
    mask_images[i].stride = 0;
  }
  EXPECT(act_fresh(p, &so2.obs, out), IMITDIFF_STATUS_OK, NULL);
  CHECK(max_diff(out, reference, chunk_floats) == 0.0f, "padded strides differ by %g",
        max_diff(out, reference, chunk_floats));
  for (i = 0; i < so2.obs.cameras_len; ++i) {
    so2.cameras[i].masks = NULL;
    so2.cameras[i].masks_len = 0;
    so2.cameras[i].mask_image = &mask_images[i];
  }
  EXPECT(act_fresh(p, &so2.obs, out), IMITDIFF_STATUS_OK, NULL);
  CHECK(max_diff(out, reference, chunk_floats) == 0.0f, "the mask image differs by %g",
        max_diff(out, reference, chunk_floats));
  for (i = 0; i < so2.obs.cameras_len; ++i) {
    free(padded_frames[i]);
    free(composed[i]);
    for (k = 0; k < so.cameras[i].masks_len; ++k) free(padded_masks[i][k]);
  }
  imitdiff_policy_free(p);
}

/* threads: each worker acts on its own handle (or the shared one) and checks its chunks and its own errors. */
typedef struct Worker {
  ImitdiffPolicy *shared; /* NULL: load an own handle */
  int id, steps, bad;
} Worker;

static void *worker_main(void *arg) {
  Worker *w = (Worker *)arg;
  ImitdiffPolicy *p = w->shared ? w->shared : load();
  SampleObservation so;
  float out[1024];
  char mine[64];
  int k;
  if (sample_observation(&sample, p, &so) != 0) w->bad++;
  for (k = 0; k < w->steps; ++k) {
    if (w->shared) {
      /* Calls on a shared handle take turns; the noise interleaves, so the chunk is only checked to be finite. */
      size_t i;
      if (imitdiff_policy_act(p, &so.obs, out, chunk_floats, NULL) != IMITDIFF_STATUS_OK) w->bad++;
      for (i = 0; i < chunk_floats; ++i)
        if (!isfinite(out[i])) w->bad++;
    } else if (act_fresh(p, &so.obs, out) != IMITDIFF_STATUS_OK || max_diff(out, reference, chunk_floats) != 0.0f) {
      w->bad++;
    }
    /* This thread's error message is its own, whatever the other threads fail with meanwhile. */
    snprintf(mine, sizeof mine, "/no/such/policy-%d", w->id);
    {
      ImitdiffPolicy *none = NULL;
      if (imitdiff_policy_load(mine, "cpu", &none) != IMITDIFF_STATUS_POLICY) w->bad++;
    }
    usleep(1000);
    if (!strstr(imitdiff_last_error(), mine)) w->bad++;
  }
  if (!w->shared) imitdiff_policy_free(p);
  return NULL;
}

static void test_threads(void) {
  enum { OWN = 3, SHARED = 2 };
  pthread_t threads[OWN + SHARED];
  Worker workers[OWN + SHARED];
  ImitdiffPolicy *shared = load();
  int i;
  for (i = 0; i < OWN + SHARED; ++i) {
    workers[i].shared = i < OWN ? NULL : shared;
    workers[i].id = i;
    workers[i].steps = 10;
    workers[i].bad = 0;
    CHECK(pthread_create(&threads[i], NULL, worker_main, &workers[i]) == 0, "pthread_create");
  }
  for (i = 0; i < OWN + SHARED; ++i) {
    pthread_join(threads[i], NULL);
    CHECK(workers[i].bad == 0, "thread %d (%s handle): %d bad steps", i, i < OWN ? "own" : "shared",
          workers[i].bad);
  }
  imitdiff_policy_free(shared);
}

/* The bounding box (x0, y0, x1, y1, exclusive ends) of a packed 8-bit mask; 0 if the mask is empty. */
static int bounding_box(const ImitdiffImage *m, float *box) {
  uint32_t x, y, x0 = m->width, y0 = m->height, x1 = 0, y1 = 0;
  for (y = 0; y < m->height; ++y)
    for (x = 0; x < m->width; ++x)
      if (m->data[(size_t)y * m->width + x]) {
        x0 = x < x0 ? x : x0, y0 = y < y0 ? y : y0, x1 = x + 1 > x1 ? x + 1 : x1, y1 = y + 1 > y1 ? y + 1 : y1;
      }
  box[0] = (float)x0, box[1] = (float)y0, box[2] = (float)x1, box[3] = (float)y1;
  return x1 > 0;
}

static void test_segmenter(void) {
  ImitdiffPolicy *p = load();
  SampleObservation so;
  ImitdiffObservation obs;
  ImitdiffCamera cams[SAMPLE_MAX_CAMERAS];
  ImitdiffObject info;
  ImitdiffTimings t;
  float out[1024], boxes[4 * SAMPLE_MAX_MASKS], points[2 * SAMPLE_MAX_MASKS];
  unsigned char *mask, tiny[4];
  size_t n = 99, k, i, objects = 0, wrong = 0;
  bool has = false;
  CHECK(sample_observation(&sample, p, &so) == 0, "sample");
  EXPECT(imitdiff_policy_has_segmenter(p, &has), IMITDIFF_STATUS_OK, NULL);
  if (!has) {
    CHECK(0, "%s has no segmenter", policy_dir);
    imitdiff_policy_free(p);
    return;
  }
  EXPECT(imitdiff_policy_object_count(p, 0, &n), IMITDIFF_STATUS_OK, NULL);
  CHECK(n == 0, "%zu objects before the first act", n);
  obs = so.obs;
  memcpy(cams, so.obs.cameras, so.obs.cameras_len * sizeof *cams);
  obs.cameras = cams;

  /* Camera 0 gives the boxes of its masks instead of the masks. */
  for (k = 0; k < cams[0].masks_len; ++k) objects += bounding_box(&cams[0].masks[k], boxes + 4 * objects);
  CHECK(objects > 0, "the sample's camera 0 shows no object");
  cams[0].masks = NULL, cams[0].masks_len = 0, cams[0].boxes = boxes, cams[0].boxes_len = objects;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_OK, NULL);
  EXPECT(imitdiff_policy_object_count(p, 0, &n), IMITDIFF_STATUS_OK, NULL);
  CHECK(n == objects, "camera 0: %zu objects for %zu boxes", n, objects);
  EXPECT(imitdiff_policy_object_count(p, 1, &n), IMITDIFF_STATUS_OK, NULL);
  CHECK(n == 0, "camera 1 was given masks, yet %zu objects", n);
  EXPECT(imitdiff_policy_timings(p, &t), IMITDIFF_STATUS_OK, NULL);
  CHECK(t.segment_ms > 0, "segmenting camera 0 took %g ms", t.segment_ms);
  for (k = 0; k < objects; ++k) {
    EXPECT(imitdiff_policy_object(p, 0, k, &info, NULL, 0), IMITDIFF_STATUS_OK, NULL);
    CHECK(info.width == cams[0].frame.width && info.height == cams[0].frame.height, "object %zu: mask %ux%u", k,
          info.width, info.height);
    CHECK(memcmp(info.prompt, boxes + 4 * k, sizeof info.prompt) == 0 && info.prompt_len == 4,
          "object %zu: not prompted with its box", k);
    CHECK(info.status != IMITDIFF_TRACK_STATUS_LOST, "object %zu lost at the first step", k);
    mask = (unsigned char *)malloc((size_t)info.width * info.height);
    EXPECT(imitdiff_policy_object(p, 0, k, &info, mask, (size_t)info.width * info.height), IMITDIFF_STATUS_OK, NULL);
    for (i = 0; i < (size_t)info.width * info.height; ++i) wrong += mask[i] != 0 && mask[i] != 255;
    free(mask);
  }
  CHECK(wrong == 0, "%zu mask bytes neither 0 nor 255", wrong);
  memset(&info, 0, sizeof info);
  EXPECT(imitdiff_policy_object(p, 0, 0, &info, tiny, sizeof tiny), IMITDIFF_STATUS_BUFFER_TOO_SMALL, "mask_len");
  CHECK(info.width == cams[0].frame.width, "a short mask buffer left the info unfilled");
  EXPECT(imitdiff_policy_object(p, 0, objects, &info, NULL, 0), IMITDIFF_STATUS_INVALID_ARGUMENT, "index");
  EXPECT(imitdiff_policy_object(p, 9, 0, &info, NULL, 0), IMITDIFF_STATUS_INVALID_ARGUMENT, "camera");
  EXPECT(imitdiff_policy_object(p, 0, 0, NULL, NULL, 0), IMITDIFF_STATUS_INVALID_ARGUMENT, "info");
  EXPECT(imitdiff_policy_object_count(p, 9, &n), IMITDIFF_STATUS_INVALID_ARGUMENT, "camera");

  /* Later steps track. */
  cams[0].boxes = NULL, cams[0].boxes_len = 0, cams[0].track = true;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_OK, NULL);
  EXPECT(imitdiff_policy_object_count(p, 0, &n), IMITDIFF_STATUS_OK, NULL);
  CHECK(n == objects, "camera 0 tracked %zu objects of %zu", n, objects);

  /* A new episode from one point per object (its box's centre) instead of boxes. */
  for (k = 0; k < objects; ++k) {
    points[2 * k] = floorf((boxes[4 * k] + boxes[4 * k + 2]) / 2);
    points[2 * k + 1] = floorf((boxes[4 * k + 1] + boxes[4 * k + 3]) / 2);
  }
  cams[0].track = false, cams[0].points = points, cams[0].points_len = objects;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_OK, NULL);
  for (k = 0; k < objects; ++k) {
    EXPECT(imitdiff_policy_object(p, 0, k, &info, NULL, 0), IMITDIFF_STATUS_OK, NULL);
    CHECK(info.prompt_len == 2 && info.prompt[0] == points[2 * k] && info.prompt[1] == points[2 * k + 1] &&
              info.prompt[2] == 0.0f && info.prompt[3] == 0.0f,
          "object %zu: not prompted with its point", k);
  }
  cams[0].boxes = boxes, cams[0].boxes_len = objects;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "boxes or points");
  cams[0].boxes = NULL, cams[0].boxes_len = 0, points[1] = -1.0f;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "prompts[0]");
  cams[0].points = NULL, cams[0].points_len = 0, cams[0].track = true;

  /* Prompts that cannot be right. */
  cams[0].masks = so.obs.cameras[0].masks, cams[0].masks_len = so.obs.cameras[0].masks_len;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "only one");
  cams[0].masks = NULL, cams[0].masks_len = 0, cams[0].boxes = boxes, cams[0].boxes_len = objects;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "not both");
  cams[0].track = false, cams[0].boxes = NULL;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INVALID_ARGUMENT, "boxes");
  cams[0].boxes = boxes, boxes[0] = boxes[2] + 1.0f; /* x0 > x1 */
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "prompts[0]");
  boxes[0] = NAN;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "prompts[0]");
  boxes[0] = -5.0f; /* outside the frame */
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "outside");
  EXPECT(imitdiff_policy_reset(p), IMITDIFF_STATUS_OK, NULL);
  cams[0].boxes = NULL, cams[0].boxes_len = 0, cams[0].track = true;
  EXPECT(imitdiff_policy_act(p, &obs, out, chunk_floats, NULL), IMITDIFF_STATUS_INPUT, "nothing is tracked");
  imitdiff_policy_free(p);
}

static void test_soak(long n, long max_growth_kib) {
  ImitdiffPolicy *p = load();
  SampleObservation so;
  float out[1024];
  long k, rss100 = 0, rss_end;
  CHECK(sample_observation(&sample, p, &so) == 0, "sample");
  for (k = 1; k <= n; ++k) {
    if (imitdiff_policy_act(p, &so.obs, out, chunk_floats, NULL) != IMITDIFF_STATUS_OK) {
      CHECK(0, "act %ld: %s", k, imitdiff_last_error());
      break;
    }
    if (k == 100) rss100 = rss_kib();
  }
  rss_end = rss_kib();
  printf("soak: %ld acts, resident %ld KiB at act 100, %ld KiB at act %ld (%+ld KiB)\n", n, rss100, rss_end, n,
         rss_end - rss100);
  CHECK(n < 100 || max_growth_kib < 0 || rss_end - rss100 <= max_growth_kib, "resident memory grew by %ld KiB (> %ld)",
        rss_end - rss100, max_growth_kib);
  imitdiff_policy_free(p);
}

int main(int argc, char **argv) {
  ImitdiffPolicy *p;
  SampleObservation so;
  if (argc < 4) {
    fprintf(stderr, "usage: %s POLICY_DIR SAMPLE_DIR errors|threads|segmenter|soak N [MAX_GROWTH_KIB]\n", argv[0]);
    return 2;
  }
  policy_dir = argv[1];
  sample_dir = argv[2];
  if (sample_load(sample_dir, &sample) != 0) return 1;

  /* The reference chunk, from a fresh handle. */
  p = load();
  {
    ImitdiffChunkInfo info;
    imitdiff_policy_chunk_info(p, &info);
    chunk_floats = info.chunk_len * info.action_dim;
  }
  if (chunk_floats > 1024 || sample_observation(&sample, p, &so) != 0 ||
      imitdiff_policy_act(p, &so.obs, reference, chunk_floats, NULL) != IMITDIFF_STATUS_OK) {
    fprintf(stderr, "reference act failed: %s\n", imitdiff_last_error());
    return 1;
  }
  imitdiff_policy_free(p);

  if (strcmp(argv[3], "errors") == 0) test_errors();
  else if (strcmp(argv[3], "threads") == 0) test_threads();
  else if (strcmp(argv[3], "segmenter") == 0) test_segmenter();
  else if (strcmp(argv[3], "soak") == 0 && argc > 4) test_soak(atol(argv[4]), argc > 5 ? atol(argv[5]) : 1024);
  else {
    fprintf(stderr, "unknown test `%s`\n", argv[3]);
    return 2;
  }
  sample_free(&sample);
  printf("abi_test %s: %s\n", argv[3], failures ? "FAILED" : "ok");
  return failures ? 1 : 0;
}
