// The SQLite store's statements and the small query helpers its methods share. Private to
// odu_storage.
//
// Every statement is a literal with static storage, as Connection::Prepare requires (its cache
// keys view the text). `op` names the Store method in errors and must outlive the call.
//
// Thread safety: the helpers use only the connection they are given, which belongs to the
// calling thread (sqlite_connection.h).
#pragma once

#include <cstdint>
#include <optional>
#include <vector>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "absl/strings/string_view.h"
#include "odu/core/features.h"
#include "odu/storage/store.h"
#include "sqlite_connection.h"

namespace odu::storage::internal {

// SQLite integers are signed 64-bit; ids and hashes are stored bit for bit.
inline int64_t ToSql(uint64_t v) { return static_cast<int64_t>(v); }
inline uint64_t FromSql(int64_t v) { return static_cast<uint64_t>(v); }

// Statements, each prepared once per connection (Connection::Prepare).

// The columns of a ViewRecord, read by ReadView at column 0 onwards.
#define ODU_VIEW_COLUMNS                                                                \
  "v.id, v.object_id, o.label, v.request_id, v.source, v.robot_id, v.width, v.height, " \
  "v.num_keypoints, v.created_at"
inline constexpr int kViewColumnCount = 10;

inline constexpr absl::string_view kSelectViewByRequest =
    "SELECT " ODU_VIEW_COLUMNS
    " FROM views v JOIN objects o ON o.id = v.object_id WHERE v.request_id = ?1";
inline constexpr absl::string_view kSelectViewById =
    "SELECT " ODU_VIEW_COLUMNS " FROM views v JOIN objects o ON o.id = v.object_id WHERE v.id = ?1";
inline constexpr absl::string_view kSelectViewsByObject =
    "SELECT " ODU_VIEW_COLUMNS
    " FROM views v JOIN objects o ON o.id = v.object_id WHERE v.object_id = ?1 ORDER BY v.id";
inline constexpr absl::string_view kForEachFeatures =
    "SELECT " ODU_VIEW_COLUMNS
    ", f.width, f.height, f.keypoints, f.descriptors FROM features f"
    " JOIN views v ON v.id = f.view_id JOIN objects o ON o.id = v.object_id"
    " WHERE f.feature_hash = ?1 ORDER BY f.view_id";
inline constexpr absl::string_view kForEachWords =
    "SELECT " ODU_VIEW_COLUMNS
    ", w.words FROM words w JOIN views v ON v.id = w.view_id JOIN objects o ON o.id = v.object_id"
    " WHERE w.model_id = ?1 ORDER BY w.view_id";
// ForEachWords's read-ahead (words_prefetch.h): the same rows, a range of view ids at a time;
// beside kForEachWords so that the two stay alike and read the same pages.
inline constexpr absl::string_view kPrefetchWords =
    "SELECT " ODU_VIEW_COLUMNS
    ", w.words FROM words w JOIN views v ON v.id = w.view_id JOIN objects o ON o.id = v.object_id"
    " WHERE w.model_id = ?1 AND w.view_id BETWEEN ?2 AND ?3";
#undef ODU_VIEW_COLUMNS

inline constexpr absl::string_view kSelectObjectByLabel =
    "SELECT o.id, o.label, o.created_at,"
    " (SELECT COUNT(*) FROM views v WHERE v.object_id = o.id) FROM objects o WHERE o.label = ?1";
inline constexpr absl::string_view kListObjects =
    "SELECT o.id, o.label, o.created_at,"
    " (SELECT COUNT(*) FROM views v WHERE v.object_id = o.id) FROM objects o ORDER BY o.label";

inline constexpr absl::string_view kModelExists = "SELECT 1 FROM models WHERE id = ?1";
inline constexpr absl::string_view kViewExists = "SELECT 1 FROM views WHERE id = ?1";
inline constexpr absl::string_view kObjectIdByLabel = "SELECT id FROM objects WHERE label = ?1";
inline constexpr absl::string_view kInsertObject =
    "INSERT INTO objects(label, created_at) VALUES (?1, ?2)";
inline constexpr absl::string_view kInsertView =
    "INSERT INTO views(object_id, request_id, source, robot_id, created_at, width, height,"
    " num_keypoints, image) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)";
inline constexpr absl::string_view kPutFeatures =
    "INSERT OR REPLACE INTO features(view_id, feature_hash, width, height, keypoints,"
    " descriptors) VALUES (?1, ?2, ?3, ?4, ?5, ?6)";
inline constexpr absl::string_view kPutWords =
    "INSERT OR REPLACE INTO words(model_id, view_id, words) VALUES (?1, ?2, ?3)";
inline constexpr absl::string_view kObjectOfView = "SELECT object_id FROM views WHERE id = ?1";
inline constexpr absl::string_view kDeleteView = "DELETE FROM views WHERE id = ?1";
inline constexpr absl::string_view kObjectHasViews =
    "SELECT EXISTS(SELECT 1 FROM views WHERE object_id = ?1)";
inline constexpr absl::string_view kDeleteObject = "DELETE FROM objects WHERE id = ?1";
inline constexpr absl::string_view kViewIdsOfObject =
    "SELECT id FROM views WHERE object_id = ?1 ORDER BY id";
inline constexpr absl::string_view kCountViews = "SELECT COUNT(*) FROM views";
inline constexpr absl::string_view kCountObjects = "SELECT COUNT(*) FROM objects";
inline constexpr absl::string_view kLoadImage = "SELECT image FROM views WHERE id = ?1";
inline constexpr absl::string_view kLoadWords =
    "SELECT words FROM words WHERE model_id = ?1 AND view_id = ?2";
inline constexpr absl::string_view kLoadFeatures =
    "SELECT width, height, keypoints, descriptors FROM features"
    " WHERE view_id = ?1 AND feature_hash = ?2";
// The view ids come from the small views_by_object index, not from the views table, whose
// leaf pages also hold the start of each image: at start-up that is 8 ms instead of 200 ms for
// 10 k views with 100 kB images (page cache dropped). The sort of the ids costs nothing.
inline constexpr absl::string_view kViewsWithoutFeatures =
    "SELECT v.id FROM views v INDEXED BY views_by_object"
    " WHERE v.id NOT IN (SELECT view_id FROM features WHERE feature_hash = ?1) ORDER BY v.id";
inline constexpr absl::string_view kViewsWithoutWords =
    "SELECT v.id FROM views v INDEXED BY views_by_object"
    " WHERE v.id NOT IN (SELECT view_id FROM words WHERE model_id = ?1) ORDER BY v.id";
inline constexpr absl::string_view kInsertModel =
    "INSERT INTO models(parameters_json, feature_hash, sha256, created_at, active, calibration,"
    " tree) VALUES (?1, ?2, ?3, ?4, 0, ?5, ?6)";
inline constexpr absl::string_view kSetActiveModel =
    "UPDATE models SET active = (id = ?1) WHERE active != (id = ?1)";
inline constexpr absl::string_view kDeleteOlderWords = "DELETE FROM words WHERE model_id < ?1";
inline constexpr absl::string_view kDeleteModelWords = "DELETE FROM words WHERE model_id = ?1";
// Words first (the cascade would do it too, one row at a time through the foreign key).
inline constexpr absl::string_view kDeleteModel = "DELETE FROM models WHERE id = ?1";
inline constexpr absl::string_view kActiveModelId = "SELECT id FROM models WHERE active = 1";
inline constexpr absl::string_view kModelsToPrune =
    "SELECT id FROM models WHERE active = 0 AND ("
    " (?2 AND id > COALESCE((SELECT id FROM models WHERE active = 1), 0)) OR"
    " (id < (SELECT id FROM models WHERE active = 1) AND id NOT IN ("
    "   SELECT id FROM models WHERE active = 0 AND id < (SELECT id FROM models WHERE active = 1)"
    "   ORDER BY id DESC LIMIT ?1))) ORDER BY id";
inline constexpr absl::string_view kModelIsActive =
    "SELECT 1 FROM models WHERE id = ?1 AND active = 1";
inline constexpr absl::string_view kSetCalibration =
    "UPDATE models SET calibration = ?2 WHERE id = ?1";
inline constexpr absl::string_view kLoadActiveModel =
    "SELECT id, parameters_json, feature_hash, sha256, created_at, calibration, tree"
    " FROM models WHERE active = 1";
inline constexpr absl::string_view kCheckpoint = "PRAGMA wal_checkpoint(TRUNCATE)";
inline constexpr absl::string_view kIntegrityCheck = "PRAGMA integrity_check";
inline constexpr absl::string_view kForeignKeyCheck = "PRAGMA foreign_key_check";

// The ViewRecord of the current row of a statement that selects the view columns first.
ViewRecord ReadView(const Statement& s);
// The ObjectRecord of the current row of kSelectObjectByLabel or kListObjects.
ObjectRecord ReadObject(const Statement& s);

// Runs a one-row, one-column integer query; `fallback` when it returns no row.
absl::StatusOr<int64_t> QueryInt(Connection& c, absl::string_view sql, absl::string_view op,
                                 std::optional<int64_t> bind1, int64_t fallback);

// Runs a statement without result rows whose only parameter is `id`.
absl::Status RunWithId(Connection& c, absl::string_view sql, absl::string_view op, int64_t id);

// Whether the one-parameter query `sql` (SELECT 1 ... / SELECT EXISTS(...)) finds `id`.
absl::StatusOr<bool> Exists(Connection& c, absl::string_view sql, absl::string_view op, int64_t id);

// NOT_FOUND naming `op` and the model when there is no model `model_id`.
absl::Status RequireModel(Connection& c, int64_t model_id, absl::string_view op);

// The first column of every row of the one-parameter query `sql`, in row order.
absl::StatusOr<std::vector<uint64_t>> QueryIds(Connection& c, absl::string_view sql,
                                               absl::string_view op, int64_t bind1);

// Writes (replaces) the features row of (view_id, feature_hash); `features` already validated.
absl::Status InsertFeatures(Connection& c, uint64_t view_id, uint64_t feature_hash,
                            const core::Features& features, absl::string_view op);

// Writes (replaces) words rows; NOT_FOUND naming the view when one is unknown (the foreign key
// refuses the row, which costs no extra lookup).
absl::Status InsertWords(Connection& c, int64_t model_id, const std::vector<Store::ViewWords>& rows,
                         absl::string_view op);

}  // namespace odu::storage::internal
