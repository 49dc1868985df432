#include "odu/core/recognizer.h"

#include <gtest/gtest.h>

#include <atomic>
#include <map>
#include <opencv2/imgproc.hpp>
#include <random>
#include <set>

#include "test_support.h"

namespace odu::core {
namespace {

class RecognizerTest : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    model_ =
        testing::BuildSampleModel(testing::SampleCatalog(), testing::SmallModelOptions()).release();
  }
  static void TearDownTestSuite() {
    delete model_;
    model_ = nullptr;
  }
  void SetUp() override { ASSERT_NE(model_, nullptr); }
  static Model* model_;
};
Model* RecognizerTest::model_ = nullptr;

// Property: every catalog view, queried with its own image, is found first.
TEST_F(RecognizerTest, EveryViewIsFoundFirstByItself) {
  for (const std::string& name : testing::SampleCatalog()) {
    absl::StatusOr<Recognition> r = model_->Recognize(testing::LoadSample(name), {});
    ASSERT_TRUE(r.ok()) << r.status();
    ASSERT_FALSE(r->objects.empty()) << name;
    EXPECT_EQ(r->objects[0].label, name.substr(0, name.find('.')));
    EXPECT_FALSE(r->unknown) << name;
    EXPECT_GT(r->objects[0].inliers, 30) << name;
    ASSERT_FALSE(r->views.empty());
    EXPECT_EQ(model_->views().at(r->views[0].view_id).object_id, r->objects[0].object_id);
  }
}

TEST_F(RecognizerTest, RecognizesWarpedViewsAndARealScene) {
  int right = 0;
  for (size_t i = 0; i < testing::SampleCatalog().size(); ++i) {
    const std::string& name = testing::SampleCatalog()[i];
    absl::StatusOr<Recognition> r =
        model_->Recognize(testing::RandomWarp(testing::LoadSample(name), 100 + i), {});
    ASSERT_TRUE(r.ok());
    right += !r->unknown && r->objects[0].label == name.substr(0, name.find('.')) ? 1 : 0;
  }
  EXPECT_GE(right, 9);
  absl::StatusOr<Recognition> scene =
      model_->Recognize(testing::LoadSample("box_in_scene.png"), {});
  ASSERT_TRUE(scene.ok());
  ASSERT_FALSE(scene->unknown);
  EXPECT_EQ(scene->objects[0].label, "box");
  EXPECT_FALSE(scene->objects[0].box.empty());
}

// Two textured objects placed apart in one image: separate clusters, and both labels.
TEST_F(RecognizerTest, TwoObjectsApartGiveSeparateClustersAndBothLabels) {
  cv::Mat a = testing::LoadSample("graf1.png"), b = testing::LoadSample("starry_night.jpg");
  cv::resize(a, a, cv::Size(400, 320));
  cv::resize(b, b, cv::Size(400, 320));
  cv::Mat canvas(400, 1000, CV_8UC3, cv::Scalar(128, 128, 128));
  a.copyTo(canvas(cv::Rect(20, 40, 400, 320)));
  b.copyTo(canvas(cv::Rect(580, 40, 400, 320)));
  absl::StatusOr<Recognition> r = model_->Recognize(canvas, {});
  ASSERT_TRUE(r.ok());
  std::set<std::string> accepted;
  for (const Detection& d : r->objects) {
    if (d.accepted) accepted.insert(d.label);
  }
  EXPECT_TRUE(accepted.count("graf1")) << "accepted " << accepted.size();
  EXPECT_TRUE(accepted.count("starry_night"));
  // The clusters do not straddle the gap between the two objects.
  ASSERT_GE(r->clusters.size(), 2u);
  for (const auto& c : r->clusters) {
    int left = 0;
    for (int i : c) left += r->features.keypoints[i].x < 500 ? 1 : 0;
    EXPECT_TRUE(left == 0 || left == static_cast<int>(c.size()));
  }
  for (const Detection& d : r->objects) {
    if (d.label == "graf1") {
      EXPECT_LT(d.box.x + d.box.width / 2, 500);
    }
    if (d.label == "starry_night") {
      EXPECT_GT(d.box.x + d.box.width / 2, 500);
    }
  }
}

