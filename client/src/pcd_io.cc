// Reading PCD files into plain arrays (LoadPcd, roi.h). Apart from the ROI extraction because it
// is the only user of pcl_io and of PCL's untyped point blobs; see roi.h for the contract.
#include <pcl/PCLPointCloud2.h>
#include <pcl/conversions.h>
#include <pcl/io/pcd_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <exception>
#include <filesystem>
#include <string>
#include <system_error>
#include <type_traits>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/string_view.h"
#include "odu/client/roi.h"

namespace odu::client {
namespace {

// The `label` field, whatever its integer type (mOSD's is U4; other tools write U2 or F4).
absl::Status ReadLabels(const pcl::PCLPointCloud2& blob, std::vector<uint32_t>& labels) {
  const auto field = std::find_if(blob.fields.begin(), blob.fields.end(),
                                  [](const pcl::PCLPointField& f) { return f.name == "label"; });
  const std::size_t n = static_cast<std::size_t>(blob.width) * blob.height;
  labels.assign(n, 0);
  const uint8_t* data = blob.data.data() + field->offset;
  auto read = [&]<typename T>(T) {
    for (std::size_t i = 0; i < n; ++i) {
      T value;
      std::memcpy(&value, data + i * blob.point_step, sizeof(T));
      // Negative and NaN labels read as 0, "no label".
      if constexpr (std::is_floating_point_v<T>) {
        labels[i] = value >= 0 && value < 4e9f ? static_cast<uint32_t>(value) : 0;
      } else if constexpr (std::is_signed_v<T>) {
        labels[i] = value >= 0 ? static_cast<uint32_t>(value) : 0;
      } else {
        labels[i] = value;
      }
    }
  };
  switch (field->datatype) {
    case pcl::PCLPointField::UINT8:
      read(uint8_t{});
      break;
    case pcl::PCLPointField::UINT16:
      read(uint16_t{});
      break;
    case pcl::PCLPointField::UINT32:
      read(uint32_t{});
      break;
    case pcl::PCLPointField::INT8:
      read(int8_t{});
      break;
    case pcl::PCLPointField::INT16:
      read(int16_t{});
      break;
    case pcl::PCLPointField::INT32:
      read(int32_t{});
      break;
    case pcl::PCLPointField::FLOAT32:
      read(float{});
      break;
    default:
      return absl::InvalidArgumentError(absl::StrCat("the label field has PCL datatype ",
                                                     static_cast<int>(field->datatype),
                                                     "; expected an integer or float32"));
  }
  return absl::OkStatus();
}

}  // namespace

CloudView LoadedCloud::View() const {
  CloudView view;
  view.width = width;
  view.height = height;
  view.xyz = xyz.data();
  view.rgb = rgb.empty() ? nullptr : rgb.data();
  return view;
}

absl::StatusOr<LoadedCloud> LoadPcd(const std::string& path) {
  std::error_code error;
  if (!std::filesystem::is_regular_file(path, error)) {
    return absl::NotFoundError(absl::StrCat("no PCD file at ", path));
  }
  try {
    pcl::PCDReader reader;
    pcl::PCLPointCloud2 header;
    Eigen::Vector4f origin;
    Eigen::Quaternionf orientation;
    int version = 0, data_type = 0;
    unsigned int data_index = 0;
    // The header first: an unorganized cloud is refused without reading its points.
    if (reader.readHeader(path, header, origin, orientation, version, data_type, data_index) < 0) {
      return absl::DataLossError(absl::StrCat(path, ": not a readable PCD header"));
    }
    if (header.fields.empty() || header.width == 0 || header.height == 0) {
      return absl::DataLossError(absl::StrCat(path, ": no fields or no points in the PCD header (",
                                              header.fields.size(), " fields, WIDTH ", header.width,
                                              " HEIGHT ", header.height, ")"));
    }
    if (header.height == 1) {
      return absl::FailedPreconditionError(absl::StrCat(
          path, " is unorganized (WIDTH ", header.width, " HEIGHT ", header.height,
          "): ROI extraction needs an organized cloud, whose point index is its pixel"));
    }
    auto has_field = [&](absl::string_view name) {
      return std::any_of(header.fields.begin(), header.fields.end(),
                         [&](const pcl::PCLPointField& f) { return f.name == name; });
    };
    if (!has_field("x") || !has_field("y") || !has_field("z")) {
      return absl::FailedPreconditionError(absl::StrCat(path, " has no x y z fields"));
    }
    pcl::PCLPointCloud2 blob;
    if (reader.read(path, blob) < 0) {
      return absl::DataLossError(absl::StrCat(path, ": PCL could not read the points"));
    }
    LoadedCloud loaded;
    loaded.width = static_cast<int>(blob.width);
    loaded.height = static_cast<int>(blob.height);
    const std::size_t n = static_cast<std::size_t>(blob.width) * blob.height;
    loaded.xyz.resize(3 * n);
    if (has_field("rgb") || has_field("rgba")) {
      pcl::PointCloud<pcl::PointXYZRGBA> points;
      pcl::fromPCLPointCloud2(blob, points);
      loaded.rgb.resize(3 * n);
      for (std::size_t i = 0; i < n; ++i) {
        const auto& p = points[i];
        loaded.xyz[3 * i] = p.x;
        loaded.xyz[3 * i + 1] = p.y;
        loaded.xyz[3 * i + 2] = p.z;
        loaded.rgb[3 * i] = p.r;
        loaded.rgb[3 * i + 1] = p.g;
        loaded.rgb[3 * i + 2] = p.b;
      }
    } else {
      pcl::PointCloud<pcl::PointXYZ> points;
      pcl::fromPCLPointCloud2(blob, points);
      for (std::size_t i = 0; i < n; ++i) {
        loaded.xyz[3 * i] = points[i].x;
        loaded.xyz[3 * i + 1] = points[i].y;
        loaded.xyz[3 * i + 2] = points[i].z;
      }
    }
    if (has_field("label")) {
      absl::Status s = ReadLabels(blob, loaded.labels);
      if (!s.ok()) return absl::Status(s.code(), absl::StrCat(path, ": ", s.message()));
    }
    return loaded;
  } catch (const std::exception& e) {
    return absl::DataLossError(absl::StrCat(path, ": reading failed: ", e.what()));
  }
}

}  // namespace odu::client
