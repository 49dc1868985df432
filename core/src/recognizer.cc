#include "odu/core/recognizer.h"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <unordered_map>

#include "absl/strings/str_cat.h"
#include "odu/core/training_sample.h"

namespace odu::core {

absl::Status RecognizerOptions::Validate() const {
  if (absl::Status s = clusters.Validate(); !s.ok()) return s;
  if (absl::Status s = verification.Validate(); !s.ok()) return s;
  if (votes_per_query < 1 || votes_per_query > 1000) {
    return absl::InvalidArgumentError(
        absl::StrCat("votes_per_query must be in [1, 1000], got ", votes_per_query));
  }
  if (verify_top < 0 || verify_top > 200) {
    return absl::InvalidArgumentError(
        absl::StrCat("verify_top must be in [0, 200], got ", verify_top));
  }
  if (!(min_confidence >= 0 && min_confidence <= 1)) {
    return absl::InvalidArgumentError(
        absl::StrCat("min_confidence must be in [0, 1], got ", min_confidence));
  }
  if (refine_top < 0 || refine_top > 100) {
    return absl::InvalidArgumentError(
        absl::StrCat("refine_top must be in [0, 100], got ", refine_top));
  }
  if (refine_match_depth < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("refine_match_depth must be >= 0, got ", refine_match_depth));
  }
  if (!(refine_min_confidence >= 0 && refine_min_confidence <= 1)) {
    return absl::InvalidArgumentError(
        absl::StrCat("refine_min_confidence must be in [0, 1], got ", refine_min_confidence));
  }
  if (top_n < 1 || top_n > 100) {
    return absl::InvalidArgumentError(absl::StrCat("top_n must be in [1, 100], got ", top_n));
  }
  return absl::OkStatus();
}

Model::Model(std::shared_ptr<const VocabularyTree> tree, std::unique_ptr<InvertedIndex> index,
             const ModelOptions& options)
    : tree_(std::move(tree)), index_(std::move(index)), options_(options) {}

absl::StatusOr<std::unique_ptr<Model>> Model::Create(std::shared_ptr<const VocabularyTree> tree,
                                                     const ModelOptions& options) {
  if (tree == nullptr) return absl::InvalidArgumentError("no vocabulary tree");
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (tree->feature_options_hash() != options.features.Hash()) {
    return absl::FailedPreconditionError(absl::StrCat(
        "the vocabulary tree was built for feature options with hash ",
        absl::Hex(tree->feature_options_hash()), ", but the model uses hash ",
        absl::Hex(options.features.Hash()), ": rebuild the tree with these feature options"));
  }
  absl::StatusOr<std::unique_ptr<InvertedIndex>> index =
      InvertedIndex::Create(tree->NumWords(), options.index);
  if (!index.ok()) return index.status();
  return std::unique_ptr<Model>(new Model(std::move(tree), *std::move(index), options));
}

