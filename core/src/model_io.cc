#include "odu/core/model_io.h"

#include <cstring>

#include "absl/strings/str_cat.h"
#include "byte_io.h"

namespace odu::core {

namespace {

constexpr char kMagic[8] = {'O', 'D', 'U', 'M', 'O', 'D', 'E', 'L'};
constexpr uint32_t kFormatVersion = 1;

void WriteOptions(const ModelOptions& o, internal::ByteWriter* w) {
  const FeatureOptions& f = o.features;
  w->I32(f.max_image_side);
  w->I32(f.min_image_side);
  w->U8(f.upsample_first_octave ? 1 : 0);
  w->F64(f.contrast_threshold);
  w->F64(f.edge_threshold);
  w->I32(f.max_keypoints);
  w->U8(f.root_sift ? 1 : 0);
  w->I32(o.tree.branching);
  w->I32(o.tree.levels);
  w->U64(o.tree.seed);
  w->I32(o.tree.max_iterations);
  w->F64(o.index.stop_word_fraction);
  w->F64(o.index.idf_refresh_fraction);
  w->I32(o.max_training_descriptors);
}

ModelOptions ReadOptions(internal::ByteReader* r) {
  ModelOptions o;
  FeatureOptions& f = o.features;
  f.max_image_side = r->I32();
  f.min_image_side = r->I32();
  f.upsample_first_octave = r->U8() != 0;
  f.contrast_threshold = r->F64();
  f.edge_threshold = r->F64();
  f.max_keypoints = r->I32();
  f.root_sift = r->U8() != 0;
  o.tree.branching = r->I32();
  o.tree.levels = r->I32();
  o.tree.seed = r->U64();
  o.tree.max_iterations = r->I32();
  o.index.stop_word_fraction = r->F64();
  o.index.idf_refresh_fraction = r->F64();
  o.max_training_descriptors = r->I32();
  return o;
}

}  // namespace

std::string SerializeModel(const Model& model) {
  internal::ByteWriter w;
  w.Bytes(kMagic, sizeof(kMagic));
  w.U32(kFormatVersion);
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
  if (version != kFormatVersion) {
    return absl::DataLossError(absl::StrCat("model format version ", version,
                                            " is not supported (this build reads ", kFormatVersion,
                                            ")"));
  }
  ModelOptions options = ReadOptions(&r);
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
