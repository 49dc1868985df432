#include "odu/core/vocabulary_tree.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <algorithm>
#include <atomic>
#include <cstring>
#include <string>
#include <vector>

#include "byte_io.h"
#include "l2_distance.h"
#include "test_support.h"

namespace odu::core {
namespace {

using ::testing::HasSubstr;
using Options = VocabularyTree::Options;

constexpr int kDim = 128;

Options SmallOptions(int k, int l, uint64_t seed = 42, int threads = 1) {
  Options o;
  o.branching = k;
  o.levels = l;
  o.seed = seed;
  o.num_threads = threads;
  return o;
}

std::unique_ptr<VocabularyTree> BuildOrDie(const cv::Mat& d, const Options& o, uint64_t hash = 7) {
  auto tree = VocabularyTree::Build(d, o, hash);
  EXPECT_TRUE(tree.ok()) << tree.status();
  return tree.ok() ? std::move(*tree) : nullptr;
}

// The serialized tree read back naively, independent of the implementation: the format is
// the contract the reference descent below is written against.
struct NaiveTree {
  uint32_t k = 0, levels = 0, num_nodes = 0, num_words = 0;
  std::vector<uint32_t> child_begin, child_count;
  std::vector<uint8_t> centroids;
};

NaiveTree Parse(const std::string& bytes) {
  NaiveTree t;
  EXPECT_EQ(bytes.substr(0, 8), "ODUVTREE");
  internal::ByteReader r(std::string_view(bytes).substr(8));
  EXPECT_EQ(r.U32(), 1u);
  t.k = r.U32();
  t.levels = r.U32();
  r.U64();
  t.num_nodes = r.U32();
  t.num_words = r.U32();
  for (uint32_t i = 0; i < t.num_nodes; ++i) {
    t.child_begin.push_back(r.U32());
    t.child_count.push_back(r.U32());
  }
  t.centroids.resize(static_cast<size_t>(t.num_nodes) * kDim);
  r.Bytes(t.centroids.data(), t.centroids.size());
  EXPECT_TRUE(r.ok());
  EXPECT_EQ(r.remaining(), 8u);  // the checksum
  return t;
}

// Greedy descent in double precision, lowest child index on ties; returns the node path.
std::vector<uint32_t> NaivePath(const NaiveTree& t, const uint8_t* q) {
  std::vector<uint32_t> path = {0};
  uint32_t v = 0;
  while (t.child_count[v] != 0) {
    uint32_t best = 0;
    double best_d = 1e300;
    for (uint32_t c = 0; c < t.child_count[v]; ++c) {
      const uint8_t* centroid = &t.centroids[static_cast<size_t>(t.child_begin[v] + c) * kDim];
      double d = 0;
      for (int j = 0; j < kDim; ++j) {
        const double diff = static_cast<double>(q[j]) - static_cast<double>(centroid[j]);
        d += diff * diff;
      }
      if (d < best_d) {
        best_d = d;
        best = c;
      }
    }
    v = t.child_begin[v] + best;
    path.push_back(v);
  }
  return path;
}

// Word of a leaf: leaves numbered in increasing node id.
uint32_t NaiveWord(const NaiveTree& t, uint32_t leaf) {
  uint32_t word = 0;
  for (uint32_t v = 0; v < leaf; ++v) word += t.child_count[v] == 0 ? 1 : 0;
  return word;
}

// Platform-independent data (std:: distributions differ between standard libraries), for the
// golden-hash test.
cv::Mat PortableDescriptors(int n, uint64_t seed) {
  uint64_t state = seed;
  auto next = [&state] {
    uint64_t z = (state += 0x9e3779b97f4a7c15ULL);
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
  };
  cv::Mat centres(50, kDim, CV_8UC1);
  for (int i = 0; i < centres.rows; ++i)
    for (int j = 0; j < kDim; ++j) centres.at<uint8_t>(i, j) = static_cast<uint8_t>(next());
  cv::Mat out(n, kDim, CV_8UC1);
  for (int i = 0; i < n; ++i) {
    const int c = static_cast<int>(next() % centres.rows);
    for (int j = 0; j < kDim; ++j) {
      const int v = centres.at<uint8_t>(c, j) + static_cast<int>(next() % 41) - 20;
      out.at<uint8_t>(i, j) = static_cast<uint8_t>(std::clamp(v, 0, 255));
    }
  }
  return out;
}

TEST(VocabularyTreeOptions, ValidateNamesTheBadValue) {
  EXPECT_TRUE(Options().Validate().ok());
  struct Case {
    Options options;
    std::string fragment;
  };
  std::vector<Case> cases;
  Options o;
  o.branching = 1;
  cases.push_back({o, "tree.branching is 1, must be in [2, 256]"});
  o = Options();
  o.branching = 257;
  cases.push_back({o, "tree.branching is 257"});
  o = Options();
  o.levels = 0;
  cases.push_back({o, "tree.levels is 0, must be in [1, 10]"});
  o = Options();
  o.levels = 11;
  cases.push_back({o, "tree.levels is 11"});
  o = Options();
  o.max_iterations = 0;
  cases.push_back({o, "tree.max_iterations is 0"});
  o = Options();
  o.num_threads = -3;
  cases.push_back({o, "num_threads is -3"});
  for (const Case& c : cases) {
    const absl::Status s = c.options.Validate();
    EXPECT_EQ(s.code(), absl::StatusCode::kInvalidArgument) << c.fragment;
    EXPECT_THAT(s.message(), HasSubstr(c.fragment));
    // Build refuses them too, before looking at the data.
    EXPECT_EQ(
        VocabularyTree::Build(testing::RandomDescriptors(10, 2, 1), c.options, 0).status().code(),
        absl::StatusCode::kInvalidArgument);
  }
  o = Options();
  o.branching = 256;
  o.levels = 10;
  EXPECT_TRUE(o.Validate().ok());
}

TEST(VocabularyTreeBuild, RejectsBadDescriptors) {
  const Options o = SmallOptions(4, 2);
  auto empty = VocabularyTree::Build(cv::Mat(), o, 0);
  EXPECT_EQ(empty.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(empty.status().message(), HasSubstr("empty"));

  auto floats = VocabularyTree::Build(cv::Mat(10, 128, CV_32FC1, cv::Scalar(0)), o, 0);
  EXPECT_EQ(floats.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(floats.status().message(), HasSubstr("10 x 128 CV_32FC1"));

  auto narrow = VocabularyTree::Build(cv::Mat(10, 64, CV_8UC1, cv::Scalar(0)), o, 0);
  EXPECT_EQ(narrow.status().code(), absl::StatusCode::kInvalidArgument);
  EXPECT_THAT(narrow.status().message(), HasSubstr("10 x 64 CV_8UC1"));
}

TEST(VocabularyTreeBuild, SameSeedGivesIdenticalBytes) {
  const cv::Mat d = testing::RandomDescriptors(3000, 40, 5);
  auto a = BuildOrDie(d, SmallOptions(5, 3, 123));
  auto b = BuildOrDie(d, SmallOptions(5, 3, 123));
  ASSERT_TRUE(a && b);
  EXPECT_EQ(a->Serialize(), b->Serialize());

  // A non-continuous view (128 columns of a wider matrix) is read through its row step.
  cv::Mat wide(d.rows, 200, CV_8UC1, cv::Scalar(7));
  d.copyTo(wide.colRange(40, 168));
  const cv::Mat view = wide.colRange(40, 168);
  ASSERT_FALSE(view.isContinuous());
  auto c = BuildOrDie(view, SmallOptions(5, 3, 123));
  ASSERT_TRUE(c);
  EXPECT_EQ(c->Serialize(), a->Serialize());
}

TEST(VocabularyTreeBuild, DifferentSeedGivesDifferentTree) {
  const cv::Mat d = testing::RandomDescriptors(3000, 40, 5);
  auto a = BuildOrDie(d, SmallOptions(5, 3, 1));
  auto b = BuildOrDie(d, SmallOptions(5, 3, 2));
  ASSERT_TRUE(a && b);
  EXPECT_NE(a->Serialize(), b->Serialize());
}

// Large enough that the root is split with both threads working on its points and the deeper
// nodes one per thread, so both parallel paths are compared with the serial one.
TEST(VocabularyTreeBuild, ThreadCountDoesNotChangeTheTree) {
  const cv::Mat d = testing::RandomDescriptors(100000, 300, 9);
  auto one = BuildOrDie(d, SmallOptions(10, 3, 42, 1));
  auto two = BuildOrDie(d, SmallOptions(10, 3, 42, 2));
  auto three = BuildOrDie(d, SmallOptions(10, 3, 42, 3));
  ASSERT_TRUE(one && two && three);
  const std::string bytes = one->Serialize();
  EXPECT_EQ(bytes, two->Serialize());
  EXPECT_EQ(bytes, three->Serialize());
  EXPECT_GT(one->NumWords(), 100u);
}

// Pins the tree for platform-independent input: a change here means models trained before
// it no longer reproduce (or that the result depends on the machine). This input and seed
// also empty a cluster once, so the reseeding path is pinned too.
TEST(VocabularyTreeBuild, GoldenChecksum) {
  const cv::Mat d = PortableDescriptors(4000, 77);
  auto tree = BuildOrDie(d, SmallOptions(6, 3, 2, 2));
  ASSERT_TRUE(tree);
  const std::string bytes = tree->Serialize();
  EXPECT_EQ(internal::Fnv1a64(bytes), 0x38b6a6f0a38368fcULL) << "NumWords " << tree->NumWords();
}

TEST(VocabularyTreeBuild, WordCountsAndEarlyLeaves) {
  const cv::Mat d = testing::RandomDescriptors(5000, 100, 3);
  auto tree = BuildOrDie(d, SmallOptions(4, 4));
  ASSERT_TRUE(tree);
  EXPECT_LE(tree->NumWords(), 256u);
  EXPECT_GT(tree->NumWords(), 64u);
  EXPECT_EQ(tree->branching(), 4);
  EXPECT_EQ(tree->levels(), 4);
  EXPECT_GT(tree->MemoryBytes(), static_cast<size_t>(tree->NumNodes()) * kDim);

  // Fewer descriptors than K: the root is the only word.
  auto tiny = BuildOrDie(testing::RandomDescriptors(5, 5, 3), SmallOptions(10, 6));
  ASSERT_TRUE(tiny);
  EXPECT_EQ(tiny->NumNodes(), 1u);
  EXPECT_EQ(tiny->NumWords(), 1u);
  EXPECT_EQ(tiny->Quantize(d.ptr<uint8_t>(0)), 0u);

  // All equal: nothing to split.
  auto same = BuildOrDie(cv::Mat(200, 128, CV_8UC1, cv::Scalar(17)), SmallOptions(4, 3));
  ASSERT_TRUE(same);
  EXPECT_EQ(same->NumWords(), 1u);

  // Three distinct descriptors, many copies: three children, each an early leaf.
  cv::Mat three(300, 128, CV_8UC1);
  for (int i = 0; i < three.rows; ++i) three.row(i).setTo(cv::Scalar((i % 3) * 100));
  auto t3 = BuildOrDie(three, SmallOptions(10, 5));
  ASSERT_TRUE(t3);
  EXPECT_EQ(t3->NumNodes(), 4u);
  EXPECT_EQ(t3->NumWords(), 3u);
  std::vector<uint32_t> words = t3->QuantizeAll(three);
  EXPECT_NE(words[0], words[1]);
  EXPECT_NE(words[1], words[2]);
  EXPECT_NE(words[0], words[2]);
  for (int i = 3; i < three.rows; ++i) EXPECT_EQ(words[i], words[i % 3]);
}

TEST(VocabularyTreeBuild, WellSeparatedClustersShareTheirDepthOneNode) {
  constexpr int kClusters = 5;
  for (uint64_t seed : {1, 2, 3}) {
    cv::RNG rng(seed);
    cv::Mat centres(kClusters, 128, CV_8UC1);
    rng.fill(centres, cv::RNG::UNIFORM, 0, 256);
    cv::Mat d(2000, 128, CV_8UC1);
    std::vector<int> truth(d.rows);
    for (int i = 0; i < d.rows; ++i) {
      truth[i] = i % kClusters;
      for (int j = 0; j < kDim; ++j) {
        d.at<uint8_t>(i, j) =
            cv::saturate_cast<uint8_t>(centres.at<uint8_t>(truth[i], j) + rng.gaussian(6));
      }
    }
    auto tree = BuildOrDie(d, SmallOptions(kClusters, 3, seed));
    ASSERT_TRUE(tree);
    const std::vector<uint32_t> words = tree->QuantizeAll(d);
    std::vector<uint32_t> node_of_cluster(kClusters, UINT32_MAX);
    for (int i = 0; i < d.rows; ++i) {
      const uint32_t node = tree->AncestorAt(words[i], 1);
      uint32_t& expected = node_of_cluster[truth[i]];
      if (expected == UINT32_MAX) expected = node;
      ASSERT_EQ(node, expected) << "seed " << seed << " row " << i;
    }
    std::sort(node_of_cluster.begin(), node_of_cluster.end());
    EXPECT_EQ(std::unique(node_of_cluster.begin(), node_of_cluster.end()), node_of_cluster.end())
        << "two clusters merged at depth 1, seed " << seed;
  }
}

TEST(VocabularyTreeQuantize, MatchesNaiveGreedyDescent) {
  const cv::Mat train = testing::RandomDescriptors(20000, 200, 11);
  auto tree = BuildOrDie(train, SmallOptions(8, 4, 5, 2));
  ASSERT_TRUE(tree);
  const NaiveTree naive = Parse(tree->Serialize());
  ASSERT_EQ(naive.num_nodes, tree->NumNodes());
  ASSERT_EQ(naive.num_words, tree->NumWords());
  std::vector<uint32_t> word_of_node(naive.num_nodes, UINT32_MAX);
  for (uint32_t v = 0, w = 0; v < naive.num_nodes; ++v) {
    if (naive.child_count[v] == 0) word_of_node[v] = w++;
  }
  // Fresh descriptors, training ones, and extreme vectors (all 0 / all 255).
  cv::Mat queries;
  cv::vconcat(testing::RandomDescriptors(2000, 50, 12, 40), train.rowRange(0, 1000), queries);
  queries.push_back(cv::Mat(1, 128, CV_8UC1, cv::Scalar(0)));
  queries.push_back(cv::Mat(1, 128, CV_8UC1, cv::Scalar(255)));
  for (int i = 0; i < queries.rows; ++i) {
    const std::vector<uint32_t> path = NaivePath(naive, queries.ptr<uint8_t>(i));
    const uint32_t word = tree->Quantize(queries.ptr<uint8_t>(i));
    ASSERT_EQ(word, word_of_node[path.back()]) << "row " << i;
    ASSERT_EQ(word, NaiveWord(naive, path.back()));
    for (int depth = 0; depth <= static_cast<int>(naive.levels) + 1; ++depth) {
      const uint32_t expected = path[std::min<size_t>(depth, path.size() - 1)];
      ASSERT_EQ(tree->AncestorAt(word, depth), expected) << "row " << i << " depth " << depth;
    }
  }
  EXPECT_EQ(tree->AncestorAt(tree->NumWords(), 2), 0u);
}

TEST(VocabularyTreeQuantize, QuantizeAllEqualsQuantizePerRow) {
  const cv::Mat train = testing::RandomDescriptors(20000, 300, 21);
  auto tree = BuildOrDie(train, SmallOptions(10, 4, 1, 2));
  ASSERT_TRUE(tree);
  // Small (calling thread), odd-sized (partial interleave batch) and large (threaded) batches.
  for (int n : {1, 13, 1000, 70001}) {
    const cv::Mat q = testing::RandomDescriptors(n, 300, 22 + n);
    const std::vector<uint32_t> words = tree->QuantizeAll(q);
    ASSERT_EQ(words.size(), static_cast<size_t>(n));
    for (int i = 0; i < n; ++i) ASSERT_EQ(words[i], tree->Quantize(q.ptr<uint8_t>(i))) << i;
  }
  // A non-continuous view (columns of a wider matrix) is read through its row step.
  cv::Mat wide(500, 256, CV_8UC1);
  cv::randu(wide, 0, 256);
  const cv::Mat view = wide.colRange(64, 192);
  ASSERT_FALSE(view.isContinuous());
  const std::vector<uint32_t> words = tree->QuantizeAll(view);
  ASSERT_EQ(words.size(), 500u);
  for (int i = 0; i < view.rows; ++i) EXPECT_EQ(words[i], tree->Quantize(view.ptr<uint8_t>(i)));
  // Wrong shapes give no words rather than reading out of bounds.
  EXPECT_TRUE(tree->QuantizeAll(cv::Mat(4, 64, CV_8UC1, cv::Scalar(0))).empty());
  EXPECT_TRUE(tree->QuantizeAll(cv::Mat(4, 128, CV_32FC1, cv::Scalar(0))).empty());
}

TEST(VocabularyTreeQuantize, KernelsAgreeWithScalar) {
  const internal::L2Kernels* kernels[8];
  const int num = internal::SupportedL2Kernels(kernels);
  cv::Mat data(300, 128, CV_8UC1);
  cv::randu(data, 0, 256);
  data.row(0).setTo(cv::Scalar(0));
  data.row(1).setTo(cv::Scalar(255));
  data.row(5).copyTo(data.row(9));  // a tie: the lower index must win
  std::vector<uint32_t> norms(data.rows);
  for (int i = 0; i < data.rows; ++i) norms[i] = internal::SquaredNorm(data.ptr<uint8_t>(i));
  for (int k = 0; k < num; ++k) {
    SCOPED_TRACE(kernels[k]->name);
    for (int i = 0; i < data.rows; ++i) {
      for (int j = 0; j < 20; ++j) {
        ASSERT_EQ(kernels[k]->l2sq(data.ptr<uint8_t>(i), data.ptr<uint8_t>(j)),
                  internal::L2SqScalar(data.ptr<uint8_t>(i), data.ptr<uint8_t>(j)));
      }
      for (int count : {1, 2, 3, 4, 5, 7, 10, 16, 256}) {
        uint32_t d_ref, d;
        const int ref = internal::NearestScalar(data.ptr<uint8_t>(i), data.ptr<uint8_t>(2),
                                                norms.data() + 2, count, &d_ref);
        ASSERT_EQ(kernels[k]->nearest(data.ptr<uint8_t>(i), data.ptr<uint8_t>(2), norms.data() + 2,
                                      count, &d),
                  ref)
            << "row " << i << " count " << count;
        ASSERT_EQ(d, d_ref);
      }
    }
    EXPECT_EQ(kernels[k]->l2sq(data.ptr<uint8_t>(0), data.ptr<uint8_t>(1)), 128u * 255 * 255);
    uint32_t d;
    EXPECT_EQ(
        kernels[k]->nearest(data.ptr<uint8_t>(5), data.ptr<uint8_t>(3), norms.data() + 3, 10, &d),
        2);
    EXPECT_EQ(d, 0u);
    // Extremes: all-0 query against the all-255 centroid and back.
    EXPECT_EQ(
        kernels[k]->nearest(data.ptr<uint8_t>(0), data.ptr<uint8_t>(1), norms.data() + 1, 1, &d),
        0);
    EXPECT_EQ(d, 128u * 255 * 255);
    EXPECT_EQ(kernels[k]->nearest(data.ptr<uint8_t>(1), data.ptr<uint8_t>(0), norms.data(), 1, &d),
              0);
    EXPECT_EQ(d, 128u * 255 * 255);
  }
}

TEST(VocabularyTreeSerialize, RoundTripKeepsQuantization) {
  const cv::Mat train = testing::RandomDescriptors(10000, 100, 31);
  auto tree = BuildOrDie(train, SmallOptions(6, 4, 3, 2), 0xfeedbeefcafeULL);
  ASSERT_TRUE(tree);
  const std::string bytes = tree->Serialize();
  auto loaded = VocabularyTree::Deserialize(bytes);
  ASSERT_TRUE(loaded.ok()) << loaded.status();
  const VocabularyTree& copy = **loaded;
  EXPECT_EQ(copy.Serialize(), bytes);
  EXPECT_EQ(copy.NumWords(), tree->NumWords());
  EXPECT_EQ(copy.NumNodes(), tree->NumNodes());
  EXPECT_EQ(copy.branching(), 6);
  EXPECT_EQ(copy.levels(), 4);
  EXPECT_EQ(copy.feature_options_hash(), 0xfeedbeefcafeULL);
  const cv::Mat q = testing::RandomDescriptors(5000, 100, 32, 30);
  EXPECT_EQ(copy.QuantizeAll(q), tree->QuantizeAll(q));
  for (uint32_t w = 0; w < copy.NumWords(); w += 7) {
    for (int depth = 0; depth <= 4; ++depth) {
      EXPECT_EQ(copy.AncestorAt(w, depth), tree->AncestorAt(w, depth));
    }
  }
}

TEST(VocabularyTreeSerialize, TruncatedOrCorruptedBytesAreRejected) {
  auto tree = BuildOrDie(testing::RandomDescriptors(400, 20, 41), SmallOptions(3, 3));
  ASSERT_TRUE(tree);
  const std::string bytes = tree->Serialize();
  for (size_t len = 0; len < bytes.size(); ++len) {
    auto r = VocabularyTree::Deserialize(std::string_view(bytes).substr(0, len));
    ASSERT_EQ(r.status().code(), absl::StatusCode::kDataLoss) << "length " << len;
  }
  for (size_t pos = 0; pos < bytes.size(); ++pos) {
    std::string bad = bytes;
    bad[pos] = static_cast<char>(bad[pos] ^ 0x5a);
    auto r = VocabularyTree::Deserialize(bad);
    ASSERT_EQ(r.status().code(), absl::StatusCode::kDataLoss) << "byte " << pos;
  }
  EXPECT_THAT(VocabularyTree::Deserialize("ODUINDEX........").status().message(),
              HasSubstr("not a vocabulary tree"));
  EXPECT_THAT(VocabularyTree::Deserialize(bytes + "x").status().message(), HasSubstr("checksum"));
}

// Structural damage behind a valid checksum: what a buggy writer (not a disk) would produce.
TEST(VocabularyTreeSerialize, InconsistentFieldsAreNamed) {
  auto tree = BuildOrDie(testing::RandomDescriptors(400, 20, 41), SmallOptions(3, 3));
  ASSERT_TRUE(tree);
  const std::string good = tree->Serialize();
  const std::string body = good.substr(0, good.size() - 8);
  auto with_u32 = [&](size_t offset, uint32_t value) {
    std::string b = body;
    for (int i = 0; i < 4; ++i) b[offset + i] = static_cast<char>(value >> (8 * i));
    internal::ByteWriter w;
    w.Bytes(b.data(), b.size());
    return w.FinishWithChecksum();
  };
  constexpr size_t kVersion = 8, kK = 12, kL = 16, kNodes = 28, kWords = 32, kTable = 36;
  struct Case {
    size_t offset;
    uint32_t value;
    std::string fragment;
  };
  const std::vector<Case> cases = {
      {kVersion, 2, "format version 2"},
      {kK, 1, "K = 1"},
      {kK, 1000, "K = 1000"},
      {kL, 0, "L = 0"},
      {kL, 11, "L = 11"},
      {kNodes, 0, "0 nodes"},
      {kNodes, tree->NumNodes() - 1, "expected"},
      {kNodes, 0xffffffffu, "nodes, must be in 1..40"},
      {kWords, tree->NumWords() + 1, "leaves"},
      {kTable, 5, "children of node 0 start at 5, expected 1"},  // root's first child
      {kTable + 4, 4, "4 children, more than K = 3"},            // root's child count
      {kTable + 4, 0, "child offset 1"},                         // root made a leaf
  };
  for (const Case& c : cases) {
    auto r = VocabularyTree::Deserialize(with_u32(c.offset, c.value));
    EXPECT_EQ(r.status().code(), absl::StatusCode::kDataLoss) << c.fragment;
    EXPECT_THAT(r.status().message(), HasSubstr(c.fragment));
  }
  const NaiveTree naive = Parse(good);
  uint32_t last_interior = 0;
  for (uint32_t v = 0; v < naive.num_nodes; ++v) {
    if (naive.child_count[v] != 0) last_interior = v;
  }
  ASSERT_EQ(naive.child_count[naive.num_nodes - 1], 0u);
  {
    // The last interior node made a leaf: its children belong to nobody.
    std::string b = body;
    std::memset(&b[kTable + size_t{8} * last_interior], 0, 8);
    internal::ByteWriter w;
    w.Bytes(b.data(), b.size());
    auto r = VocabularyTree::Deserialize(w.FinishWithChecksum());
    EXPECT_EQ(r.status().code(), absl::StatusCode::kDataLoss);
    EXPECT_THAT(r.status().message(), HasSubstr("not the child of any node"));
  }
  {
    // The last node removed (table entry and centroid), counts adjusted: the last interior
    // node's children now reach past the table.
    std::string b = body;
    b.erase(b.size() - kDim, kDim);
    b.erase(kTable + size_t{8} * (naive.num_nodes - 1), 8);
    const uint32_t nodes = naive.num_nodes - 1, words = naive.num_words - 1;
    for (int i = 0; i < 4; ++i) b[kNodes + i] = static_cast<char>(nodes >> (8 * i));
    for (int i = 0; i < 4; ++i) b[kWords + i] = static_cast<char>(words >> (8 * i));
    internal::ByteWriter w;
    w.Bytes(b.data(), b.size());
    auto r = VocabularyTree::Deserialize(w.FinishWithChecksum());
    EXPECT_EQ(r.status().code(), absl::StatusCode::kDataLoss);
    EXPECT_THAT(r.status().message(), HasSubstr("out of range"));
  }

  // Random damage with a recomputed checksum must never crash; most of it is refused.
  cv::RNG rng(5);
  int refused = 0;
  for (int trial = 0; trial < 3000; ++trial) {
    std::string b = body;
    const int flips = 1 + trial % 4;
    for (int f = 0; f < flips; ++f) {
      const size_t pos =
          kVersion +
          rng.uniform(0, static_cast<int>(kTable + size_t{8} * naive.num_nodes - kVersion));
      b[pos] = static_cast<char>(rng.uniform(0, 256));
    }
    internal::ByteWriter w;
    w.Bytes(b.data(), b.size());
    auto loaded = VocabularyTree::Deserialize(w.FinishWithChecksum());
    if (!loaded.ok()) {
      ++refused;
      continue;
    }
    // Whatever was accepted is a usable tree.
    const VocabularyTree& t = **loaded;
    const cv::Mat q = testing::RandomDescriptors(8, 4, trial);
    for (uint32_t word : t.QuantizeAll(q)) {
      ASSERT_LT(word, t.NumWords());
      ASSERT_LT(t.AncestorAt(word, 2), t.NumNodes());
    }
  }
  EXPECT_GT(refused, 1000);
}

TEST(VocabularyTreeBuild, ProgressIsMonotoneAndEndsAtTotal) {
  const cv::Mat d = testing::RandomDescriptors(50000, 200, 51);
  for (int threads : {1, 2}) {
    std::vector<std::pair<uint64_t, uint64_t>> calls;
    std::atomic<int> in_callback{0};
    bool overlapped = false;
    auto progress = [&](uint64_t done, uint64_t total) {
      if (in_callback.fetch_add(1) != 0) overlapped = true;
      calls.emplace_back(done, total);
      in_callback.fetch_sub(1);
    };
    Options o = SmallOptions(10, 4, 1, threads);
    auto tree = VocabularyTree::Build(d, o, 0, progress);
    ASSERT_TRUE(tree.ok()) << tree.status();
    EXPECT_FALSE(overlapped);
    ASSERT_GT(calls.size(), 10u);
    for (size_t i = 0; i < calls.size(); ++i) {
      EXPECT_EQ(calls[i].second, 50000u * 4);
      EXPECT_LE(calls[i].first, calls[i].second);
      if (i > 0) {
        EXPECT_GT(calls[i].first, calls[i - 1].first);
      }
    }
    EXPECT_EQ(calls.back().first, calls.back().second);
  }
}

TEST(VocabularyTreeBuild, CancellationReturnsCancelled) {
  const cv::Mat d = testing::RandomDescriptors(50000, 200, 61);
  std::atomic<bool> cancel{true};
  auto before = VocabularyTree::Build(d, SmallOptions(10, 4, 1, 2), 0, nullptr, &cancel);
  EXPECT_EQ(before.status().code(), absl::StatusCode::kCancelled);

  for (int threads : {1, 2}) {
    cancel = false;
    int calls_after_cancel = 0;
    auto progress = [&](uint64_t, uint64_t) {
      if (cancel.load()) ++calls_after_cancel;
      cancel = true;
    };
    auto during = VocabularyTree::Build(d, SmallOptions(10, 4, 1, threads), 0, progress, &cancel);
    EXPECT_EQ(during.status().code(), absl::StatusCode::kCancelled) << threads;
    // Nodes already running may finish, but the build stops within the level.
    EXPECT_LT(calls_after_cancel, 1000);
  }
}

}  // namespace
}  // namespace odu::core