absl::StatusOr<std::unique_ptr<Model>> Model::Build(std::vector<LabelledFeatures> views,
                                                    const ModelOptions& options,
                                                    const ProgressCallback& progress,
                                                    const std::atomic<bool>* cancel) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  if (views.empty()) return absl::InvalidArgumentError("cannot build a model from no views");
  size_t total = 0;
  for (const LabelledFeatures& v : views) total += v.features.size();
  if (total == 0) return absl::InvalidArgumentError("the views have no keypoints at all");
  // An even subsample, in the views' canonical order: the same views in another order train
  // the same tree (training_sample.h).
  std::vector<uint64_t> keys;
  std::vector<int> rows;
  keys.reserve(views.size());
  rows.reserve(views.size());
  for (const LabelledFeatures& v : views) {
    keys.push_back(DescriptorKey(v.features.descriptors));
    rows.push_back(v.features.descriptors.rows);
  }
  absl::StatusOr<TrainingSample> sample =
      TrainingSample::Create(keys, rows, static_cast<size_t>(options.max_training_descriptors));
  if (!sample.ok()) return sample.status();
  for (size_t i = 0; i < views.size(); ++i) {
    if (absl::Status s = sample->Take(i, views[i].features.descriptors); !s.ok()) return s;
  }
  cv::Mat training = sample->Finish();
  VocabularyTree::ProgressCallback tree_progress;
  if (progress) tree_progress = [&](uint64_t d, uint64_t t) { progress("tree", d, t); };
  absl::StatusOr<std::unique_ptr<VocabularyTree>> tree =
      VocabularyTree::Build(training, options.tree, options.features.Hash(), tree_progress, cancel);
  if (!tree.ok()) return tree.status();
  absl::StatusOr<std::unique_ptr<Model>> model =
      Create(std::shared_ptr<const VocabularyTree>(*std::move(tree)), options);
  if (!model.ok()) return model.status();
  for (size_t i = 0; i < views.size(); ++i) {
    if (cancel != nullptr && cancel->load()) return absl::CancelledError("model build cancelled");
    if (views[i].features.size() == 0) continue;  // a view without texture adds nothing
    absl::StatusOr<uint64_t> id =
        (*model)->AddView(views[i].label, std::move(views[i].features), i + 1);
    if (!id.ok()) return id.status();
    if (progress) progress("index", i + 1, views.size());
  }
  (*model)->index_->RefreshIdf();
  return model;
}

uint32_t Model::InternLabel(const std::string& label) {
  auto [it, inserted] = label_ids_.try_emplace(label, static_cast<uint32_t>(labels_.size()));
  if (inserted) labels_.push_back(label);
  return it->second;
}

absl::StatusOr<uint32_t> Model::ObjectId(const std::string& label) const {
  auto it = label_ids_.find(label);
  if (it == label_ids_.end()) return absl::NotFoundError(absl::StrCat("no object \"", label, "\""));
  return it->second;
}

absl::StatusOr<uint64_t> Model::AddView(const std::string& label, Features features,
                                        uint64_t view_id) {
  if (label.empty()) return absl::InvalidArgumentError("view label is empty");
  if (features.size() == 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("view of \"", label, "\" has no keypoints (an untextured image?)"));
  }
  if (features.descriptors.rows != static_cast<int>(features.size()) ||
      features.descriptors.cols != kDescriptorSize || features.descriptors.type() != CV_8UC1) {
    return absl::InvalidArgumentError(absl::StrCat(
        "view descriptors are ", features.descriptors.rows, "x", features.descriptors.cols,
        " of type ", features.descriptors.type(), ", expected ", features.size(), "x128 CV_8UC1"));
  }
  std::vector<uint32_t> words = tree_->QuantizeAll(features.descriptors);
  return AddQuantizedView(label, std::move(features), std::move(words), view_id);
}

absl::StatusOr<uint64_t> Model::AddQuantizedView(const std::string& label, Features features,
                                                 std::vector<uint32_t> words, uint64_t view_id) {
  if (label.empty()) return absl::InvalidArgumentError("view label is empty");
  if (words.size() != features.size()) {
    return absl::InvalidArgumentError(
        absl::StrCat("view has ", features.size(), " keypoints but ", words.size(), " words"));
  }
  if (view_id == 0) view_id = next_view_id_;
  if (views_.count(view_id) != 0) {
    return absl::AlreadyExistsError(absl::StrCat("view ", view_id, " exists"));
  }
  if (absl::Status s = index_->Add(view_id, words); !s.ok()) return s;
  View v;
  v.id = view_id;
  v.object_id = InternLabel(label);
  v.features = std::move(features);
  v.words = std::move(words);
  views_.emplace(view_id, std::move(v));
  next_view_id_ = std::max(next_view_id_, view_id + 1);
  return view_id;
}

