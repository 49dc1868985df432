// The model library and recognition (ODUfinder sec. V, plus verification and calibration).
//
// A Model holds a vocabulary tree, a TF-IDF inverted index and the catalog views (labelled
// documents: keypoints, descriptors, words). Recognize:
//   1. SIFT features of the crop (features.h), quantized with the tree;
//   2. the whole crop and each keypoint cluster (segmentation.h; ODUfinder eq. 1) query the
//      index; each of a query's top `votes_per_query` views gains 2 - L1 distance (the paper's
//      summed evidence);
//   3. a view's evidence is divided by the number of queries, so the score stays in [0, 2]
//      whatever the number of clusters (../shared/reference/anchors.md b.2), and an object's score
//      is that of its best view;
//   4. the best views are verified geometrically (verification.h), which re-ranks them and
//      gives each object its box; a crop no object has decided gets a second, exhaustive look
//      at its best few candidates (RecognizerOptions::refine_top);
//   5. a calibrated logistic model (calibration.h) turns each object's evidence into a
//      confidence; the crop is "unknown" when no object reaches `min_confidence`.
//
// Thread safety: const methods (Recognize, accessors) may run concurrently with each other;
// AddView / RemoveView / SetCalibration need exclusive access (the server serializes them).
#pragma once

#include <array>
#include <atomic>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <opencv2/core.hpp>
#include <string>
#include <unordered_map>
#include <vector>

#include "absl/status/statusor.h"
#include "odu/core/calibration.h"
#include "odu/core/features.h"
#include "odu/core/inverted_index.h"
#include "odu/core/model_options.h"
#include "odu/core/segmentation.h"
#include "odu/core/verification.h"
#include "odu/core/vocabulary_tree.h"

namespace odu::core {

// Time source for per-stage timings; core reads no clock itself. Milliseconds, monotonic.
class Clock {
 public:
  virtual ~Clock() = default;
  virtual double NowMs() const = 0;
};

struct RecognizerOptions {
  bool use_clusters = true;  // over-segmentation (paper IV-B); off = whole crop only
  ClusterOptions clusters;
  bool whole_image = true;   // the whole crop is one more query
  int votes_per_query = 10;  // top views per query that gain evidence
  bool verify = true;        // geometric verification of the best views
  int verify_top = 20;       // views verified, at most 2 per object
  VerificationOptions verification;
  double min_confidence = 0.5;  // below: not accepted; no accepted object = "unknown"
  // Second look (beyond the paper): when no object reaches min_confidence but the best has at
  // least refine_min_confidence, the best views of the refine_top objects with the most inliers
  // are verified again with exhaustive matching (verification.match_depth = refine_match_depth),
  // which finds matches the tree-grouped first pass misses, at ~4x its cost; each keeps the
  // better of its two results. Only undecided crops pay. refine_top = 0: off.
  int refine_top = 3;
  int refine_match_depth = 0;
  double refine_min_confidence = 0.05;
  int top_n = 10;  // objects returned, best first (1..100)
  // Only objects for which this returns true are considered (a scope); null = all.
  std::function<bool(uint32_t object_id)> scope;
  absl::Status Validate() const;
};

struct Detection {
  uint32_t object_id = 0;
  std::string label;
  uint64_t best_view = 0;
  double score = 0;                      // normalized evidence in [0, 2], higher is better
  double confidence = 0;                 // calibrated P(correct) in [0, 1]
  bool accepted = false;                 // confidence >= min_confidence
  int inliers = 0;                       // RANSAC inliers of the best verified view
  int matches = 0;                       // its ratio-test matches
  cv::Rect box;                          // query pixels; empty when unverified
  std::array<cv::Point2f, 4> outline{};  // the view's outline in query pixels (when verified)
  std::vector<int> clusters;             // indices into Recognition::clusters that voted for it
  std::vector<int> matched;  // when verified: the query keypoints that are the model's inliers
};

struct StageTimes {
  double features_ms = 0;
  double quantize_ms = 0;
  double cluster_ms = 0;
  double query_ms = 0;
  double verify_ms = 0;
  double total_ms = 0;
};

struct RankedView {
  uint64_t view_id = 0;
  uint32_t object_id = 0;
  double score = 0;  // normalized evidence
  int inliers = 0;   // 0 when not verified
};

struct Recognition {
  std::vector<Detection> objects;  // best first; accepted ones before the rest
  // Every view that gained evidence: verified ones (inliers >= min_inliers) by inliers, then
  // the others by score (view-level retrieval).
  std::vector<RankedView> views;
  bool unknown = true;
  // Objects the second look (RecognizerOptions::refine_top) covered; of a small query matched
  // exhaustively in the first pass, only views not verified there are matched again.
  int refined = 0;
  int num_keypoints = 0;
  double radius = 0;                       // clustering radius used, pixels
  std::vector<std::vector<int>> clusters;  // keypoint indices per cluster
  Features features;                       // the query's features (for annotation)
  StageTimes times;
};

struct View {
  uint64_t id = 0;
  uint32_t object_id = 0;
  Features features;            // empty for an external view (see Model::AddExternalView)
  std::vector<uint32_t> words;  // one per keypoint; empty for an external view
  bool external = false;
};

// What verification needs of an external view: its keypoints and descriptors, and the words
// they were quantized to under this model's tree (one per keypoint).
struct ExternalViewData {
  Features features;
  std::vector<uint32_t> words;
};

// Looks up an external view's data at verification time. Must be safe to call from concurrent
// Recognize calls; an error fails the recognition that needed it.
using FeatureLoader =
    std::function<absl::StatusOr<std::shared_ptr<const ExternalViewData>>(uint64_t view_id)>;

class Model {
 public:
  struct LabelledFeatures {
    std::string label;
    Features features;
  };
  // Build phases for progress: "tree" (descriptor units), then "index" (views).
  using ProgressCallback =
      std::function<void(const std::string& phase, uint64_t done, uint64_t total)>;