// Random shapes have plenty of keypoints, but nothing in the catalog explains them; nor do
// natural images of things that are not in it.
TEST_F(RecognizerTest, RandomAndUnseenImagesAreUnknown) {
  for (uint64_t seed = 1; seed <= 3; ++seed) {
    cv::Mat img(480, 640, CV_8UC3, cv::Scalar(128, 128, 128));
    cv::RNG rng(seed);
    for (int i = 0; i < 150; ++i) {
      const cv::Point c(rng.uniform(0, 640), rng.uniform(0, 480));
      const cv::Scalar col(rng.uniform(0, 255), rng.uniform(0, 255), rng.uniform(0, 255));
      if (i % 2 == 0) {
        cv::circle(img, c, rng.uniform(3, 40), col, cv::FILLED);
      } else {
        cv::rectangle(img, c, c + cv::Point(rng.uniform(5, 60), rng.uniform(5, 60)), col,
                      cv::FILLED);
      }
    }
    absl::StatusOr<Recognition> r = model_->Recognize(img, {});
    ASSERT_TRUE(r.ok());
    EXPECT_GT(r->num_keypoints, 100);
    EXPECT_TRUE(r->unknown) << "seed " << seed << ": " << r->objects[0].label << " "
                            << r->objects[0].confidence;
  }
  for (const char* name : {"squirrel_cls.jpg", "HappyFish.jpg", "aero1.jpg"}) {
    absl::StatusOr<Recognition> r = model_->Recognize(testing::LoadSample(name), {});
    ASSERT_TRUE(r.ok());
    EXPECT_TRUE(r->unknown) << name << ": " << r->objects[0].label << " "
                            << r->objects[0].confidence << " inliers " << r->objects[0].inliers;
  }
}

TEST_F(RecognizerTest, UntexturedImageIsUnknownWithoutError) {
  absl::StatusOr<Recognition> r =
      model_->Recognize(cv::Mat(300, 300, CV_8UC3, cv::Scalar(40, 80, 120)), {});
  ASSERT_TRUE(r.ok());
  EXPECT_TRUE(r->unknown);
  EXPECT_TRUE(r->objects.empty());
}

TEST_F(RecognizerTest, ScopeRestrictsTheAnswer) {
  RecognizerOptions o;
  absl::StatusOr<uint32_t> box = model_->ObjectId("box");
  ASSERT_TRUE(box.ok());
  const uint32_t box_id = *box;
  o.scope = [box_id](uint32_t id) { return id != box_id; };
  absl::StatusOr<Recognition> r = model_->Recognize(testing::LoadSample("box.png"), o);
  ASSERT_TRUE(r.ok());
  for (const Detection& d : r->objects) EXPECT_NE(d.label, "box");
  EXPECT_TRUE(r->unknown);
}

TEST(RecognizerAddViewTest, AddedViewIsVisibleWithoutRetraining) {
  std::vector<std::string> names(testing::SampleCatalog().begin(),
                                 testing::SampleCatalog().begin() + 6);
  std::unique_ptr<Model> model = testing::BuildSampleModel(names, testing::SmallModelOptions());
  ASSERT_NE(model, nullptr);
  const cv::Mat squirrel = testing::LoadSample("squirrel_cls.jpg");
  absl::StatusOr<Recognition> before = model->Recognize(squirrel, {});
  ASSERT_TRUE(before.ok());
  EXPECT_TRUE(before->unknown);
  absl::StatusOr<Features> f = ExtractFeatures(squirrel, model->options().features);
  ASSERT_TRUE(f.ok());
  const uint32_t words_before = model->tree().NumWords();
  absl::StatusOr<uint64_t> id = model->AddView("new-object", *f);
  ASSERT_TRUE(id.ok()) << id.status();
  EXPECT_EQ(model->tree().NumWords(), words_before);
  absl::StatusOr<Recognition> after = model->Recognize(testing::RandomWarp(squirrel, 5, 0.08), {});
  ASSERT_TRUE(after.ok());
  ASSERT_FALSE(after->unknown);
  EXPECT_EQ(after->objects[0].label, "new-object");
  ASSERT_TRUE(model->RemoveView(*id).ok());
  absl::StatusOr<Recognition> removed = model->Recognize(squirrel, {});
  ASSERT_TRUE(removed.ok());
  for (const Detection& d : removed->objects) EXPECT_NE(d.best_view, *id);
  EXPECT_EQ(model->RemoveView(*id).code(), absl::StatusCode::kNotFound);
}