absl::StatusOr<uint64_t> Model::AddExternalView(const std::string& label,
                                                std::vector<uint32_t> words, uint64_t view_id) {
  if (!loader_) {
    return absl::FailedPreconditionError("external view without a feature loader");
  }
  if (label.empty()) return absl::InvalidArgumentError("view label is empty");
  if (words.empty()) {
    return absl::InvalidArgumentError(absl::StrCat("view of \"", label, "\" has no words"));
  }
  if (view_id == 0) view_id = next_view_id_;
  if (views_.count(view_id) != 0) {
    return absl::AlreadyExistsError(absl::StrCat("view ", view_id, " exists"));
  }
  if (absl::Status s = index_->Add(view_id, words); !s.ok()) return s;
  InsertExternal(label, view_id);
  return view_id;
}

absl::Status Model::AddExternalViews(const std::vector<ExternalView>& views) {
  if (!loader_) {
    return absl::FailedPreconditionError("external views without a feature loader");
  }
  std::vector<InvertedIndex::Document> docs;
  docs.reserve(views.size());
  for (const ExternalView& v : views) {
    if (v.label.empty()) {
      return absl::InvalidArgumentError(absl::StrCat("view ", v.view_id, " has an empty label"));
    }
    if (v.view_id == 0) {
      return absl::InvalidArgumentError(absl::StrCat("view of \"", v.label, "\" has id 0"));
    }
    if (views_.count(v.view_id) != 0) {
      return absl::AlreadyExistsError(absl::StrCat("view ", v.view_id, " exists"));
    }
    // Empty words, out-of-range words and ids twice in the batch: the index says so.
    docs.push_back({v.view_id, v.words});
  }
  if (absl::Status s = index_->AddBatch(docs); !s.ok()) return s;
  for (const ExternalView& ev : views) InsertExternal(ev.label, ev.view_id);
  return absl::OkStatus();
}

void Model::InsertExternal(const std::string& label, uint64_t view_id) {
  View v;
  v.id = view_id;
  v.object_id = InternLabel(label);
  v.external = true;  // its words stay with the loader
  views_.emplace(view_id, std::move(v));
  ++num_external_;
  next_view_id_ = std::max(next_view_id_, view_id + 1);
}

absl::Status Model::RemoveView(uint64_t view_id) {
  auto it = views_.find(view_id);
  if (it == views_.end()) return absl::NotFoundError(absl::StrCat("no view ", view_id));
  if (absl::Status s = index_->Remove(view_id); !s.ok()) return s;
  if (it->second.external) --num_external_;
  views_.erase(it);
  return absl::OkStatus();
}

size_t Model::MemoryBytes() const {
  size_t bytes = tree_->MemoryBytes() + index_->MemoryBytes();
  for (const auto& [id, v] : views_) {
    bytes += sizeof(View) + v.features.keypoints.capacity() * sizeof(Keypoint) +
             v.features.descriptors.total() + v.words.capacity() * sizeof(uint32_t);
  }
  return bytes;
}

absl::StatusOr<Recognition> Model::Recognize(const cv::Mat& image, const RecognizerOptions& options,
                                             const Clock* clock) const {
  const double t0 = clock != nullptr ? clock->NowMs() : 0;
  absl::StatusOr<Features> features = ExtractFeatures(image, options_.features);
  if (!features.ok()) return features.status();
  const double t1 = clock != nullptr ? clock->NowMs() : 0;
  absl::StatusOr<Recognition> r = RecognizeFeatures(*std::move(features), options, clock);
  if (r.ok()) {
    r->times.features_ms = t1 - t0;
    r->times.total_ms += t1 - t0;
  }
  return r;
}

absl::StatusOr<Recognition> Model::RecognizeFeatures(Features features,
                                                     const RecognizerOptions& options,
                                                     const Clock* clock) const {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  return Run(std::move(features), options, nullptr, clock);
}

namespace {

// Stronger evidence first: more inliers, then the higher retrieval score, then the lower object
// id (a total order, so that results do not depend on the order candidates arrived in).
bool StrongerEvidence(const Detection& a, const Detection& b) {
  if (a.inliers != b.inliers) return a.inliers > b.inliers;
  if (a.score != b.score) return a.score > b.score;
  return a.object_id < b.object_id;
}

struct ViewEvidence {
  double sum = 0;
  std::vector<int> clusters;
};

struct ScoredView {
  uint64_t view;
  uint32_t object;
  double score;  // normalized evidence
};

}  // namespace

