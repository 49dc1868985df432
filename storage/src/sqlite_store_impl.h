// The SQLite backend of Store (odu/storage/sqlite_store.h) as a class, shared by the files that
// implement it: sqlite_store.cc (open, reads and writes) and sqlite_maintenance.cc (backup,
// checkpoint, integrity check). Private to odu_storage; callers go through OpenSqliteStore.
//
// Thread safety: as the public header says. Writes run on writer_ under write_mu_; reads lease
// a connection from readers_.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "absl/base/thread_annotations.h"
#include "absl/functional/function_ref.h"
#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "odu/core/features.h"
#include "odu/core/mutex.h"
#include "odu/storage/sqlite_store.h"
#include "odu/storage/store.h"
#include "read_pool.h"
#include "sqlite_connection.h"
#include "words_prefetch.h"

namespace odu::storage::internal {

class SqliteStore final : public Store {
 public:
  static absl::StatusOr<std::unique_ptr<SqliteStore>> Open(const std::string& path,
                                                           const SqliteOptions& options);

  absl::StatusOr<AddViewResult> AddView(const NewView& view) override;
  absl::StatusOr<bool> DeleteView(uint64_t view_id) override;
  absl::StatusOr<std::vector<uint64_t>> DeleteObject(const std::string& label) override;
  absl::StatusOr<std::vector<ObjectRecord>> ListObjects() override;
  absl::StatusOr<ObjectRecord> GetObject(const std::string& label) override;
  absl::StatusOr<std::vector<ViewRecord>> ListViews(uint64_t object_id) override;
  absl::StatusOr<ViewRecord> GetView(uint64_t view_id) override;
  absl::StatusOr<std::optional<ViewRecord>> FindRequest(const std::string& request_id) override;
  absl::StatusOr<uint64_t> CountViews() override;
  absl::StatusOr<uint64_t> CountObjects() override;
  absl::StatusOr<std::string> LoadImage(uint64_t view_id) override;
  absl::StatusOr<core::Features> LoadFeatures(uint64_t view_id, uint64_t feature_hash) override;
  absl::StatusOr<std::vector<uint32_t>> LoadWords(int64_t model_id, uint64_t view_id) override;
  absl::Status PutFeatures(uint64_t view_id, uint64_t feature_hash,
                           const core::Features& features) override;
  absl::Status ForEachFeatures(
      uint64_t feature_hash,
      const std::function<absl::Status(const ViewRecord&, core::Features&&)>& fn) override;
  absl::StatusOr<std::vector<uint64_t>> ViewsWithoutFeatures(uint64_t feature_hash) override;
  absl::StatusOr<int64_t> CreateModel(const ModelRecord& model) override;
  absl::Status PutWords(int64_t model_id, const std::vector<ViewWords>& words) override;
  absl::Status ActivateModel(int64_t model_id, const std::vector<ViewWords>& catch_up) override;
  absl::Status DeleteWordsBefore(int64_t model_id) override;
  absl::Status DeleteModelWords(int64_t model_id) override;
  absl::Status DeleteModel(int64_t model_id) override;
  absl::StatusOr<int> PruneModels(int keep_retired, bool never_activated) override;
  absl::Status SetCalibration(int64_t model_id, const std::string& calibration) override;
  absl::StatusOr<std::optional<ModelRecord>> LoadActiveModel() override;
  absl::Status ForEachWords(
      int64_t model_id,
      const std::function<absl::Status(const ViewRecord&, std::vector<uint32_t>&&)>& fn) override;
  absl::StatusOr<std::vector<uint64_t>> ViewsWithoutWords(int64_t model_id) override;
  absl::Status Backup(const std::string& path) override;
  absl::Status Checkpoint() override;
  absl::Status ProbeWrite() override;
  absl::StatusOr<std::string> IntegrityCheck() override;

  // For the test hooks of sqlite_store_testing.h.
  absl::StatusOr<std::string> WriterPragma(absl::string_view name);
  void SetReadAhead(const ReadAheadGeometry& geometry) { read_ahead_ = geometry; }

 private:
  SqliteStore(std::string path, const SqliteOptions& options, std::unique_ptr<Connection> writer)
      : path_(std::move(path)),
        options_(options),
        writer_(std::move(writer)),
        readers_(path_, static_cast<size_t>(options.read_connections), options.busy_timeout_ms) {}

  // Runs `body` on the write connection in one BEGIN IMMEDIATE transaction, committed when it
  // returns OK and rolled back otherwise.
  absl::Status Write(absl::string_view op, absl::FunctionRef<absl::Status(Connection&)> body);

  const std::string path_;
  const SqliteOptions options_;
  core::Mutex write_mu_;
  // Declared before readers_ so that it closes last: the last connection to close checkpoints
  // and removes the WAL, which read-only connections cannot.
  std::unique_ptr<Connection> writer_ ABSL_GUARDED_BY(write_mu_);
  ReadPool readers_;
  ReadAheadGeometry read_ahead_;  // fixed but for tests
};

}  // namespace odu::storage::internal
