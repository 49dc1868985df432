// libFuzzer: the model file reader (core/model_io.h, DeserializeModel: the vocabulary tree, the
// views' words, the confidence model) on arbitrary bytes.
#include <cstddef>
#include <cstdint>
#include <string_view>

#include "odu/core/calibration.h"
#include "odu/core/model_io.h"
#include "odu/core/vocabulary_tree.h"

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  const std::string_view bytes(reinterpret_cast<const char*>(data), size);
  (void)odu::core::DeserializeModel(bytes);
  (void)odu::core::VocabularyTree::Deserialize(bytes);
  (void)odu::core::ConfidenceModel::Deserialize(bytes);
  return 0;
}
