// Point-cloud commands of `odufinder`: `rois` (offline) and `recognize-cloud` (through the
// server), over the client library's ROI extraction (client/include/odu/client/roi.h).
#pragma once

#include <string>

#include "odu/client/roi.h"
#include "online.h"

namespace odu::cli {

struct CloudFlags {
  std::string cloud;
  std::string intrinsics = "525,525,319.5,239.5";  // fx,fy,cx,cy (Kinect / mOSD)
  std::string annotate;
  bool json = false;
  std::string occlusion_merge = "add";  // add | replace | off (client::OcclusionMerge)
  // client::RoiOptions::crease_angle_deg (0 = no concave-crease cut) and normal_radius (metres),
  // with RoiOptions' defaults; ExtractRois refuses values out of range, naming the field.
  double crease_angle_deg = client::RoiOptions{}.crease_angle_deg;
  double normal_radius = client::RoiOptions{}.normal_radius;
  int in_flight = 2;  // recognize-cloud: ROIs recognized at once
};

// Prints the ROI boxes of an organized PCD (JSON: {"rois": [{"x","y","width","height",...}]};
// a union of clusters seen round a nearer object has "occlusion_union": true and "parts": the
// 0-based indices in "rois" of the ROIs it joins).
int RoisCommand(const CloudFlags& flags);
// Extracts the ROIs, recognizes the crops on the server (in_flight at once, Client::RecognizeAll),
// prints a label per ROI.
int RecognizeCloudCommand(const CloudFlags& flags, const OnlineFlags& online);

}  // namespace odu::cli