// A model whose views keep only their words, verification fetching the rest through the
// loader (the service's memory-light mode), answers exactly as the model holding everything.
// AddExternalViews adds the whole batch or, on any bad view, nothing.
TEST_F(RecognizerTest, AddExternalViewsIsAllOrNothing) {
  absl::StatusOr<std::unique_ptr<Model>> light =
      Model::Create(model_->shared_tree(), model_->options());
  ASSERT_TRUE(light.ok()) << light.status();
  const std::vector<Model::ExternalView> good = {{"a", {1, 2, 3}, 10}, {"b", {4, 5}, 11}};
  EXPECT_EQ((*light)->AddExternalViews(good).code(), absl::StatusCode::kFailedPrecondition);
  (*light)->SetFeatureLoader(
      [](uint64_t) -> absl::StatusOr<std::shared_ptr<const ExternalViewData>> {
        return absl::NotFoundError("not needed here");
      });
  const uint32_t num_words = model_->tree().NumWords();
  const std::vector<std::pair<Model::ExternalView, absl::StatusCode>> bad = {
      {{"", {1}, 12}, absl::StatusCode::kInvalidArgument},
      {{"c", {1}, 0}, absl::StatusCode::kInvalidArgument},
      {{"c", {}, 12}, absl::StatusCode::kInvalidArgument},
      {{"c", {num_words}, 12}, absl::StatusCode::kInvalidArgument},
      {{"c", {1}, 10}, absl::StatusCode::kAlreadyExists},  // twice in the batch
  };
  for (const auto& [view, code] : bad) {
    std::vector<Model::ExternalView> batch = good;
    batch.push_back(view);
    absl::Status s = (*light)->AddExternalViews(batch);
    EXPECT_EQ(s.code(), code) << s;
    EXPECT_TRUE((*light)->views().empty()) << s;
    EXPECT_EQ((*light)->index().NumDocuments(), 0u) << s;
  }
  ASSERT_TRUE((*light)->AddExternalViews(good).ok());
  EXPECT_EQ((*light)->views().size(), 2u);
  EXPECT_EQ((*light)->index().NumDocuments(), 2u);
  EXPECT_EQ((*light)->AddExternalViews(good).code(), absl::StatusCode::kAlreadyExists);
  EXPECT_EQ((*light)->views().size(), 2u);
}