struct Model::QueryEvidence {
  std::unordered_map<uint64_t, ViewEvidence> views;
  int num_queries = 0;
};

struct Model::Candidates {
  std::vector<ScoredView> scored;                  // by normalized evidence, best first
  std::unordered_map<uint32_t, size_t> det_of;     // object id -> index of its detection
  std::unordered_map<uint64_t, int> view_inliers;  // the most inliers of each verified view
};

absl::StatusOr<Recognition> Model::Run(Features features, const RecognizerOptions& options,
                                       const std::function<bool(uint64_t)>& view_filter,
                                       const Clock* clock) const {
  auto now = [clock] { return clock != nullptr ? clock->NowMs() : 0.0; };
  const double t_start = now();
  Recognition out;
  out.num_keypoints = static_cast<int>(features.size());
  out.features = std::move(features);
  const Features& q = out.features;
  if (q.size() == 0) return out;
  if (q.descriptors.cols != kDescriptorSize || q.descriptors.type() != CV_8UC1 ||
      q.descriptors.rows != static_cast<int>(q.size())) {
    return absl::InvalidArgumentError("query descriptors must be Nx128 CV_8UC1");
  }

  const std::vector<uint32_t> words = tree_->QuantizeAll(q.descriptors);
  const double t_quant = now();

  if (options.use_clusters) {
    out.radius = AdaptiveRadius(out.num_keypoints, std::hypot(q.image_width, q.image_height),
                                options.clusters);
    out.clusters = ClusterKeypoints(q.keypoints, out.radius, options.clusters);
  }
  const double t_cluster = now();

  const QueryEvidence evidence = QueryIndex(words, out.clusters, options, view_filter);
  const double t_query = now();

  Candidates candidates = Vote(evidence, &out.objects);
  const FeatureSet query_set{q.keypoints, &q.descriptors, words, q.image_width, q.image_height};
  if (options.verify && options.verify_top > 0) {
    if (absl::Status s = Verify(query_set, options, &candidates, &out.objects); !s.ok()) return s;
    if (absl::Status s = SecondLook(query_set, options, &candidates, &out); !s.ok()) return s;
  }
  const double t_verify = now();
  Decide(candidates, options, &out);

  out.times.quantize_ms = t_quant - t_start;
  out.times.cluster_ms = t_cluster - t_quant;
  out.times.query_ms = t_query - t_cluster;
  out.times.verify_ms = t_verify - t_query;
  out.times.total_ms = now() - t_start;
  return out;
}

Model::QueryEvidence Model::QueryIndex(const std::vector<uint32_t>& words,
                                       const std::vector<std::vector<int>>& clusters,
                                       const RecognizerOptions& options,
                                       const std::function<bool(uint64_t)>& view_filter) const {
  auto allowed = [&](uint64_t view_id) {
    if (view_filter && !view_filter(view_id)) return false;
    if (options.scope) {
      auto it = views_.find(view_id);
      return it != views_.end() && options.scope(it->second.object_id);
    }
    return true;
  };
  const bool filtered = view_filter != nullptr || options.scope != nullptr;
  QueryEvidence evidence;
  auto run_query = [&](std::span<const uint32_t> query_words, int cluster) {
    std::vector<InvertedIndex::Hit> hits =
        index_->Query(query_words, static_cast<size_t>(options.votes_per_query),
                      filtered ? std::function<bool(uint64_t)>(allowed) : nullptr);
    ++evidence.num_queries;
    for (const InvertedIndex::Hit& h : hits) {
      ViewEvidence& e = evidence.views[h.doc_id];
      e.sum += 2.0 - h.distance;
      if (cluster >= 0) e.clusters.push_back(cluster);
    }
  };
  if (options.whole_image || clusters.empty()) run_query(words, -1);
  std::vector<uint32_t> cluster_words;
  for (size_t c = 0; c < clusters.size(); ++c) {
    cluster_words.clear();
    for (int i : clusters[c]) cluster_words.push_back(words[i]);
    run_query(cluster_words, static_cast<int>(c));
  }
  return evidence;
}

