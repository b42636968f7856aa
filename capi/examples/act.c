/* act.c: loads a policy, acts once on a sample observation and prints the chunk as JSON.
 *
 *   act POLICY_DIR SAMPLE_DIR [BACKEND [SEED]]     (BACKEND "cpu" by default, SEED 0)
 *
 * SAMPLE_DIR holds what sample_to_ppm wrote. The output's "actions" equal those of
 * `imitdiff run --obs OBSERVATION.json --backend cpu --seed SEED`, which CI checks. */
#include "imitdiff.h"
#include "sample.h"

#include <stdio.h>
#include <stdlib.h>

int main(int argc, char **argv) {
  const char *backend = argc > 3 ? argv[3] : "cpu";
  unsigned long long seed = argc > 4 ? strtoull(argv[4], NULL, 10) : 0;
  ImitdiffPolicy *policy = NULL;
  ImitdiffChunkInfo info;
  Sample sample;
  SampleObservation obs; /* points into `sample` and into itself: not to be copied */
  float *actions = NULL;
  const char *backend_name = "";
  size_t i, j;
  int rc = 1;

  if (argc < 3) {
    fprintf(stderr, "usage: %s POLICY_DIR SAMPLE_DIR [BACKEND [SEED]]\n", argv[0]);
    return 2;
  }
  if (sample_load(argv[2], &sample) != 0) return 1;
  if (imitdiff_policy_load(argv[1], backend, &policy) != IMITDIFF_STATUS_OK) {
    fprintf(stderr, "imitdiff: %s\n", imitdiff_last_error());
    goto done;
  }
  /* Size the output buffer from the policy, then act into it. */
  if (imitdiff_policy_chunk_info(policy, &info) != IMITDIFF_STATUS_OK) goto fail;
  actions = (float *)malloc(info.chunk_len * info.action_dim * sizeof(float));
  if (!actions || sample_observation(&sample, policy, &obs) != 0) goto done;
  if (imitdiff_policy_set_seed(policy, seed) != IMITDIFF_STATUS_OK) goto fail;
  if (imitdiff_policy_act(policy, &obs.obs, actions, info.chunk_len * info.action_dim, &info) != IMITDIFF_STATUS_OK)
    goto fail;
  if (imitdiff_policy_backend_name(policy, &backend_name) != IMITDIFF_STATUS_OK) goto fail;

  printf("{\n  \"imitdiff\": \"%s\",\n  \"backend\": \"%s\",\n  \"seed\": %llu,\n", imitdiff_version(),
         backend_name, seed);
  printf("  \"chunk_len\": %zu,\n  \"action_dim\": %zu,\n  \"execute\": [%zu, %zu],\n  \"actions\": [\n",
         info.chunk_len, info.action_dim, info.execute_start, info.execute_end);
  for (i = 0; i < info.chunk_len; ++i) {
    printf("    [");
    for (j = 0; j < info.action_dim; ++j) printf("%s%.9g", j ? ", " : "", actions[i * info.action_dim + j]);
    printf("]%s\n", i + 1 < info.chunk_len ? "," : "");
  }
  printf("  ]\n}\n");
  rc = 0;
  goto done;

fail:
  fprintf(stderr, "imitdiff: %s\n", imitdiff_last_error());
done:
  free(actions);
  imitdiff_policy_free(policy);
  sample_free(&sample);
  return rc;
}