TEST_F(RecognizerTest, ExternalViewsAnswerLikeInMemoryViews) {
  absl::StatusOr<std::unique_ptr<Model>> light =
      Model::Create(model_->shared_tree(), model_->options());
  ASSERT_TRUE(light.ok()) << light.status();
  EXPECT_EQ((*light)->AddExternalView("x", {1, 2, 3}, 1).status().code(),
            absl::StatusCode::kFailedPrecondition);
  std::atomic<int> loads{0};
  (*light)->SetFeatureLoader(
      [&](uint64_t id) -> absl::StatusOr<std::shared_ptr<const ExternalViewData>> {
        ++loads;
        auto it = model_->views().find(id);
        if (it == model_->views().end()) return absl::NotFoundError("no such view");
        return std::make_shared<const ExternalViewData>(
            ExternalViewData{it->second.features, it->second.words});
      });
  for (const auto& [id, v] : model_->views()) {
    ASSERT_TRUE((*light)->AddExternalView(model_->labels()[v.object_id], v.words, id).ok());
  }
  (*light)->RefreshIdf();
  (*light)->SetCalibration(model_->calibration());
  EXPECT_TRUE((*light)->has_external_views());
  // Same tree; the views' part of the memory is the words only.
  EXPECT_LT((*light)->MemoryBytes() - (*light)->index().MemoryBytes(),
            model_->MemoryBytes() - model_->index().MemoryBytes());
  for (size_t i = 0; i < 4; ++i) {
    const cv::Mat img =
        testing::RandomWarp(testing::LoadSample(testing::SampleCatalog()[i]), 7 + i);
    absl::StatusOr<Recognition> a = model_->Recognize(img, {});
    absl::StatusOr<Recognition> b = (*light)->Recognize(img, {});
    ASSERT_TRUE(a.ok() && b.ok());
    ASSERT_EQ(a->objects.size(), b->objects.size());
    for (size_t j = 0; j < a->objects.size(); ++j) {
      EXPECT_EQ(a->objects[j].label, b->objects[j].label);
      EXPECT_EQ(a->objects[j].inliers, b->objects[j].inliers);
      EXPECT_DOUBLE_EQ(a->objects[j].confidence, b->objects[j].confidence);
    }
  }
  EXPECT_GT(loads.load(), 0);
  // A loader failure fails the recognition, naming the view (no silent fallback).
  (*light)->SetFeatureLoader(
      [](uint64_t) -> absl::StatusOr<std::shared_ptr<const ExternalViewData>> {
        return absl::UnavailableError("database is locked");
      });
  absl::StatusOr<Recognition> failed =
      (*light)->Recognize(testing::LoadSample(testing::SampleCatalog()[0]), {});
  ASSERT_FALSE(failed.ok());
  EXPECT_EQ(failed.status().code(), absl::StatusCode::kUnavailable);
  EXPECT_NE(failed.status().message().find("features of view"), std::string::npos);
}

// The second look: only a crop that no object has decided is verified again, exhaustively, and
// each object keeps the better of its two verifications.
TEST_F(RecognizerTest, SecondLookOnlyForUndecidedCropsAndNeverLowersConfidence) {
  const cv::Mat query = testing::RandomWarp(testing::LoadSample("graf1.png"), 7);
  // Decided at once: no second look.
  absl::StatusOr<Recognition> decided = model_->Recognize(query, {});
  ASSERT_TRUE(decided.ok()) << decided.status();
  ASSERT_FALSE(decided->unknown);
  EXPECT_EQ(decided->refined, 0);

  // Nothing can be accepted (min_confidence 1): the three best objects are looked at again.
  RecognizerOptions undecided;
  undecided.min_confidence = 1.0;
  undecided.refine_min_confidence = 0;
  RecognizerOptions first_only = undecided;
  first_only.refine_top = 0;
  absl::StatusOr<Recognition> once = model_->Recognize(query, first_only);
  absl::StatusOr<Recognition> twice = model_->Recognize(query, undecided);
  ASSERT_TRUE(once.ok() && twice.ok());
  EXPECT_EQ(once->refined, 0);
  EXPECT_EQ(twice->refined, std::min<int>(3, static_cast<int>(once->objects.size())));
  std::map<uint32_t, double> confidence_once;
  for (const Detection& d : once->objects) confidence_once[d.object_id] = d.confidence;
  for (const Detection& d : twice->objects) {
    EXPECT_GE(d.confidence, confidence_once[d.object_id]) << d.label;
  }
  EXPECT_EQ(twice->objects[0].label, "graf1");
  // Exhaustive matching found stronger evidence for the right view here.
  EXPECT_GE(twice->objects[0].inliers, once->objects[0].inliers);

  // A best confidence below refine_min_confidence: no second look either.
  RecognizerOptions hopeless = undecided;
  hopeless.refine_min_confidence = 1.0;
  absl::StatusOr<Recognition> skipped = model_->Recognize(query, hopeless);
  ASSERT_TRUE(skipped.ok());
  EXPECT_EQ(skipped->refined, 0);
}

