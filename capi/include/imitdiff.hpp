// imitdiff.hpp: a header-only C++17/20 wrapper of the imitdiff C ABI (imitdiff.h).
//
//   imitdiff::Policy policy = imitdiff::Policy::load("weights/demo", "cpu");
//   imitdiff::Observation obs;
//   obs.cameras.push_back({imitdiff::rgb_view(front.data(), 128, 128), {imitdiff::gray_view(button.data(), 128, 128)}});
//   obs.cameras.push_back({imitdiff::rgb_view(wrist.data(), 128, 128), {}});
//   obs.state = state;                                  // std::span<const float>
//   imitdiff::Chunk chunk = policy.act(obs);            // chunk.row(i) is a std::span<const float>
//
// Every failure throws imitdiff::Error, carrying the status and the runtime's message. The RAII Policy frees its
// handle; it moves but does not copy. Thread safety is the C ABI's (see imitdiff.h): a Policy may be shared between
// threads, its calls take turns; separate Policy objects run in parallel. std::span needs C++20; with C++17 the
// act(obs, out) overload takes a pointer and a length instead.
#ifndef IMITDIFF_HPP
#define IMITDIFF_HPP

#include "imitdiff.h"

#include <array>
#include <cstddef>
#include <cstdint>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>
#if __cplusplus >= 202002L
#include <span>
#endif

namespace imitdiff {

/// A failed call: the C status and the runtime's message (what()).
class Error : public std::runtime_error {
 public:
  Error(ImitdiffStatus status, const std::string& message) : std::runtime_error(message), status_(status) {}
  ImitdiffStatus status() const noexcept { return status_; }

 private:
  ImitdiffStatus status_;
};

/// Throws the thread's last error when `status` is not OK.
inline void check(ImitdiffStatus status) {
  if (status != IMITDIFF_STATUS_OK) throw Error(status, imitdiff_last_error());
}

inline const char* version() noexcept { return imitdiff_version(); }
/// The CPU backend's SIMD tier ("avx512", "avx2", "neon", "scalar"); set_cpu_tier forces a lower one process-wide.
inline std::string cpu_tier() { return imitdiff_cpu_tier(); }
inline void set_cpu_tier(const std::string& name) { check(imitdiff_set_cpu_tier(name.c_str())); }

/// Views of caller memory (not copied until act): an RGB8 frame or mask image, an 8-bit mask plane.
/// stride 0 = rows packed (width * 3, or width).
inline ImitdiffImage rgb_view(const std::uint8_t* data, std::uint32_t width, std::uint32_t height,
                              std::size_t stride = 0) noexcept {
  return ImitdiffImage{data, width, height, stride};
}
inline ImitdiffImage gray_view(const std::uint8_t* data, std::uint32_t width, std::uint32_t height,
                               std::size_t stride = 0) noexcept {
  return ImitdiffImage{data, width, height, stride};
}

/// One camera: the frame and one of per-object masks, a prepared mask image (mask_image.data != nullptr), or, for
/// a policy with a segmenter, the first step's boxes ({x0, y0, x1, y1} per object) or points ({x, y} per object)
/// and then track = true.
struct Camera {
  ImitdiffImage frame{};
  std::vector<ImitdiffImage> masks;
  ImitdiffImage mask_image{};
  std::vector<std::array<float, 4>> boxes;
  std::vector<std::array<float, 2>> points;
  bool track = false;
};

/// One object the segmenter found at the last act: its status, IoU prediction, prompt and mask (width * height
/// bytes, 255 = object).
struct Object {
  ImitdiffObject info{};
  std::vector<std::uint8_t> mask;
};

/// One observation: cameras in the policy's order (Policy::cameras()), the state (state_dim floats).
struct Observation {
  std::vector<Camera> cameras;
#if __cplusplus >= 202002L
  std::span<const float> state;
#else
  const float* state_data = nullptr;
  std::size_t state_size = 0;
#endif
};

/// A chunk in its own memory: [chunk_len][action_dim], rows execute_start .. execute_end to execute.
struct Chunk {
  std::vector<float> actions;
  ImitdiffChunkInfo info{};
#if __cplusplus >= 202002L
  std::span<const float> row(std::size_t i) const {
    if (i >= info.chunk_len) throw std::out_of_range("imitdiff::Chunk::row: index out of range");
    return std::span<const float>(actions).subspan(i * info.action_dim, info.action_dim);
  }
#endif
  const float* row_data(std::size_t i) const { return actions.data() + i * info.action_dim; }
};

class Policy {
 public:
  /// backend: "auto", "cpu", "gpu" or "gpu:NAME".
  static Policy load(const std::string& dir, const std::string& backend = "auto") {
    ImitdiffPolicy* handle = nullptr;
    check(imitdiff_policy_load(dir.c_str(), backend.c_str(), &handle));
    return Policy(handle);
  }