Model::Candidates Model::Vote(const QueryEvidence& evidence,
                              std::vector<Detection>* objects) const {
  Candidates candidates;
  std::vector<ScoredView>& scored = candidates.scored;
  scored.reserve(evidence.views.size());
  for (const auto& [view_id, e] : evidence.views) {
    scored.push_back({view_id, views_.at(view_id).object_id, e.sum / evidence.num_queries});
  }
  std::sort(scored.begin(), scored.end(), [](const ScoredView& a, const ScoredView& b) {
    return a.score != b.score ? a.score > b.score : a.view < b.view;
  });

  // One detection per object; its score is that of its best view.
  std::unordered_map<uint32_t, size_t>& det_of = candidates.det_of;
  for (const ScoredView& s : scored) {
    if (det_of.count(s.object) != 0) continue;
    det_of[s.object] = objects->size();
    Detection d;
    d.object_id = s.object;
    d.label = labels_[s.object];
    d.best_view = s.view;
    d.score = s.score;
    objects->push_back(std::move(d));
  }
  for (const auto& [view_id, e] : evidence.views) {
    Detection& d = (*objects)[det_of.at(views_.at(view_id).object_id)];
    d.clusters.insert(d.clusters.end(), e.clusters.begin(), e.clusters.end());
  }
  for (Detection& d : *objects) {
    std::sort(d.clusters.begin(), d.clusters.end());
    d.clusters.erase(std::unique(d.clusters.begin(), d.clusters.end()), d.clusters.end());
  }
  return candidates;
}

absl::Status Model::Verify(const FeatureSet& query, const RecognizerOptions& options,
                           Candidates* candidates, std::vector<Detection>* objects) const {
  std::unordered_map<uint32_t, int> per_object;
  int verified = 0;
  for (const ScoredView& s : candidates->scored) {
    if (verified >= options.verify_top) break;
    if (per_object[s.object]++ >= 2) continue;
    ++verified;
    if (absl::Status st =
            VerifyCandidate(query, s.view, options.verification, false, candidates, objects);
        !st.ok()) {
      return st;
    }
  }
  return absl::OkStatus();
}

absl::Status Model::SecondLook(const FeatureSet& query, const RecognizerOptions& options,
                               Candidates* candidates, Recognition* out) const {
  // (Verification clamps the depth to the tree's: equal clamped depths would repeat the pass.)
  const int levels = tree_->levels();
  if (options.refine_top <= 0 ||
      std::min(options.refine_match_depth, levels) ==
          std::min(options.verification.match_depth, levels) ||
      out->objects.empty()) {
    return absl::OkStatus();
  }
  double best = 0;
  for (const Detection& d : out->objects) {
    best = std::max(best, calibration_.Predict({d.inliers, d.matches}));
  }
  const bool undecided = best < options.min_confidence && best >= options.refine_min_confidence;
  if (!undecided) return absl::OkStatus();
  // The refine_top objects with the most inliers (then the best score).
  std::vector<Detection*> order;
  for (Detection& d : out->objects) order.push_back(&d);
  const size_t n = std::min(order.size(), static_cast<size_t>(options.refine_top));
  std::partial_sort(
      order.begin(), order.begin() + n, order.end(),
      [](const Detection* a, const Detection* b) { return StrongerEvidence(*a, *b); });
  VerificationOptions fine = options.verification;
  fine.match_depth = options.refine_match_depth;
  // A small query was already matched exhaustively in the first pass
  // (VerificationOptions::exhaustive_query_features): a view verified there would give the same
  // result again, which cannot replace the detection's evidence.
  const bool first_pass_exhaustive =
      MatchesExhaustively(query.keypoints.size(), options.verification);
  for (size_t k = 0; k < n; ++k) {
    if (first_pass_exhaustive && candidates->view_inliers.count(order[k]->best_view) != 0) {
      continue;
    }
    // Its view with the most inliers, else its best-scored one.
    if (absl::Status st =
            VerifyCandidate(query, order[k]->best_view, fine, true, candidates, &out->objects);
        !st.ok()) {
      return st;
    }
  }
  out->refined = static_cast<int>(n);
  return absl::OkStatus();
}

