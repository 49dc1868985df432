// What library.cc and retrain.cc share: the snapshot, the feature cache, small helpers.
#pragma once

#include <atomic>
#include <chrono>
#include <list>
#include <memory>
#include <string>
#include <utility>

#include "absl/container/flat_hash_map.h"
#include "absl/status/status.h"
#include "absl/strings/str_cat.h"
#include "odu/library/library.h"

namespace odu::library {

inline int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

inline double NowSeconds() {
  return std::chrono::duration<double>(std::chrono::steady_clock::now().time_since_epoch()).count();
}

// `s` with `what: ` before its message (OK stays OK).
inline absl::Status Annotate(const absl::Status& s, const std::string& what) {
  if (s.ok()) return s;
  return absl::Status(s.code(), absl::StrCat(what, ": ", std::string(s.message())));
}

// One model version as served. Immutable but for the model's index (views added and deleted),
// which `mu` guards: Recognize reads it under a ReaderLock, AddView and deletes write it under a
// WriterLock. What a call needs without the lock (the feature options, the tree for
// quantizing) is copied out at construction.
struct Library::Snapshot {
  Snapshot(int64_t version, const ModelInfo& info, std::unique_ptr<core::Model> m)
      : version(version),
        info(info),
        options(m->options()),
        feature_hash(m->options().features.Hash()),
        tree(m->shared_tree()),
        model(std::move(m)) {}

  const int64_t version;
  const ModelInfo info;
  const core::ModelOptions options;
  const uint64_t feature_hash;
  const std::shared_ptr<const core::VocabularyTree> tree;
  mutable core::FairSharedMutex mu;
  const std::unique_ptr<core::Model> model ABSL_PT_GUARDED_BY(mu);
  // Set once a newer model replaced this one: its release then deletes this model's words.
  std::atomic<bool> retired{false};
};

// LRU of what verification reads of a view from the store (features and words), keyed by
// (model id, view id): a view's words differ between models.
class Library::FeatureCache {
 public:
  explicit FeatureCache(size_t capacity) : capacity_(capacity) {}
  std::shared_ptr<const core::ExternalViewData> Get(int64_t model, uint64_t id) {
    const Key key{static_cast<uint64_t>(model), id};
    core::MutexLock lock(&mu_);
    auto it = map_.find(key);
    if (it == map_.end()) return nullptr;
    lru_.splice(lru_.begin(), lru_, it->second);
    return it->second->second;
  }
  void Put(int64_t model, uint64_t id, std::shared_ptr<const core::ExternalViewData> d) {
    if (capacity_ == 0) return;
    const Key key{static_cast<uint64_t>(model), id};
    core::MutexLock lock(&mu_);
    if (map_.contains(key)) return;
    lru_.emplace_front(key, std::move(d));
    map_[key] = lru_.begin();
    while (lru_.size() > capacity_) {
      map_.erase(lru_.back().first);
      lru_.pop_back();
    }
  }
  void Erase(uint64_t id) {
    core::MutexLock lock(&mu_);
    for (auto it = lru_.begin(); it != lru_.end();) {
      if (it->first.second == id) {
        map_.erase(it->first);
        it = lru_.erase(it);
      } else {
        ++it;
      }
    }
  }

 private:
  using Key = std::pair<uint64_t, uint64_t>;
  using Entry = std::pair<Key, std::shared_ptr<const core::ExternalViewData>>;
  const size_t capacity_;
  core::Mutex mu_;
  std::list<Entry> lru_ ABSL_GUARDED_BY(mu_);
  absl::flat_hash_map<Key, std::list<Entry>::iterator> map_ ABSL_GUARDED_BY(mu_);
};

}  // namespace odu::library
