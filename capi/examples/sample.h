/* sample.h: reads an observation that capi/examples/sample_to_ppm.rs wrote (observation.txt, PPM frames, PGM
 * masks) and lays it out as an ImitdiffObservation in the policy's camera order. Plain C (and valid C++), shared by
 * the examples and the ABI test; a robot would fill the same structs from its camera drivers instead. */
#ifndef IMITDIFF_SAMPLE_H
#define IMITDIFF_SAMPLE_H

#include "imitdiff.h"

#include <stdio.h>
#include <stdlib.h>
#include <string.h>

enum { SAMPLE_MAX_CAMERAS = 8, SAMPLE_MAX_MASKS = 8, SAMPLE_MAX_STATE = 64 };

typedef struct SampleImage {
  unsigned char *data; /* malloc'ed, rows packed */
  uint32_t width, height;
} SampleImage;

typedef struct SampleCamera {
  char name[64];
  SampleImage frame;
  SampleImage masks[SAMPLE_MAX_MASKS];
  size_t masks_len;
} SampleCamera;

typedef struct Sample {
  float state[SAMPLE_MAX_STATE];
  size_t state_len;
  SampleCamera cameras[SAMPLE_MAX_CAMERAS];
  size_t cameras_len;
} Sample;

/* The ABI structs pointing into a Sample, cameras in the policy's order. */
typedef struct SampleObservation {
  ImitdiffCamera cameras[SAMPLE_MAX_CAMERAS];
  ImitdiffImage masks[SAMPLE_MAX_CAMERAS][SAMPLE_MAX_MASKS];
  ImitdiffObservation obs;
} SampleObservation;

/* A binary PPM (P6, channels 3) or PGM (P5, channels 1) with maxval 255. Returns 0 on success. */
static inline int sample_read_pnm(const char *path, int channels, SampleImage *img) {
  FILE *f = fopen(path, "rb");
  unsigned w = 0, h = 0, maxval = 0;
  char magic[3] = {0};
  size_t n;
  if (!f) {
    fprintf(stderr, "sample: cannot open %s\n", path);
    return 1;
  }
  /* The header is "P6\nW H\n255\n" as sample_to_ppm writes it: exactly one whitespace byte before the pixels. */
  if (fscanf(f, "%2s %u %u %u", magic, &w, &h, &maxval) != 4 || maxval != 255 || fgetc(f) == EOF ||
      strcmp(magic, channels == 3 ? "P6" : "P5") != 0) {
    fprintf(stderr, "sample: %s is not a binary %s with maxval 255\n", path, channels == 3 ? "PPM" : "PGM");
    fclose(f);
    return 1;
  }
  n = (size_t)w * h * (size_t)channels;
  img->data = (unsigned char *)malloc(n ? n : 1);
  img->width = w;
  img->height = h;
  if (!img->data || fread(img->data, 1, n, f) != n) {
    fprintf(stderr, "sample: %s is truncated\n", path);
    fclose(f);
    return 1;
  }
  fclose(f);
  return 0;
}

static inline void sample_free(Sample *s) {
  size_t i, k;
  for (i = 0; i < s->cameras_len; ++i) {
    free(s->cameras[i].frame.data);
    for (k = 0; k < s->cameras[i].masks_len; ++k) free(s->cameras[i].masks[k].data);
  }
  memset(s, 0, sizeof *s);
}

/* Reads DIR/observation.txt and the images it names. Returns 0 on success; on failure prints why. */
static inline int sample_load(const char *dir, Sample *s) {
  char path[4096], word[256];
  FILE *f;
  int rc = 0;
  memset(s, 0, sizeof *s);
  snprintf(path, sizeof path, "%s/observation.txt", dir);
  f = fopen(path, "r");
  if (!f) {
    fprintf(stderr, "sample: cannot open %s (run sample_to_ppm first)\n", path);
    return 1;
  }
  while (rc == 0 && fscanf(f, "%255s", word) == 1) {
    if (strcmp(word, "state") == 0) {
      size_t i;
      if (fscanf(f, "%zu", &s->state_len) != 1 || s->state_len > SAMPLE_MAX_STATE) rc = 1;
      for (i = 0; rc == 0 && i < s->state_len; ++i)
        if (fscanf(f, "%f", &s->state[i]) != 1) rc = 1; /* strtof reads Rust's shortest round-trip text exactly */
    } else if (strcmp(word, "camera") == 0 && s->cameras_len < SAMPLE_MAX_CAMERAS) {
      SampleCamera *c = &s->cameras[s->cameras_len++];
      size_t k;
      if (fscanf(f, "%63s %255s %zu", c->name, word, &c->masks_len) != 3 || c->masks_len > SAMPLE_MAX_MASKS) {
        c->masks_len = 0;
        rc = 1;
        break;
      }
      snprintf(path, sizeof path, "%s/%s", dir, word);
      rc = sample_read_pnm(path, 3, &c->frame);
      for (k = 0; rc == 0 && k < c->masks_len; ++k) {
        if (fscanf(f, "%255s", word) != 1) {
          rc = 1;
          break;
        }
        snprintf(path, sizeof path, "%s/%s", dir, word);
        rc = sample_read_pnm(path, 1, &c->masks[k]);
      }
    } else {
      rc = 1;
    }
  }
  fclose(f);
  if (rc != 0) {
    fprintf(stderr, "sample: %s/observation.txt is malformed or an image is unreadable\n", dir);
    sample_free(s);
  }
  return rc;
}

/* Points `out` at the sample's images and state, cameras in `policy`'s order. Returns 0, or 1 when the policy
 * names a camera the sample lacks. */
static inline int sample_observation(const Sample *s, const ImitdiffPolicy *policy, SampleObservation *out) {
  size_t n = 0, i, j, k;
  memset(out, 0, sizeof *out);
  if (imitdiff_policy_camera_count(policy, &n) != IMITDIFF_STATUS_OK || n > SAMPLE_MAX_CAMERAS) return 1;
  for (i = 0; i < n; ++i) {
    const char *name = NULL;
    const SampleCamera *c = NULL;
    if (imitdiff_policy_camera_name(policy, i, &name) != IMITDIFF_STATUS_OK) return 1;
    for (j = 0; j < s->cameras_len; ++j)
      if (strcmp(s->cameras[j].name, name) == 0) c = &s->cameras[j];
    if (!c) {
      fprintf(stderr, "sample: no camera `%s` in the sample\n", name);
      return 1;
    }
    out->cameras[i].frame.data = c->frame.data;
    out->cameras[i].frame.width = c->frame.width;
    out->cameras[i].frame.height = c->frame.height;
    out->cameras[i].frame.stride = 0; /* packed */
    for (k = 0; k < c->masks_len; ++k) {
      out->masks[i][k].data = c->masks[k].data;
      out->masks[i][k].width = c->masks[k].width;
      out->masks[i][k].height = c->masks[k].height;
      out->masks[i][k].stride = 0;
    }
    out->cameras[i].masks = out->masks[i];
    out->cameras[i].masks_len = c->masks_len;
    out->cameras[i].mask_image = NULL;
  }
  out->obs.cameras = out->cameras;
  out->obs.cameras_len = n;
  out->obs.state = s->state;
  out->obs.state_len = s->state_len;
  return 0;
}

#endif /* IMITDIFF_SAMPLE_H */