// With `by_confidence` (the second look) a new result replaces the detection's evidence only
// when it gives a higher confidence: exhaustive matching finds more matches, which lowers the
// inlier ratio, so more inliers alone need not mean stronger evidence. Without it the detection
// keeps the view with the most inliers.
absl::Status Model::VerifyCandidate(const FeatureSet& query, uint64_t view_id,
                                    const VerificationOptions& verification, bool by_confidence,
                                    Candidates* candidates, std::vector<Detection>* objects) const {
  const View& v = views_.at(view_id);
  std::shared_ptr<const ExternalViewData> loaded;
  if (v.external) {
    absl::StatusOr<std::shared_ptr<const ExternalViewData>> f = loader_(view_id);
    if (!f.ok()) {
      return absl::Status(f.status().code(),
                          absl::StrCat("features of view ", view_id, ": ", f.status().message()));
    }
    loaded = *std::move(f);
    if (loaded == nullptr || loaded->features.size() != loaded->words.size() ||
        loaded->features.descriptors.rows != static_cast<int>(loaded->words.size())) {
      return absl::DataLossError(
          absl::StrCat("features of view ", view_id, " have ", loaded ? loaded->features.size() : 0,
                       " keypoints, its words ", loaded ? loaded->words.size() : 0));
    }
  }
  const Features& vf = v.external ? loaded->features : v.features;
  const FeatureSet view_set{vf.keypoints, &vf.descriptors, v.external ? loaded->words : v.words,
                            vf.image_width, vf.image_height};
  VerificationResult r = VerifyView(query, {}, view_set, *tree_, verification);
  int& best_for_view = candidates->view_inliers[view_id];
  best_for_view = std::max(best_for_view, r.inliers);
  Detection& d = (*objects)[candidates->det_of.at(v.object_id)];
  const bool better = by_confidence
                          ? r.inliers > 0 && calibration_.Predict({r.inliers, r.matches}) >
                                                 calibration_.Predict({d.inliers, d.matches})
                          : r.inliers > d.inliers || (d.inliers == 0 && r.matches > d.matches);
  if (better) {
    d.inliers = r.inliers;
    d.matches = r.matches;
    if (r.inliers > 0) {
      d.best_view = view_id;
      d.box = r.box;
      d.outline = r.corners;
      d.matched = std::move(r.inlier_query_indices);
    }
  }
  return absl::OkStatus();
}

void Model::Decide(const Candidates& candidates, const RecognizerOptions& options,
                   Recognition* out) const {
  out->views.reserve(candidates.scored.size());
  for (const ScoredView& s : candidates.scored) {
    auto it = candidates.view_inliers.find(s.view);
    out->views.push_back(
        {s.view, s.object, s.score, it == candidates.view_inliers.end() ? 0 : it->second});
  }
  // Verified views first, by inliers; then the rest by retrieval score (a few chance inliers
  // say less than a high score).
  const int min_inliers = options.verification.min_inliers;
  std::stable_sort(out->views.begin(), out->views.end(),
                   [min_inliers](const RankedView& a, const RankedView& b) {
                     const int va = a.inliers >= min_inliers ? a.inliers : 0;
                     const int vb = b.inliers >= min_inliers ? b.inliers : 0;
                     return va > vb;
                   });

  for (Detection& d : out->objects) {
    d.confidence = calibration_.Predict({d.inliers, d.matches});
    d.accepted = d.confidence >= options.min_confidence;
  }
  // Accepted objects first; within each group by inliers, then retrieval score. Ordering by
  // confidence instead gave a top-candidate recall of 0.49 against 0.60 on grocery-packages
  // queries-val: the calibrated model weighs the inlier ratio, which on a handful of chance
  // matches says little.
  std::sort(out->objects.begin(), out->objects.end(), [](const Detection& a, const Detection& b) {
    if (a.accepted != b.accepted) return a.accepted;
    return StrongerEvidence(a, b);
  });
  if (static_cast<int>(out->objects.size()) > options.top_n) out->objects.resize(options.top_n);
  out->unknown = out->objects.empty() || !out->objects.front().accepted;
}

