#include "tree_kmeans.h"

#include <algorithm>
#include <cstring>

namespace odu::core::internal {
namespace {

// SplitMix64 (Steele, Lea & Flood 2014): tiny, fully specified, so identical on every platform,
// unlike the std:: distributions.
uint64_t Mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
  z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
  return z ^ (z >> 31);
}

class SplitMix64 {
 public:
  explicit SplitMix64(uint64_t state) : state_(state) {}
  uint64_t Next() { return Mix64(state_ += 0x9e3779b97f4a7c15ULL); }

 private:
  uint64_t state_;
};

// Each node draws from its own stream, keyed by its breadth-first id, so the order in which
// threads split nodes cannot change the draws. Mixing twice keeps streams of neighbouring ids
// from being shifted copies of each other.
uint64_t NodeSeed(uint64_t seed, uint32_t node_id) {
  return Mix64(Mix64(seed + 0x9e3779b97f4a7c15ULL) ^ node_id);
}

}  // namespace

bool NodeSplitter::SplitNode(uint32_t* index, uint32_t n, uint32_t node_id, ThreadPool* pool,
                             std::span<Accumulator> accs, Scratch& s, Split* out) const {
  out->num_children = 0;
  const int k_max = options_.branching;
  if (n < static_cast<uint32_t>(k_max)) return true;
  NodeRun run(n, k_max, pool, accs, s, x_);
  if (node_id != 0) GatherRows(index, run);
  s.labels.resize(n);
  s.dist.resize(n);
  s.chunk_sums.assign(run.num_chunks, 0);
  if (!Seed(node_id, run)) return false;
  if (run.num_centres < 2) return true;  // all descriptors identical

  Assign(/*full=*/true, run);
  for (int iteration = 0; iteration < options_.max_iterations; ++iteration) {
    if (Cancelled()) return false;
    const bool reseeded = UpdateCentres(run);
    if (run.num_centres < 2) return true;
    // After a reseed or drop the labels no longer index the centres: count from scratch.
    const bool changed = Assign(/*full=*/reseeded, run);
    if (!changed && !reseeded) break;
  }
  Partition(index, run, out);
  return true;
}

void NodeSplitter::ForChunks(
    const NodeRun& run,
    const std::function<void(uint32_t begin, uint32_t end, int worker)>& f) const {
  auto task = [&](uint32_t c, int worker) {
    f(c * kChunk, std::min(run.n, (c + 1) * kChunk), worker);
  };
  if (run.pool == nullptr) {
    for (uint32_t c = 0; c < run.num_chunks; ++c) task(c, 0);
  } else {
    run.pool->ParallelFor(run.num_chunks,
                          [&](size_t c, int worker) { task(static_cast<uint32_t>(c), worker); });
  }
}

void NodeSplitter::GatherRows(const uint32_t* index, NodeRun& run) const {
  Scratch& s = run.s;
  s.rows.resize(static_cast<size_t>(run.n) * kDim);
  ForChunks(run, [&](uint32_t begin, uint32_t end, int) {
    for (uint32_t i = begin; i < end; ++i) {
      std::memcpy(s.rows.data() + static_cast<size_t>(i) * kDim, x_.Row(index[i]), kDim);
    }
  });
  run.pts = DescriptorView{s.rows.data(), static_cast<size_t>(kDim)};
}

bool NodeSplitter::Seed(uint32_t node_id, NodeRun& run) const {
  Scratch& s = run.s;
  const DescriptorView& pts = run.pts;
  std::vector<uint8_t>& centres = run.centres;
  const uint32_t n = run.n;
  const int k_max = options_.branching;
  SplitMix64 rng(NodeSeed(options_.seed, node_id));
  const uint32_t first = static_cast<uint32_t>(rng.Next() % n);
  std::memcpy(centres.data(), pts.Row(first), kDim);
  ForChunks(run, [&](uint32_t begin, uint32_t end, int) {
    uint64_t sum = 0;
    for (uint32_t i = begin; i < end; ++i) {
      s.dist[i] = kernels_.l2sq(pts.Row(i), centres.data());
      sum += s.dist[i];
    }
    s.chunk_sums[begin / kChunk] = sum;
  });
  int num_centres = 1;
  for (; num_centres < k_max; ++num_centres) {
    if (Cancelled()) return false;
    uint64_t total = 0;
    for (uint64_t c : s.chunk_sums) total += c;
    if (total == 0) break;  // every point equals a centre already
    const uint64_t r = rng.Next() % total;
    // First point whose cumulative weight exceeds r; it has a nonzero weight.
    uint64_t acc = 0;
    uint32_t c = 0;
    while (acc + s.chunk_sums[c] <= r) acc += s.chunk_sums[c++];
    uint32_t pick = c * kChunk;
    while (acc + s.dist[pick] <= r) acc += s.dist[pick++];
    uint8_t* centre = centres.data() + static_cast<size_t>(num_centres) * kDim;
    std::memcpy(centre, pts.Row(pick), kDim);
    ForChunks(run, [&](uint32_t begin, uint32_t end, int) {
      uint64_t sum = 0;
      for (uint32_t i = begin; i < end; ++i) {
        s.dist[i] = std::min(s.dist[i], kernels_.l2sq(pts.Row(i), centre));
        sum += s.dist[i];
      }
      s.chunk_sums[begin / kChunk] = sum;
    });
  }
  run.num_centres = num_centres;
  return true;
}