TEST(RecognizerAddViewTest, BadViewsAndOptionsAreRejected) {
  std::unique_ptr<Model> model =
      testing::BuildSampleModel({"box.png", "graf1.png"}, testing::SmallModelOptions());
  ASSERT_NE(model, nullptr);
  absl::StatusOr<Features> f =
      ExtractFeatures(testing::LoadSample("box.png"), model->options().features);
  ASSERT_TRUE(f.ok());
  EXPECT_EQ(model->AddView("", *f).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(model->AddView("x", Features{}).status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_EQ(model->AddView("x", *f, 1).status().code(), absl::StatusCode::kAlreadyExists);
  RecognizerOptions o;
  o.top_n = 0;
  absl::Status s = model->Recognize(testing::LoadSample("box.png"), o).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("top_n"), std::string::npos);
  o = {};
  o.refine_top = -1;
  s = model->Recognize(testing::LoadSample("box.png"), o).status();
  EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("refine_top must be in [0, 100], got -1"), std::string::npos) << s;
  o = {};
  o.refine_min_confidence = 1.5;
  s = model->Recognize(testing::LoadSample("box.png"), o).status();
  EXPECT_NE(s.message().find("refine_min_confidence"), std::string::npos) << s;
  o = {};
  o.refine_match_depth = -2;
  s = model->Recognize(testing::LoadSample("box.png"), o).status();
  EXPECT_NE(s.message().find("refine_match_depth must be >= 0, got -2"), std::string::npos) << s;
  // A tree made for other feature options is refused.
  ModelOptions other = model->options();
  other.features.max_keypoints = 123;
  EXPECT_EQ(Model::Create(model->shared_tree(), other).status().code(),
            absl::StatusCode::kFailedPrecondition);
}

TEST(RecognizerCalibrationTest, CalibrateFitsOnWarpedCatalogImages) {
  std::unique_ptr<Model> model =
      testing::BuildSampleModel(testing::SampleCatalog(), testing::SmallModelOptions());
  ASSERT_NE(model, nullptr);
  std::vector<Model::CalibrationQuery> queries;
  for (size_t i = 0; i < testing::SampleCatalog().size(); ++i) {
    const std::string& name = testing::SampleCatalog()[i];
    for (uint64_t k = 0; k < 3; ++k) {
      absl::StatusOr<Features> f = ExtractFeatures(
          MakeCalibrationImage(testing::LoadSample(name), 10 * i + k), model->options().features);
      ASSERT_TRUE(f.ok());
      queries.push_back({name.substr(0, name.find('.')), *std::move(f), i + 1});
    }
  }
  absl::StatusOr<size_t> n = model->Calibrate(queries, {});
  ASSERT_TRUE(n.ok()) << n.status();
  EXPECT_GE(*n, queries.size() * 2);
  EXPECT_TRUE(model->calibration().calibrated());
  // Calibrating again on the same queries gives the same model: the previous calibration (which
  // decides the second looks) plays no part.
  const auto weights = model->calibration().weights();
  absl::StatusOr<size_t> again = model->Calibrate(queries, {});
  ASSERT_TRUE(again.ok()) << again.status();
  EXPECT_EQ(*again, *n);
  EXPECT_EQ(model->calibration().weights(), weights);
  absl::StatusOr<Recognition> r = model->Recognize(testing::LoadSample("box_in_scene.png"), {});
  ASSERT_TRUE(r.ok());
  EXPECT_FALSE(r->unknown);
  EXPECT_EQ(r->objects[0].label, "box");
}

}  // namespace
}  // namespace odu::core