absl::StatusOr<size_t> Model::Calibrate(const std::vector<CalibrationQuery>& queries,
                                        const RecognizerOptions& options) {
  if (absl::Status s = options.Validate(); !s.ok()) return s;
  RecognizerOptions opts = options;
  opts.top_n = 100;
  std::unordered_map<uint32_t, int> views_per_object;
  for (const auto& [id, v] : views_) views_per_object[v.object_id]++;
  std::vector<ConfidenceModel::Sample> samples;
  // Each sample is the answer that would be returned: the candidate with the most inliers
  // (then the best score), as raw evidence. The calibration still plays a part through the
  // second look (RecognizerOptions::refine_top), which it decides; so that the result does not
  // depend on what the model was calibrated on before, a first fit starts from the uncalibrated
  // prior and a second fit is made with the second look decided by the first.
  // (StrongerEvidence's order, but of exact ties the first in the result's order.)
  auto add_strongest = [&samples](const Recognition& r, uint32_t truth, bool known) {
    const Detection* top = nullptr;
    for (const Detection& d : r.objects) {
      if (top == nullptr || d.inliers > top->inliers ||
          (d.inliers == top->inliers && d.score > top->score)) {
        top = &d;
      }
    }
    if (top != nullptr) {
      samples.push_back({{top->inliers, top->matches}, known && top->object_id == truth});
    }
  };
  auto collect = [&]() -> absl::Status {
    for (const CalibrationQuery& cq : queries) {
      if (cq.label.empty()) {  // a photo of something not in the catalog
        absl::StatusOr<Recognition> r = Run(cq.features, opts, nullptr, nullptr);
        if (!r.ok()) return r.status();
        add_strongest(*r, 0, false);
        continue;
      }
      absl::StatusOr<uint32_t> object = ObjectId(cq.label);
      if (!object.ok()) continue;  // its views had no keypoints: nothing to calibrate against
      const uint64_t source = cq.source_view;
      const bool leave_one_out =
          source != 0 && views_.count(source) != 0 && views_per_object[*object] >= 2;
      std::function<bool(uint64_t)> known_filter;
      if (leave_one_out) known_filter = [source](uint64_t v) { return v != source; };
      absl::StatusOr<Recognition> known = Run(cq.features, opts, known_filter, nullptr);
      if (!known.ok()) return known.status();
      add_strongest(*known, *object, true);
      const uint32_t excluded = *object;
      absl::StatusOr<Recognition> unknown = Run(
          cq.features, opts,
          [this, excluded](uint64_t v) { return views_.at(v).object_id != excluded; }, nullptr);
      if (!unknown.ok()) return unknown.status();
      add_strongest(*unknown, excluded, false);
    }
    return absl::OkStatus();
  };
  const ConfidenceModel previous = calibration_;
  calibration_ = ConfidenceModel();  // the prior
  const int passes = opts.refine_top > 0 ? 2 : 1;
  for (int pass = 0; pass < passes; ++pass) {
    samples.clear();
    absl::Status collected = collect();
    absl::StatusOr<ConfidenceModel> fitted =
        collected.ok() ? ConfidenceModel::Fit(samples) : absl::StatusOr<ConfidenceModel>(collected);
    if (!fitted.ok()) {
      calibration_ = previous;
      return fitted.status();
    }
    calibration_ = *fitted;
  }
  return samples.size();
}

}  // namespace odu::core
