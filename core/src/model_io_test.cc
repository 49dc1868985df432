#include "odu/core/model_io.h"

#include <gtest/gtest.h>

#include "byte_io.h"
#include "odu/core/model_options.h"
#include "test_support.h"

namespace odu::core {
namespace {

TEST(ModelIoTest, RoundTripGivesIdenticalRecognition) {
  std::unique_ptr<Model> model = testing::BuildSampleModel({"box.png", "graf1.png", "baboon.jpg"},
                                                           testing::SmallModelOptions());
  ASSERT_NE(model, nullptr);
  const std::string bytes = SerializeModel(*model);
  absl::StatusOr<std::unique_ptr<Model>> back = DeserializeModel(bytes);
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ((*back)->views().size(), model->views().size());
  EXPECT_EQ((*back)->tree().Serialize(), model->tree().Serialize());
  EXPECT_EQ(SerializeModel(**back), bytes);
  cv::Mat scene = testing::LoadSample("box_in_scene.png");
  absl::StatusOr<Recognition> a = model->Recognize(scene, {});
  absl::StatusOr<Recognition> b = (*back)->Recognize(scene, {});
  ASSERT_TRUE(a.ok() && b.ok());
  ASSERT_EQ(a->objects.size(), b->objects.size());
  for (size_t i = 0; i < a->objects.size(); ++i) {
    EXPECT_EQ(a->objects[i].label, b->objects[i].label);
    EXPECT_DOUBLE_EQ(a->objects[i].score, b->objects[i].score);
    EXPECT_EQ(a->objects[i].inliers, b->objects[i].inliers);
  }
}

TEST(ModelIoTest, CorruptTruncatedAndForeignBytesAreDataLoss) {
  std::unique_ptr<Model> model =
      testing::BuildSampleModel({"box.png", "graf1.png"}, testing::SmallModelOptions());
  ASSERT_NE(model, nullptr);
  std::string bytes = SerializeModel(*model);
  EXPECT_EQ(DeserializeModel("hello").status().code(), absl::StatusCode::kDataLoss);
  EXPECT_EQ(DeserializeModel(bytes.substr(0, bytes.size() / 2)).status().code(),
            absl::StatusCode::kDataLoss);
  std::string flipped = bytes;
  flipped[bytes.size() / 3] ^= 0x40;
  absl::Status s = DeserializeModel(flipped).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss);
  EXPECT_NE(s.message().find("checksum"), std::string::npos) << s;
}

TEST(ModelIoTest, AFileOfFormatVersionOneReadsWithTheFieldsAddedSinceAtTheirDefaults) {
  // A version 1 file is today's layout without the fields of later versions
  // (features.extractor, version 2): made here from a version 2 file by taking them out.
  std::unique_ptr<Model> model =
      testing::BuildSampleModel({"box.png", "graf1.png"}, testing::SmallModelOptions());
  ASSERT_NE(model, nullptr);
  const std::string v2 = SerializeModel(*model);
  ASSERT_EQ(ModelOptionsVersion(), 2);
  std::string body = v2.substr(0, v2.size() - 8);  // without the checksum
  internal::ByteWriter version1;
  version1.U32(1);
  body.replace(8, 4, version1.data());
  size_t offset = 12;  // magic, version
  size_t removed = 0;
  ForEachModelOption(model->options(), [&](const OptionSpec& spec, const auto& value) {
    internal::ByteWriter w;
    internal::WriteOption(w, value);
    if (spec.since > 1) {
      body.erase(offset, w.data().size());
      removed += w.data().size();
    } else {
      offset += w.data().size();
    }
  });
  ASSERT_EQ(removed, 4u);  // the extractor's int32
  internal::ByteWriter tail;
  tail.U64(internal::Fnv1a64(body));
  absl::StatusOr<std::unique_ptr<Model>> back = DeserializeModel(body + tail.data());
  ASSERT_TRUE(back.ok()) << back.status();
  EXPECT_EQ((*back)->options().features.extractor, kExtractorOpenCv);
  EXPECT_EQ((*back)->views().size(), model->views().size());
  EXPECT_EQ(SerializeModel(**back), v2);  // written back as version 2, the same model
  // A version this build does not know is refused, naming it.
  std::string v3 = body;
  internal::ByteWriter three;
  three.U32(3);
  v3.replace(8, 4, three.data());
  internal::ByteWriter tail3;
  tail3.U64(internal::Fnv1a64(v3));
  const absl::Status s = DeserializeModel(v3 + tail3.data()).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kDataLoss);
  EXPECT_NE(s.message().find("version 3"), std::string::npos) << s;
}

}  // namespace
}  // namespace odu::core