  Policy(Policy&& other) noexcept : handle_(std::exchange(other.handle_, nullptr)) {}
  Policy& operator=(Policy&& other) noexcept {
    if (this != &other) {
      imitdiff_policy_free(handle_);
      handle_ = std::exchange(other.handle_, nullptr);
    }
    return *this;
  }
  Policy(const Policy&) = delete;
  Policy& operator=(const Policy&) = delete;
  ~Policy() { imitdiff_policy_free(handle_); }

  ImitdiffChunkInfo chunk_info() const {
    ImitdiffChunkInfo info{};
    check(imitdiff_policy_chunk_info(handle_, &info));
    return info;
  }
  std::size_t state_dim() const {
    std::size_t n = 0;
    check(imitdiff_policy_state_dim(handle_, &n));
    return n;
  }
  std::vector<std::string> cameras() const {
    std::size_t n = 0;
    check(imitdiff_policy_camera_count(handle_, &n));
    std::vector<std::string> names;
    for (std::size_t i = 0; i < n; ++i) {
      const char* name = nullptr;
      check(imitdiff_policy_camera_name(handle_, i, &name));
      names.emplace_back(name);
    }
    return names;
  }
  std::string backend_name() const {
    const char* name = nullptr;
    check(imitdiff_policy_backend_name(handle_, &name));
    return name;
  }

  /// One control step into the caller's buffer (no allocation for the output: a control loop's choice).
  ImitdiffChunkInfo act(const Observation& obs, float* out, std::size_t out_len) {
    std::vector<ImitdiffCamera> cams;
    cams.reserve(obs.cameras.size());
    for (const Camera& c : obs.cameras) {
      cams.push_back(ImitdiffCamera{c.frame, c.masks.data(), c.masks.size(),
                                    c.mask_image.data != nullptr ? &c.mask_image : nullptr,
                                    c.boxes.empty() ? nullptr : c.boxes.front().data(), c.boxes.size(),
                                    c.points.empty() ? nullptr : c.points.front().data(), c.points.size(), c.track});
    }
#if __cplusplus >= 202002L
    ImitdiffObservation o{cams.data(), cams.size(), obs.state.data(), obs.state.size()};
#else
    ImitdiffObservation o{cams.data(), cams.size(), obs.state_data, obs.state_size};
#endif
    ImitdiffChunkInfo info{};
    check(imitdiff_policy_act(handle_, &o, out, out_len, &info));
    return info;
  }
#if __cplusplus >= 202002L
  ImitdiffChunkInfo act(const Observation& obs, std::span<float> out) { return act(obs, out.data(), out.size()); }
#endif
  /// One control step into a new Chunk.
  Chunk act(const Observation& obs) {
    Chunk chunk;
    chunk.info = chunk_info();
    chunk.actions.resize(chunk.info.chunk_len * chunk.info.action_dim);
    act(obs, chunk.actions.data(), chunk.actions.size());
    return chunk;
  }

  /// "ctm" (gamma in [0, 1]), "edm_heun", "edm_euler", "ddpm", "ddim"; steps 0 = the sampler's default.
  void set_sampler(const std::string& name, std::size_t steps = 0, double gamma = 0.0) {
    check(imitdiff_policy_set_sampler(handle_, name.c_str(), steps, gamma));
  }
  void set_seed(std::uint64_t seed) { check(imitdiff_policy_set_seed(handle_, seed)); }
  bool has_segmenter() const {
    bool has = false;
    check(imitdiff_policy_has_segmenter(handle_, &has));
    return has;
  }
  /// The objects the segmenter found in camera `camera` at the last act (none for a camera given masks).
  std::vector<Object> objects(std::size_t camera) const {
    std::size_t n = 0;
    check(imitdiff_policy_object_count(handle_, camera, &n));
    std::vector<Object> found(n);
    for (std::size_t i = 0; i < n; ++i) {
      check(imitdiff_policy_object(handle_, camera, i, &found[i].info, nullptr, 0));
      found[i].mask.resize(std::size_t(found[i].info.width) * found[i].info.height);
      check(imitdiff_policy_object(handle_, camera, i, &found[i].info, found[i].mask.data(), found[i].mask.size()));
    }
    return found;
  }
  void reset() { check(imitdiff_policy_reset(handle_)); }
  ImitdiffTimings timings() const {
    ImitdiffTimings t{};
    check(imitdiff_policy_timings(handle_, &t));
    return t;
  }

  /// The C handle, for calls this wrapper lacks; still owned by this object.
  ImitdiffPolicy* get() const noexcept { return handle_; }

 private:
  explicit Policy(ImitdiffPolicy* handle) : handle_(handle) {}
  ImitdiffPolicy* handle_;
};

}  // namespace imitdiff

#endif  // IMITDIFF_HPP