  // Trains a tree on the views' descriptors and indexes every view (ids 1..N in order).
  static absl::StatusOr<std::unique_ptr<Model>> Build(std::vector<LabelledFeatures> views,
                                                      const ModelOptions& options,
                                                      const ProgressCallback& progress = nullptr,
                                                      const std::atomic<bool>* cancel = nullptr);
  // An empty library over an existing tree (its feature hash must match `options.features`).
  static absl::StatusOr<std::unique_ptr<Model>> Create(std::shared_ptr<const VocabularyTree> tree,
                                                       const ModelOptions& options);

  // Adds a view of `label` (created when new); the view is visible to the next Recognize.
  // `view_id` 0 = next free id. INVALID_ARGUMENT for an empty label or no keypoints.
  absl::StatusOr<uint64_t> AddView(const std::string& label, Features features,
                                   uint64_t view_id = 0);
  // AddView for features already quantized with this model's tree (loading a stored model):
  // `words` has one word < tree().NumWords() per keypoint.
  absl::StatusOr<uint64_t> AddQuantizedView(const std::string& label, Features features,
                                            std::vector<uint32_t> words, uint64_t view_id);
  // A view whose keypoints, descriptors and words live outside the model (the service keeps
  // them in its database): `words` (one per keypoint) go into the index and are not kept, so
  // the memory per view is its postings and forward-index entries (~16-20 bytes per keypoint,
  // bench_startup) instead of ~150 with descriptors; verification fetches the view's data
  // through the loader (SetFeatureLoader), which must be set first (FAILED_PRECONDITION
  // otherwise). SerializeModel does not take such models.
  absl::StatusOr<uint64_t> AddExternalView(const std::string& label, std::vector<uint32_t> words,
                                           uint64_t view_id);
  struct ExternalView {
    std::string label;
    std::vector<uint32_t> words;
    uint64_t view_id = 0;  // > 0
  };
  // AddExternalView for many views at once (loading a library), the index's share on the
  // SetIndexThreads threads (InvertedIndex::AddBatch). All or nothing: on an error (those of
  // AddExternalView; a view id 0 or twice) nothing is added. `views` is only read.
  absl::Status AddExternalViews(const std::vector<ExternalView>& views);
  void SetFeatureLoader(FeatureLoader loader) { loader_ = std::move(loader); }
  bool has_external_views() const { return num_external_ > 0; }
  absl::Status RemoveView(uint64_t view_id);
  // Recomputes the index's IDF table now (see inverted_index.h); Build does this at its end.
  void RefreshIdf() { index_->RefreshIdf(); }
  // See InvertedIndex::SetIdfRefreshFraction (bulk loads). Needs exclusive access.
  void SetIdfRefreshFraction(double fraction) { index_->SetIdfRefreshFraction(fraction); }
  // See InvertedIndex::SetThreads (AddExternalViews, RefreshIdf). Needs exclusive access.
  void SetIndexThreads(int threads) { index_->SetThreads(threads); }

  absl::StatusOr<Recognition> Recognize(const cv::Mat& image, const RecognizerOptions& options,
                                        const Clock* clock = nullptr) const;
  // Recognition of already extracted features (the image step is skipped).
  absl::StatusOr<Recognition> RecognizeFeatures(Features features, const RecognizerOptions& options,
                                                const Clock* clock = nullptr) const;

