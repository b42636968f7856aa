// act.cpp: the C++ wrapper (imitdiff.hpp) on the same sample as act.c; prints the chunk as JSON.
//
//   act_cpp POLICY_DIR SAMPLE_DIR [BACKEND [SEED]]     (BACKEND "cpu" by default, SEED 0)
#include "imitdiff.hpp"
#include "sample.h"

#include <cstdio>
#include <iostream>
#include <string>

int main(int argc, char** argv) {
  if (argc < 3) {
    std::cerr << "usage: " << argv[0] << " POLICY_DIR SAMPLE_DIR [BACKEND [SEED]]\n";
    return 2;
  }
  Sample sample;
  if (sample_load(argv[2], &sample) != 0) return 1;
  int rc = 0;
  try {
    imitdiff::Policy policy = imitdiff::Policy::load(argv[1], argc > 3 ? argv[3] : "cpu");
    const std::uint64_t seed = argc > 4 ? std::stoull(argv[4]) : 0;

    // The observation in the policy's camera order, as views of the sample's pixels (nothing is copied here).
    imitdiff::Observation obs;
    for (const std::string& name : policy.cameras()) {
      const SampleCamera* cam = nullptr;
      for (std::size_t i = 0; i < sample.cameras_len; ++i)
        if (name == sample.cameras[i].name) cam = &sample.cameras[i];
      if (!cam) throw std::runtime_error("no camera `" + name + "` in the sample");
      imitdiff::Camera c;
      c.frame = imitdiff::rgb_view(cam->frame.data, cam->frame.width, cam->frame.height);
      for (std::size_t k = 0; k < cam->masks_len; ++k)
        c.masks.push_back(imitdiff::gray_view(cam->masks[k].data, cam->masks[k].width, cam->masks[k].height));
      obs.cameras.push_back(c);
    }
    obs.state = std::span<const float>(sample.state, sample.state_len);

    policy.set_seed(seed);
    const imitdiff::Chunk chunk = policy.act(obs);
    const ImitdiffTimings t = policy.timings();

    std::printf("{\n  \"imitdiff\": \"%s\",\n  \"backend\": \"%s\",\n  \"seed\": %llu,\n", imitdiff::version(),
                policy.backend_name().c_str(), static_cast<unsigned long long>(seed));
    std::printf("  \"chunk_len\": %zu,\n  \"action_dim\": %zu,\n  \"execute\": [%zu, %zu],\n", chunk.info.chunk_len,
                chunk.info.action_dim, chunk.info.execute_start, chunk.info.execute_end);
    std::printf("  \"timings_ms\": {\"segment\": %.3f, \"preprocess\": %.3f, \"perception\": %.3f, "
                "\"action_head\": %.3f},\n",
                t.segment_ms, t.preprocess_ms, t.perception_ms, t.action_head_ms);
    std::printf("  \"actions\": [\n");
    for (std::size_t i = 0; i < chunk.info.chunk_len; ++i) {
      std::printf("    [");
      const std::span<const float> row = chunk.row(i);
      for (std::size_t j = 0; j < row.size(); ++j) std::printf("%s%.9g", j ? ", " : "", row[j]);
      std::printf("]%s\n", i + 1 < chunk.info.chunk_len ? "," : "");
    }
    std::printf("  ]\n}\n");
  } catch (const imitdiff::Error& e) {
    std::cerr << "imitdiff (status " << e.status() << "): " << e.what() << "\n";
    rc = 1;
  } catch (const std::exception& e) {
    std::cerr << "act_cpp: " << e.what() << "\n";
    rc = 1;
  }
  sample_free(&sample);
  return rc;
}
