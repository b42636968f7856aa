// control_loop.cpp: the policy in a fixed-rate control loop, as a robot controller would call it. A worker thread
// wakes every period (std::this_thread::sleep_until on an absolute schedule, so lateness does not accumulate),
// acts on the observation, and records the step's latency; a step that ends after its period is a missed deadline.
// The main thread waits for the iterations or Ctrl-C, then stops the worker through an atomic flag and joins it.
//
//   control_loop POLICY_DIR SAMPLE_DIR [--iterations N] [--rate HZ] [--backend cpu|auto|gpu|gpu:NAME]
//
// Here every step sees the same sample observation; a robot would copy its latest camera frames and state in
// under a mutex at the start of each period.
#include "imitdiff.hpp"
#include "sample.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <csignal>
#include <cstdlib>
#include <cstdio>
#include <iostream>
#include <string>
#include <thread>
#include <vector>

namespace {

std::atomic<bool> stop{false};  // set by Ctrl-C or when the iterations are done; the worker checks it each period

void on_signal(int) { stop.store(true); }  // a lock-free atomic store is async-signal-safe

struct Options {
  std::string policy, sample, backend = "cpu";
  long iterations = 100;
  double rate_hz = 10.0;
};

double percentile(std::vector<double> v, double p) {
  if (v.empty()) return 0.0;
  std::sort(v.begin(), v.end());
  // Nearest rank: the smallest value with at least p of the samples at or below it.
  std::size_t rank = static_cast<std::size_t>(p / 100.0 * static_cast<double>(v.size()) + 0.999999);
  return v[std::min(v.size(), std::max<std::size_t>(rank, 1)) - 1];
}

}  // namespace

int main(int argc, char** argv) {
  Options opt;
  std::vector<std::string> positional;
  bool bad = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    const bool has_value = i + 1 < argc;
    if (a == "--iterations" && has_value) opt.iterations = std::atol(argv[++i]);
    else if (a == "--rate" && has_value) opt.rate_hz = std::atof(argv[++i]);
    else if (a == "--backend" && has_value) opt.backend = argv[++i];
    else if (a.rfind("--", 0) == 0) bad = true;
    else positional.push_back(a);
  }
  if (bad || positional.size() != 2 || opt.iterations < 1 || !(opt.rate_hz > 0.0)) {
    std::cerr << "usage: " << argv[0]
              << " POLICY_DIR SAMPLE_DIR [--iterations N (100)] [--rate HZ (10)] [--backend B (cpu)]\n";
    return 2;
  }
  opt.policy = positional[0];
  opt.sample = positional[1];

  Sample sample;
  if (sample_load(opt.sample.c_str(), &sample) != 0) return 1;
  int rc = 0;
  try {
    imitdiff::Policy policy = imitdiff::Policy::load(opt.policy, opt.backend);
    SampleObservation obs;  // the C structs, reused every step (points into `sample`)
    if (sample_observation(&sample, policy.get(), &obs) != 0) throw std::runtime_error("sample does not fit");
    const ImitdiffChunkInfo info = policy.chunk_info();
    std::vector<float> actions(info.chunk_len * info.action_dim);  // allocated once, outside the loop

    using clock = std::chrono::steady_clock;
    const auto period = std::chrono::duration_cast<clock::duration>(std::chrono::duration<double>(1.0 / opt.rate_hz));
    std::vector<double> latency_ms;
    latency_ms.reserve(static_cast<std::size_t>(opt.iterations));
    long missed = 0;
    double max_wake_late_ms = 0.0;
    std::string error;  // the worker's exception, reported by the main thread

    std::signal(SIGINT, on_signal);
    std::signal(SIGTERM, on_signal);
    std::thread worker([&] {
      try {
        auto deadline = clock::now();
        for (long k = 0; k < opt.iterations && !stop.load(); ++k) {
          const auto start = deadline;  // when this period begins
          deadline += period;
          std::this_thread::sleep_until(start);
          const auto woke = clock::now();
          max_wake_late_ms = std::max(max_wake_late_ms, std::chrono::duration<double, std::milli>(woke - start).count());
          ImitdiffStatus s = imitdiff_policy_act(policy.get(), &obs.obs, actions.data(), actions.size(), nullptr);
          imitdiff::check(s);
          const auto done = clock::now();
          latency_ms.push_back(std::chrono::duration<double, std::milli>(done - woke).count());
          // The chunk's rows info.execute_start .. execute_end would go to the robot here.
          if (done > deadline) {
            ++missed;
            // Skip the periods already over instead of running late ones back to back.
            while (deadline < done) deadline += period;
          }
        }
      } catch (const std::exception& e) {
        error = e.what();
      }
      stop.store(true);
    });
    // The main thread is free meanwhile (a ROS executor, a UI); here it only waits for the stop flag.
    while (!stop.load()) std::this_thread::sleep_for(std::chrono::milliseconds(10));
    worker.join();
    if (!error.empty()) throw std::runtime_error(error);

    std::printf("control loop: %zu steps at %.1f Hz on %s, %ld missed deadlines (period %.1f ms)\n",
                latency_ms.size(), opt.rate_hz, policy.backend_name().c_str(), missed, 1e3 / opt.rate_hz);
    std::printf("latency ms: p50 %.2f  p90 %.2f  p99 %.2f  max %.2f   (wake-up late by at most %.2f ms)\n",
                percentile(latency_ms, 50), percentile(latency_ms, 90), percentile(latency_ms, 99),
                percentile(latency_ms, 100), max_wake_late_ms);
  } catch (const std::exception& e) {
    std::cerr << "control_loop: " << e.what() << "\n";
    rc = 1;
  }
  sample_free(&sample);
  return rc;
}
