#include "odu/core/model_io.h"

#include <gtest/gtest.h>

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

}  // namespace
}  // namespace odu::core
