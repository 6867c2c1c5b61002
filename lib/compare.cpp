// OutputComparison: see mut3r/compare.h.
#include "mut3r/compare.h"

#include <algorithm>
#include <cmath>
#include <cstdio>

namespace mut3r {

namespace {

void accumulate(OutputComparison::MapDeviation* d, const float* a, const float* r, size_t n) {
  for (size_t i = 0; i < n; i++) {
    if (!std::isfinite(a[i]) || !std::isfinite(r[i])) {
      d->non_finite++;
      continue;
    }
    const double e = std::fabs(double(a[i]) - double(r[i])), m = std::fabs(double(r[i]));
    d->max_abs = std::max(d->max_abs, e);
    d->max_ref = std::max(d->max_ref, m);
    d->sum_abs += e;
    d->sum_ref += m;
    d->count++;
  }
}

// Angle between two unit quaternions (w, x, y, z), in degrees; q and -q are the same rotation.
double rotation_angle_deg(const float* qa, const float* qb) {
  double na = 0, nb = 0, dot = 0;
  for (int i = 0; i < 4; i++) {
    na += double(qa[i]) * qa[i];
    nb += double(qb[i]) * qb[i];
    dot += double(qa[i]) * qb[i];
  }
  if (!(na > 0) || !(nb > 0)) return 180.0;
  const double c = std::min(1.0, std::fabs(dot) / std::sqrt(na * nb));
  return 2.0 * std::acos(c) * 180.0 / M_PI;
}

}  // namespace

const char* OutputComparison::map_name(Map m) {
  switch (m) {
    case pts_self: return "pts3d_in_self_view";
    case conf_self: return "conf_self";
    case pts_other: return "pts3d_in_other_view";
    case conf_other: return "conf";
    case rgb: return "rgb";
    case motion: return "motion";
    case n_maps: break;
  }
  return "?";
}

void OutputComparison::add(const FrameOutputs& a, const FrameOutputs& r) {
  if (a.width != r.width || a.height != r.height) return;
  const size_t HW = size_t(a.width) * size_t(a.height), G = size_t(a.grid_w) * size_t(a.grid_h);
  const float* pa[n_maps] = {a.pts3d_in_self_view, a.conf_self, a.pts3d_in_other_view, a.conf, a.rgb,
                             a.gated && r.gated ? a.motion : nullptr};
  const float* pr[n_maps] = {r.pts3d_in_self_view, r.conf_self, r.pts3d_in_other_view, r.conf, r.rgb,
                             a.gated && r.gated ? r.motion : nullptr};
  const size_t n[n_maps] = {3 * HW, HW, 3 * HW, HW, 3 * HW, G};
  for (int m = 0; m < n_maps; m++)
    if (pa[m] && pr[m]) accumulate(&maps_[m], pa[m], pr[m], n[m]);

  if (a.pts3d_in_self_view && r.pts3d_in_self_view) {
    for (size_t i = 0; i < HW; i++) {
      const double z = a.pts3d_in_self_view[3 * i + 2], zr = r.pts3d_in_self_view[3 * i + 2];
      if (!(zr > 0) || !std::isfinite(zr)) continue;
      depth_n_++;
      if (!(z > 0) || !std::isfinite(z)) {
        depth_abs_rel_sum_ += 1.0;  // counted as fully wrong
        continue;
      }
      depth_abs_rel_sum_ += std::fabs(z - zr) / zr;
      if (std::max(z / zr, zr / z) < 1.25) depth_delta_n_++;
    }
  }

  const float* ta = a.camera_pose;
  const float* tr = r.camera_pose;
  const double dt = std::sqrt(double(ta[0] - tr[0]) * (ta[0] - tr[0]) +
                              double(ta[1] - tr[1]) * (ta[1] - tr[1]) +
                              double(ta[2] - tr[2]) * (ta[2] - tr[2]));
  const double rot = rotation_angle_deg(ta + 3, tr + 3);
  trans_max_ = std::max(trans_max_, dt);
  trans_sum_ += dt;
  rot_max_ = std::max(rot_max_, rot);
  rot_sum_ += rot;
  for (int i = 0; i < 16; i++)
    c2w_max_ = std::max(c2w_max_, std::fabs(double(a.camera_c2w[i]) - r.camera_c2w[i]));
  frames_++;
}

std::string OutputComparison::report() const {
  std::string s;
  char line[200];
  std::snprintf(line, sizeof line, "  %-22s %12s %12s\n", "output", "max rel", "mean rel");
  s += line;
  for (int m = 0; m < n_maps; m++) {
    const MapDeviation& d = maps_[m];
    if (!d.count && !d.non_finite) continue;
    std::snprintf(line, sizeof line, "  %-22s %12.3e %12.3e", map_name(Map(m)), d.max_rel(),
                  d.mean_rel());
    s += line;
    if (d.non_finite) s += "  (" + std::to_string(d.non_finite) + " non-finite values skipped)";
    s += "\n";
  }
  if (depth_n_) {
    std::snprintf(line, sizeof line, "  %-22s AbsRel %.3e, delta<1.25 %.4f%%\n", "depth",
                  depth_abs_rel(), 100.0 * depth_delta125());
    s += line;
  }
  std::snprintf(line, sizeof line,
                "  %-22s translation max %.3e mean %.3e; rotation max %.3e mean %.3e deg; "
                "c2w max|d| %.3e\n",
                "pose", trans_max(), trans_mean(), rot_max_deg(), rot_mean_deg(), c2w_max_abs());
  s += line;
  return s;
}

}  // namespace mut3r