  // A held-out query for calibration: features of an image of a catalog object that differs
  // from what is indexed (a perspective warp of a catalog image, or a real photo).
  struct CalibrationQuery {
    std::string label;  // empty: an object not in the catalog (only a negative sample)
    Features features;
    // The view the query was made from: left out of the positive run when its object has
    // other views (leave-one-view-out), so the query must be matched by a different view.
    uint64_t source_view = 0;
  };
  // Fits the confidence model by cross-validation over the catalog. Each query yields two
  // samples, both the answer that would be returned (the strongest candidate): one from a
  // normal run (right or wrong), one from a run with every view of its object left out (any
  // answer is then wrong, which is what an unknown object looks like). Queries of labels the
  // model does not have are skipped. The result does not depend on the model's calibration
  // before the call: the first fit starts from the uncalibrated prior; with the second look on
  // (refine_top > 0), which the calibration decides, a second fit is made with the first one
  // deciding it. Returns the number of samples of the last fit; on error the calibration is
  // unchanged.
  absl::StatusOr<size_t> Calibrate(const std::vector<CalibrationQuery>& queries,
                                   const RecognizerOptions& options);
  void SetCalibration(const ConfidenceModel& m) { calibration_ = m; }
  const ConfidenceModel& calibration() const { return calibration_; }

  const VocabularyTree& tree() const { return *tree_; }
  std::shared_ptr<const VocabularyTree> shared_tree() const { return tree_; }
  const InvertedIndex& index() const { return *index_; }
  const ModelOptions& options() const { return options_; }
  const std::map<uint64_t, View>& views() const { return views_; }
  const std::vector<std::string>& labels() const { return labels_; }  // by object id
  absl::StatusOr<uint32_t> ObjectId(const std::string& label) const;
  size_t MemoryBytes() const;

 private:
  Model(std::shared_ptr<const VocabularyTree> tree, std::unique_ptr<InvertedIndex> index,
        const ModelOptions& options);
  uint32_t InternLabel(const std::string& label);
  // The bookkeeping of an external view already in the index.
  void InsertExternal(const std::string& label, uint64_t view_id);
  // The candidates of a recognition, scored; used by Recognize and Calibrate.
  absl::StatusOr<Recognition> Run(Features features, const RecognizerOptions& options,
                                  const std::function<bool(uint64_t view_id)>& view_filter,
                                  const Clock* clock) const;
  // The stages of Run, steps 2 to 5 at the top of this file; what passes between them is
  // defined in recognizer.cc.
  struct QueryEvidence;  // every view the queries reached, with its summed evidence
  struct Candidates;     // those views scored, and what verification learned of them
  // Step 2: the whole crop and each cluster (indices into `words`) query the index.
  QueryEvidence QueryIndex(const std::vector<uint32_t>& words,
                           const std::vector<std::vector<int>>& clusters,
                           const RecognizerOptions& options,
                           const std::function<bool(uint64_t view_id)>& view_filter) const;
  // Step 3: views by normalized evidence, best first; appends one detection per object.
  Candidates Vote(const QueryEvidence& evidence, std::vector<Detection>* objects) const;
  // Step 4: the best views verified, at most 2 per object.
  absl::Status Verify(const FeatureSet& query, const RecognizerOptions& options,
                      Candidates* candidates, std::vector<Detection>* objects) const;
  // Step 4, for a crop no object has decided: the best few verified again, exhaustively.
  absl::Status SecondLook(const FeatureSet& query, const RecognizerOptions& options,
                          Candidates* candidates, Recognition* out) const;
  // One view verified; its object's detection keeps the better evidence (see recognizer.cc).
  absl::Status VerifyCandidate(const FeatureSet& query, uint64_t view_id,
                               const VerificationOptions& verification, bool by_confidence,
                               Candidates* candidates, std::vector<Detection>* objects) const;
  // Step 5: the ranked views, each object's confidence, the order of objects and the verdict.
  void Decide(const Candidates& candidates, const RecognizerOptions& options,
              Recognition* out) const;

  std::shared_ptr<const VocabularyTree> tree_;
  std::unique_ptr<InvertedIndex> index_;
  ModelOptions options_;
  std::map<uint64_t, View> views_;
  std::vector<std::string> labels_;
  std::unordered_map<std::string, uint32_t> label_ids_;
  ConfidenceModel calibration_;
  uint64_t next_view_id_ = 1;
  FeatureLoader loader_;
  size_t num_external_ = 0;
};

}  // namespace odu::core
