// Reading PCD files into plain arrays (LoadPcd, roi.h). Apart from the ROI extraction because it
// is the only user of pcl_io and of PCL's untyped point blobs; see roi.h for the contract.
#include <pcl/PCLPointCloud2.h>
#include <pcl/common/io.h>
#include <pcl/conversions.h>
#include <pcl/io/pcd_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <cctype>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <sstream>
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

// PCL's header parser trusts the file too: a COUNT of 0, or SIZE / TYPE / COUNT lines shorter
// than FIELDS, make it write past its own buffers (found by tests/fuzz/fuzz_pcd; PCL 1.13). So
// the header is checked here first, as text, up to its DATA line: every line PCL needs, the
// same number of entries on FIELDS, SIZE, TYPE and COUNT, sizes 1 2 4 8, types I U F, counts
// 1..65535, WIDTH and HEIGHT 1..2^24, POINTS = WIDTH x HEIGHT, a DATA kind PCL reads.
absl::Status CheckHeaderText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError("cannot open it");
  std::vector<std::string> fields, sizes, types, counts;
  int64_t width = -1, height = -1, points = -1;
  std::string data;
  const auto number = [](const std::string& t, int64_t max, int64_t* out) {
    if (t.empty() || t.size() > 9 || !std::all_of(t.begin(), t.end(), ::isdigit)) return false;
    *out = std::stoll(t);
    return *out >= 1 && *out <= max;
  };
  std::string line;
  for (int n = 0; n < 64 && data.empty() && std::getline(in, line); ++n) {
    if (!line.empty() && line.back() == '\r') line.pop_back();
    std::vector<std::string> tok;
    std::istringstream words(line);
    for (std::string w; words >> w;) tok.push_back(w);
    if (tok.empty() || tok[0][0] == '#') continue;
    const std::string key = tok[0];
    tok.erase(tok.begin());
    if (key == "FIELDS") {
      fields = tok;
    } else if (key == "SIZE") {
      sizes = tok;
    } else if (key == "TYPE") {
      types = tok;
    } else if (key == "COUNT") {
      counts = tok;
    } else if (key == "WIDTH" || key == "HEIGHT" || key == "POINTS") {
      int64_t v = 0;
      if (tok.size() != 1 || !number(tok[0], int64_t{1} << 24, &v)) {
        return absl::DataLossError(absl::StrCat("bad ", key, " line in the PCD header"));
      }
      (key == "WIDTH" ? width : key == "HEIGHT" ? height : points) = v;
    } else if (key == "DATA") {
      if (tok.size() != 1 ||
          (tok[0] != "ascii" && tok[0] != "binary" && tok[0] != "binary_compressed")) {
        return absl::DataLossError("bad DATA line in the PCD header");
      }
      data = tok[0];
    } else if (key != "VERSION" && key != "VIEWPOINT") {
      return absl::DataLossError(
          absl::StrCat("unknown line \"", key.substr(0, 16), "\" in the PCD header"));
    }
  }
  if (data.empty() || fields.empty() || width < 0 || height < 0) {
    return absl::DataLossError("the PCD header lacks FIELDS, WIDTH, HEIGHT or DATA");
  }
  if (sizes.size() != fields.size() || types.size() != fields.size() ||
      (!counts.empty() && counts.size() != fields.size())) {
    return absl::DataLossError("FIELDS, SIZE, TYPE and COUNT of the PCD header differ in length");
  }
  for (size_t i = 0; i < fields.size(); ++i) {
    int64_t count = 1;
    if ((sizes[i] != "1" && sizes[i] != "2" && sizes[i] != "4" && sizes[i] != "8") ||
        (types[i] != "I" && types[i] != "U" && types[i] != "F") ||
        (!counts.empty() && !number(counts[i], 65535, &count))) {
      return absl::DataLossError(
          absl::StrCat("field ", fields[i].substr(0, 16), " has a bad SIZE, TYPE or COUNT"));
    }
  }
  if (points >= 0 && points != width * height) {
    return absl::DataLossError("POINTS is not WIDTH x HEIGHT in the PCD header");
  }
  return absl::OkStatus();
}

// What pcl::fromPCLPointCloud2 takes on trust (it copies each field of the target point type
// from the field's offset, with the target's size, whatever the file declared): the points'
// bytes are all there, every field lies inside a point, and the fields we read (x y z, rgb or
// rgba, label) are one 4-byte value each of the type we read them as. A file that breaks this
// would make it read past the data (found by tests/fuzz/fuzz_pcd).
absl::Status CheckBlob(const pcl::PCLPointCloud2& blob) {
  const uint64_t points = uint64_t{blob.width} * blob.height;
  if (blob.point_step == 0 || uint64_t{blob.row_step} != uint64_t{blob.width} * blob.point_step ||
      blob.data.size() != points * blob.point_step) {
    return absl::DataLossError(absl::StrCat("the points' bytes do not add up (", blob.data.size(),
                                            " bytes for ", blob.width, "x", blob.height,
                                            " points of ", blob.point_step, " bytes)"));
  }
  for (const pcl::PCLPointField& f : blob.fields) {
    const uint64_t size = pcl::getFieldSize(f.datatype);
    if (size == 0 || f.count == 0 ||
        uint64_t{f.offset} + size * f.count > uint64_t{blob.point_step}) {
      return absl::DataLossError(absl::StrCat("field ", f.name, " does not fit in a point (offset ",
                                              f.offset, ", ", f.count, " x ", size,
                                              " bytes, point ", blob.point_step, " bytes)"));
    }
    const bool xyz = f.name == "x" || f.name == "y" || f.name == "z";
    const bool colour = f.name == "rgb" || f.name == "rgba";
    if ((xyz && f.datatype != pcl::PCLPointField::FLOAT32) || (colour && size != 4) ||
        (f.name == "label" && size != 4) ||
        ((xyz || colour || f.name == "label") && f.count != 1)) {
      return absl::DataLossError(
          absl::StrCat("field ", f.name, " is not one 4-byte value of the type it must have"));
    }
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
    if (absl::Status h = CheckHeaderText(path); !h.ok()) {
      return absl::DataLossError(absl::StrCat(path, ": ", h.message()));
    }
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
    if (absl::Status s = CheckBlob(blob); !s.ok()) {
      return absl::DataLossError(absl::StrCat(path, ": ", s.message()));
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
