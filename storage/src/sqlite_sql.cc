#include "sqlite_sql.h"

#include <sqlite3.h>

#include "absl/strings/str_cat.h"
#include "blob_codec.h"

namespace odu::storage::internal {

ViewRecord ReadView(const Statement& s) {
  ViewRecord v;
  v.id = FromSql(s.ColumnInt(0));
  v.object_id = FromSql(s.ColumnInt(1));
  v.label = s.ColumnText(2);
  v.request_id = s.ColumnText(3);
  v.source = s.ColumnText(4);
  v.robot_id = s.ColumnText(5);
  v.image_width = static_cast<int>(s.ColumnInt(6));
  v.image_height = static_cast<int>(s.ColumnInt(7));
  v.num_keypoints = static_cast<int>(s.ColumnInt(8));
  v.created_at_ms = s.ColumnInt(9);
  return v;
}

ObjectRecord ReadObject(const Statement& s) {
  ObjectRecord o;
  o.id = FromSql(s.ColumnInt(0));
  o.label = s.ColumnText(1);
  o.created_at_ms = s.ColumnInt(2);
  o.num_views = FromSql(s.ColumnInt(3));
  return o;
}

absl::StatusOr<int64_t> QueryInt(Connection& c, absl::string_view sql, absl::string_view op,
                                 std::optional<int64_t> bind1, int64_t fallback) {
  absl::StatusOr<Statement> s = c.Prepare(sql, op);
  if (!s.ok()) return s.status();
  if (bind1.has_value()) s->BindInt(1, *bind1);
  absl::StatusOr<bool> row = s->Step();
  if (!row.ok()) return row.status();
  return *row ? s->ColumnInt(0) : fallback;
}

absl::Status RunWithId(Connection& c, absl::string_view sql, absl::string_view op, int64_t id) {
  absl::StatusOr<Statement> s = c.Prepare(sql, op);
  if (!s.ok()) return s.status();
  s->BindInt(1, id);
  return s->Run();
}

absl::StatusOr<bool> Exists(Connection& c, absl::string_view sql, absl::string_view op,
                            int64_t id) {
  absl::StatusOr<int64_t> found = QueryInt(c, sql, op, id, 0);
  if (!found.ok()) return found.status();
  return *found != 0;
}

absl::Status RequireModel(Connection& c, int64_t model_id, absl::string_view op) {
  absl::StatusOr<bool> found = Exists(c, kModelExists, op, model_id);
  if (!found.ok()) return found.status();
  if (!*found) return absl::NotFoundError(absl::StrCat(op, ": no model ", model_id));
  return absl::OkStatus();
}

absl::StatusOr<std::vector<uint64_t>> QueryIds(Connection& c, absl::string_view sql,
                                               absl::string_view op, int64_t bind1) {
  absl::StatusOr<Statement> s = c.Prepare(sql, op);
  if (!s.ok()) return s.status();
  s->BindInt(1, bind1);
  std::vector<uint64_t> ids;
  while (true) {
    absl::StatusOr<bool> row = s->Step();
    if (!row.ok()) return row.status();
    if (!*row) return ids;
    ids.push_back(FromSql(s->ColumnInt(0)));
  }
}

absl::Status InsertFeatures(Connection& c, uint64_t view_id, uint64_t feature_hash,
                            const core::Features& features, absl::string_view op) {
  absl::StatusOr<Statement> s = c.Prepare(kPutFeatures, op);
  if (!s.ok()) return s.status();
  const Le32Blob keypoints(features.keypoints.data(), 5 * features.keypoints.size());
  const DescriptorBlob descriptors(features.descriptors);
  s->BindInt(1, ToSql(view_id));
  s->BindInt(2, ToSql(feature_hash));
  s->BindInt(3, features.image_width);
  s->BindInt(4, features.image_height);
  s->BindBlob(5, keypoints.data(), keypoints.size());
  s->BindBlob(6, descriptors.data(), descriptors.size());
  return s->Run();
}

absl::Status InsertWords(Connection& c, int64_t model_id, const std::vector<Store::ViewWords>& rows,
                         absl::string_view op) {
  for (const Store::ViewWords& row : rows) {
    absl::StatusOr<Statement> s = c.Prepare(kPutWords, op);
    if (!s.ok()) return s.status();
    const Le32Blob words(row.words.data(), row.words.size());
    s->BindInt(1, model_id);
    s->BindInt(2, ToSql(row.view_id));
    s->BindBlob(3, words.data(), words.size());
    if (absl::Status status = s->Run(); !status.ok()) {
      if (c.LastErrorCode() == SQLITE_CONSTRAINT_FOREIGNKEY) {
        return absl::NotFoundError(absl::StrCat(op, ": no view ", row.view_id));
      }
      return status;
    }
  }
  return absl::OkStatus();
}

}  // namespace odu::storage::internal
