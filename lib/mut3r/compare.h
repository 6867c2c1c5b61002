// Deviation of one model's outputs from a reference model's on the same frames (for example a
// q8_0 conversion against the f32 one): what `mut3r_edge --compare REF.gguf` prints.
#pragma once

#include <cstddef>
#include <string>

#include "mut3r/mut3r.h"

namespace mut3r {

class OutputComparison {
 public:
  // The outputs of one frame from both models (same input size). Outputs either side did not
  // compute (null) are skipped.
  void add(const FrameOutputs& test, const FrameOutputs& ref);

  // Per map over every frame so far: max|d| / max|ref| and sum|d| / sum|ref|.
  struct MapDeviation {
    double max_abs = 0, max_ref = 0, sum_abs = 0, sum_ref = 0;
    size_t count = 0;       // values compared
    size_t non_finite = 0;  // values where either side is NaN or infinite (not in the sums)
    double max_rel() const { return max_ref > 0 ? max_abs / max_ref : max_abs; }
    double mean_rel() const { return sum_ref > 0 ? sum_abs / sum_ref : sum_abs; }
  };
  enum Map { pts_self, conf_self, pts_other, conf_other, rgb, motion, n_maps };
  static const char* map_name(Map m);  // the FrameOutputs field names ("pts3d_in_self_view")
  const MapDeviation& map(Map m) const { return maps_[m]; }

  // Depth = z of pts3d_in_self_view, over pixels whose reference depth is positive and finite:
  // AbsRel = mean |z - z_ref| / z_ref; delta < 1.25 = share with max(z/z_ref, z_ref/z) < 1.25
  // (a non-positive or non-finite z counts as outside).
  double depth_abs_rel() const { return depth_n_ ? depth_abs_rel_sum_ / double(depth_n_) : 0.0; }
  double depth_delta125() const { return depth_n_ ? double(depth_delta_n_) / double(depth_n_) : 0.0; }

  // Pose: camera centre distance |t - t_ref| and rotation angle between the two orientations
  // (degrees), max and mean over frames; max |c2w - c2w_ref| over the 16 entries.
  double trans_max() const { return trans_max_; }
  double trans_mean() const { return frames_ ? trans_sum_ / frames_ : 0.0; }
  double rot_max_deg() const { return rot_max_; }
  double rot_mean_deg() const { return frames_ ? rot_sum_ / frames_ : 0.0; }
  double c2w_max_abs() const { return c2w_max_; }
  int frames() const { return frames_; }

  // A table of all of the above, one line per quantity.
  std::string report() const;

 private:
  MapDeviation maps_[n_maps];
  double depth_abs_rel_sum_ = 0;
  size_t depth_n_ = 0, depth_delta_n_ = 0;
  double trans_max_ = 0, trans_sum_ = 0, rot_max_ = 0, rot_sum_ = 0, c2w_max_ = 0;
  int frames_ = 0;
};

}  // namespace mut3r