bool NodeSplitter::Assign(bool full, NodeRun& run) const {
  Scratch& s = run.s;
  const DescriptorView& pts = run.pts;
  const std::vector<uint8_t>& centres = run.centres;
  const int num_centres = run.num_centres;
  uint32_t(&norms)[kMaxBranching] = run.norms;
  std::vector<uint64_t>& sums = run.sums;
  std::vector<uint32_t>& counts = run.counts;
  const size_t sums_size = static_cast<size_t>(num_centres) * kDim;
  for (int k = 0; k < num_centres; ++k) {
    norms[k] = internal::SquaredNorm(centres.data() + static_cast<size_t>(k) * kDim);
  }
  for (Accumulator& a : run.accs) {
    a.sums.assign(sums_size, 0);
    a.counts.assign(num_centres, 0);
    a.changed = full;
  }
  ForChunks(run, [&](uint32_t begin, uint32_t end, int worker) {
    Accumulator& a = run.accs[worker];
    for (uint32_t i = begin; i < end; ++i) {
      const uint8_t* p = pts.Row(i);
      uint32_t d;
      const int k = kernels_.nearest(p, centres.data(), norms, num_centres, &d);
      s.dist[i] = d;
      const int old = s.labels[i];
      if (!full) {
        if (old == k) continue;
        a.changed = true;
        --a.counts[old];
        int64_t* sum = a.sums.data() + static_cast<size_t>(old) * kDim;
        for (int j = 0; j < kDim; ++j) sum[j] -= p[j];
      }
      s.labels[i] = static_cast<uint8_t>(k);
      ++a.counts[k];
      int64_t* sum = a.sums.data() + static_cast<size_t>(k) * kDim;
      for (int j = 0; j < kDim; ++j) sum[j] += p[j];
    }
  });
  if (full) {
    sums.assign(sums_size, 0);
    counts.assign(num_centres, 0);
  }
  // Exact integers (the wrap-around of the unsigned adds cancels out), so neither the
  // merge order nor the split into chunks can change the result.
  bool changed = false;
  for (const Accumulator& a : run.accs) {
    for (size_t j = 0; j < sums_size; ++j) sums[j] += static_cast<uint64_t>(a.sums[j]);
    for (int k = 0; k < num_centres; ++k) {
      counts[k] = static_cast<uint32_t>(counts[k] + a.counts[k]);
    }
    changed = changed || a.changed;
  }
  return changed;
}

bool NodeSplitter::UpdateCentres(NodeRun& run) const {
  Scratch& s = run.s;
  const std::vector<uint64_t>& sums = run.sums;
  const std::vector<uint32_t>& counts = run.counts;
  bool reseeded = false;
  int kept = 0;
  for (int k = 0; k < run.num_centres; ++k) {
    uint8_t* centre = run.centres.data() + static_cast<size_t>(kept) * kDim;
    if (counts[k] > 0) {
      const uint64_t count = counts[k];
      for (int j = 0; j < kDim; ++j) {
        centre[j] =
            static_cast<uint8_t>((sums[static_cast<size_t>(k) * kDim + j] + count / 2) / count);
      }
      ++kept;
      continue;
    }
    // An empty cluster takes the point farthest from its centre (lowest index on ties);
    // when every point sits on a centre there is nothing to split off and it is dropped.
    reseeded = true;
    uint32_t far = 0;
    for (uint32_t i = 1; i < run.n; ++i) {
      if (s.dist[i] > s.dist[far]) far = i;
    }
    if (s.dist[far] == 0) continue;
    std::memcpy(centre, run.pts.Row(far), kDim);
    s.dist[far] = 0;
    ++kept;
  }
  run.num_centres = kept;
  return reseeded;
}

void NodeSplitter::Partition(uint32_t* index, const NodeRun& run, Split* out) const {
  Scratch& s = run.s;
  const std::vector<uint32_t>& counts = run.counts;
  const uint32_t n = run.n;
  uint8_t child_of[kMaxBranching];
  int num_children = 0;
  for (int k = 0; k < run.num_centres; ++k) {
    if (counts[k] > 0) child_of[k] = static_cast<uint8_t>(num_children++);
  }
  if (num_children < 2) return;
  out->num_children = num_children;
  out->centroids.resize(static_cast<size_t>(num_children) * kDim);
  out->sizes.resize(num_children);
  std::vector<uint32_t> offset(num_children + 1, 0);
  for (int k = 0; k < run.num_centres; ++k) {
    if (counts[k] == 0) continue;
    const int c = child_of[k];
    std::memcpy(out->centroids.data() + static_cast<size_t>(c) * kDim,
                run.centres.data() + static_cast<size_t>(k) * kDim, kDim);
    out->sizes[c] = counts[k];
    offset[c + 1] = counts[k];
  }
  for (int c = 0; c < num_children; ++c) offset[c + 1] += offset[c];
  // Stable partition by label: children keep their points in ascending input order, so the
  // order (which seeding and reseeding depend on) is fixed and the next level's gather reads
  // ascending addresses.
  s.tmp_index.resize(n);
  for (uint32_t i = 0; i < n; ++i) s.tmp_index[offset[child_of[s.labels[i]]]++] = index[i];
  std::copy(s.tmp_index.begin(), s.tmp_index.begin() + n, index);
}

}  // namespace odu::core::internal
