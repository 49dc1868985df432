#include "odu/core/model_io.h"

#include <cstring>

#include "absl/strings/str_cat.h"
#include "byte_io.h"
#include "odu/core/model_options.h"

namespace odu::core {

namespace {

constexpr char kMagic[8] = {'O', 'D', 'U', 'M', 'O', 'D', 'E', 'L'};
// Version 1 is the layout below with the option fields of version 1; a model option added
// later raises it (model_options.h: ModelOptionsVersion) and files of older versions stay
// readable.
uint32_t FormatVersion() { return static_cast<uint32_t>(ModelOptionsVersion()); }

void WriteOptions(const ModelOptions& o, internal::ByteWriter* w) {
  ForEachModelOption(o, [w](const OptionSpec&, const auto& value) { WriteOption(*w, value); });
}

// A file of format `version` has the fields added up to it; later ones keep their defaults.
ModelOptions ReadOptions(internal::ByteReader* r, uint32_t version) {
  ModelOptions o;
  ForEachModelOption(o, [r, version](const OptionSpec& spec, auto& value) {
    if (static_cast<uint32_t>(spec.since) <= version) ReadOption(*r, value);
  });
  return o;
}

}  // namespace

std::string SerializeModel(const Model& model) {
  internal::ByteWriter w;
  w.Bytes(kMagic, sizeof(kMagic));
  w.U32(FormatVersion());
  WriteOptions(model.options(), &w);
  w.String(model.tree().Serialize());
  w.String(model.calibration().Serialize());
  w.U32(static_cast<uint32_t>(model.labels().size()));
  for (const std::string& label : model.labels()) w.String(label);
  w.U64(model.views().size());
  for (const auto& [id, v] : model.views()) {
    w.U64(id);
    w.U32(v.object_id);
    w.I32(v.features.image_width);
    w.I32(v.features.image_height);
    w.U32(static_cast<uint32_t>(v.features.size()));
    for (const Keypoint& k : v.features.keypoints) {
      w.F32(k.x);
      w.F32(k.y);
      w.F32(k.scale);
      w.F32(k.angle);
      w.F32(k.response);
    }
    for (int i = 0; i < v.features.descriptors.rows; ++i) {
      w.Bytes(v.features.descriptors.ptr<uint8_t>(i), kDescriptorSize);
    }
    for (uint32_t word : v.words) w.U32(word);
  }
  return w.FinishWithChecksum();
}

absl::StatusOr<std::unique_ptr<Model>> DeserializeModel(std::string_view bytes) {
  if (bytes.size() < sizeof(kMagic) + 4 || std::memcmp(bytes.data(), kMagic, sizeof(kMagic)) != 0) {
    return absl::DataLossError("not an odufinder model (magic \"ODUMODEL\" missing)");
  }
  if (absl::Status s = internal::VerifyChecksum(&bytes, "model"); !s.ok()) return s;
  internal::ByteReader r(bytes.substr(sizeof(kMagic)));
  const uint32_t version = r.U32();
  if (version < 1 || version > FormatVersion()) {
    return absl::DataLossError(absl::StrCat("model format version ", version,
                                            " is not supported (this build reads 1 to ",
                                            FormatVersion(), ")"));
  }
  ModelOptions options = ReadOptions(&r, version);
  const std::string tree_bytes = r.String();
  const std::string calibration_bytes = r.String();
  if (!r.ok()) return absl::DataLossError("model header is truncated");
  if (absl::Status s = options.Validate(); !s.ok()) {
    return absl::DataLossError(absl::StrCat("model options are invalid: ", s.message()));
  }
  absl::StatusOr<std::unique_ptr<VocabularyTree>> tree = VocabularyTree::Deserialize(tree_bytes);
  if (!tree.ok()) return tree.status();
  absl::StatusOr<ConfidenceModel> calibration = ConfidenceModel::Deserialize(calibration_bytes);
  if (!calibration.ok()) return calibration.status();
  absl::StatusOr<std::unique_ptr<Model>> model =
      Model::Create(std::shared_ptr<const VocabularyTree>(*std::move(tree)), options);
  if (!model.ok()) return model.status();
  (*model)->SetCalibration(*calibration);
  const uint32_t num_labels = r.U32();
  std::vector<std::string> labels;
  for (uint32_t i = 0; i < num_labels && r.ok(); ++i) labels.push_back(r.String());
  const uint64_t num_views = r.U64();
  for (uint64_t i = 0; i < num_views && r.ok(); ++i) {
    const uint64_t id = r.U64();
    const uint32_t object = r.U32();
    Features f;
    f.image_width = r.I32();
    f.image_height = r.I32();
    const uint32_t n = r.U32();
    if (!r.ok() || object >= labels.size() ||
        static_cast<uint64_t>(n) * (20 + kDescriptorSize + 4) > r.remaining()) {
      return absl::DataLossError(absl::StrCat("model view #", i, " is truncated or inconsistent"));
    }
    f.keypoints.resize(n);
    for (Keypoint& k : f.keypoints) {
      k.x = r.F32();
      k.y = r.F32();
      k.scale = r.F32();
      k.angle = r.F32();
      k.response = r.F32();
    }
    f.descriptors.create(static_cast<int>(n), kDescriptorSize, CV_8UC1);
    for (uint32_t j = 0; j < n; ++j)
      r.Bytes(f.descriptors.ptr<uint8_t>(static_cast<int>(j)), kDescriptorSize);
    std::vector<uint32_t> words(n);
    for (uint32_t& word : words) word = r.U32();
    if (!r.ok()) return absl::DataLossError(absl::StrCat("model view #", i, " is truncated"));
    absl::StatusOr<uint64_t> added =
        (*model)->AddQuantizedView(labels[object], std::move(f), std::move(words), id);
    if (!added.ok()) {
      return absl::DataLossError(absl::StrCat("model view ", id, ": ", added.status().message()));
    }
  }
  if (!r.ok() || r.remaining() != 0) {
    return absl::DataLossError("model views are truncated or followed by extra bytes");
  }
  return model;
}

}  // namespace odu::core
