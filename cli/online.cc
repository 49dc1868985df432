#include "online.h"

#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <sstream>

#include "absl/strings/str_format.h"
#include "catalog.h"
#include "client_json.h"
#include "eval.h"
#include "model_file.h"
#include "odu/client/client.h"
#include "odu/core/mutex.h"
#include "odu/core/thread_pool.h"
#include "progress.h"

namespace odu::cli {
namespace {

int Fail(const absl::Status& s) {
  std::cerr << "odufinder: error: " << s.message() << "\n";
  return static_cast<int>(s.code());
}

absl::StatusOr<std::string> ReadFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError("cannot open " + path);
  std::ostringstream buf;
  buf << in.rdbuf();
  return buf.str();
}

absl::StatusOr<std::unique_ptr<client::Client>> Connect(const OnlineFlags& f) {
  absl::StatusOr<client::ClientOptions> o = ClientOptionsFrom(f);
  if (!o.ok()) return o.status();
  return client::Client::Connect(*o);
}

// FNV-1a over label and bytes: the same image imported under the same label twice has the
// same request id, so a second import adds nothing.
std::string ImportRequestId(const std::string& label, const std::string& bytes) {
  uint64_t h = 1469598103934665603ULL;
  auto mix = [&h](const std::string& s) {
    for (unsigned char c : s) {
      h ^= c;
      h *= 1099511628211ULL;
    }
  };
  mix(label);
  mix(std::string(1, '\0'));
  mix(bytes);
  return absl::StrFormat("import-%016x-%zu", h, bytes.size());
}

// A view's source as `views` shows it: the file it was added from, as given. Bytes outside
// printable ASCII become '?' (the server takes printable text only) and a path over the
// server's 128 bytes keeps its end, where the file name is.
std::string SourceOf(const std::string& path) {
  constexpr size_t kMax = 128;
  std::string out = path.size() > kMax ? "..." + path.substr(path.size() - (kMax - 3)) : path;
  for (char& c : out) {
    if (c < 0x20 || c > 0x7e) c = '?';
  }
  return out;
}

bool IsImage(const std::filesystem::path& p) {
  std::string ext = p.extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(), ::tolower);
  return ext == ".jpg" || ext == ".jpeg" || ext == ".png";
}

// A manifest, or a folder whose subfolders are labels holding that object's images.
absl::StatusOr<std::vector<ManifestEntry>> ImportEntries(const std::string& source) {
  std::error_code ec;
  if (!std::filesystem::is_directory(source, ec)) return ReadManifest(source);
  std::vector<ManifestEntry> out;
  for (const auto& dir : std::filesystem::directory_iterator(source, ec)) {
    if (!dir.is_directory()) continue;
    for (const auto& f : std::filesystem::directory_iterator(dir.path(), ec)) {
      if (f.is_regular_file() && IsImage(f.path())) {
        out.push_back({f.path().string(), dir.path().filename().string()});
      }
    }
  }
  if (ec) return absl::NotFoundError("cannot read folder " + source + ": " + ec.message());
  std::sort(out.begin(), out.end(),
            [](const ManifestEntry& a, const ManifestEntry& b) { return a.path < b.path; });
  if (out.empty()) {
    return absl::InvalidArgumentError("folder " + source +
                                      " has no LABEL/*.jpg|png images (one subfolder per object)");
  }
  return out;
}

int Import(client::Client& c, const OnlineFlags& f) {
  absl::StatusOr<std::vector<ManifestEntry>> entries = ImportEntries(f.import_source);
  if (!entries.ok()) return Fail(entries.status());
  std::atomic<size_t> done{0}, added{0}, duplicate{0};
  std::atomic<bool> stop{false};
  Progress progress;  // called under result.mu
  struct {
    core::Mutex mu;
    std::vector<std::string> failures ABSL_GUARDED_BY(mu);
    absl::Status fatal ABSL_GUARDED_BY(mu);
  } result;
  core::ParallelFor(entries->size(), f.import_threads, [&](size_t i, int) {
    if (stop) return;
    {
      const ManifestEntry& e = (*entries)[i];
      absl::StatusOr<std::string> bytes = ReadFile(e.path);
      absl::StatusOr<client::AddViewResult> r =
          bytes.ok() ? c.AddView(e.label, *bytes,
                                 {ImportRequestId(e.label, *bytes), "", SourceOf(e.path), "", 0})
                     : absl::StatusOr<client::AddViewResult>(bytes.status());
      core::MutexLock lock(&result.mu);
      if (r.ok()) {
        (r->duplicate ? duplicate : added)++;
      } else if (absl::IsUnavailable(r.status()) || absl::IsDeadlineExceeded(r.status())) {
        result.fatal = r.status();  // the server is gone: stop instead of failing every row
        stop = true;
      } else {
        result.failures.push_back(e.path + ": " + std::string(r.status().message()));
      }
      progress("import", ++done, entries->size());
    }
  });
  // Every worker has returned; the (uncontended) lock keeps the guarded reads checkable.
  core::MutexLock lock(&result.mu);
  if (!result.fatal.ok()) return Fail(result.fatal);
  const std::vector<std::string> failures = result.failures;
  if (f.json) {
    std::cout << nlohmann::json({{"views", entries->size()},
                                 {"added", added.load()},
                                 {"duplicates", duplicate.load()},
                                 {"failed", failures}})
                     .dump(2)
              << "\n";
  } else {
    std::cout << absl::StrFormat("%zu views: %zu added, %zu already there, %zu failed\n",
                                 entries->size(), added.load(), duplicate.load(), failures.size());
    for (const std::string& m : failures) std::cout << "  failed: " << m << "\n";
  }
  return failures.empty() ? 0 : static_cast<int>(absl::StatusCode::kInvalidArgument);
}

int AddViews(client::Client& cl, const OnlineFlags& f) {
  if (f.images.size() > 1 && (!f.mask.empty() || !f.request_id.empty())) {
    return Fail(absl::InvalidArgumentError("--mask and --request-id take one image only"));
  }
  nlohmann::json all = nlohmann::json::array();
  for (const std::string& path : f.images) {
    absl::StatusOr<std::string> bytes = ReadFile(path);
    if (!bytes.ok()) return Fail(bytes.status());
    client::AddViewOptions o;
    // Like import: the same image under the same label is the same view (added once).
    o.request_id = f.request_id.empty() ? ImportRequestId(f.label, *bytes) : f.request_id;
    o.source = SourceOf(path);
    if (!f.mask.empty()) {
      absl::StatusOr<std::string> m = ReadFile(f.mask);
      if (!m.ok()) return Fail(m.status());
      o.mask_png = *m;
    }
    absl::StatusOr<client::AddViewResult> r = cl.AddView(f.label, *bytes, o);
    if (!r.ok()) {
      return Fail(absl::Status(r.status().code(), path + ": " + std::string(r.status().message())));
    }
    if (f.json) {
      all.push_back(client::AddViewJson(path, *r));
    } else {
      std::cout << absl::StrFormat("%s: view %llu of \"%s\"%s, %d keypoints, model %lld\n", path,
                                   static_cast<unsigned long long>(r->view_id), f.label,
                                   r->duplicate ? " (already there)" : "", r->num_keypoints,
                                   static_cast<long long>(r->model_version));
    }
  }
  if (f.json) std::cout << all.dump(2) << "\n";
  return 0;
}

int Retrain(client::Client& cl, const OnlineFlags& f) {
  const client::RetrainOptions o = RetrainOptionsFrom(f.retrain_values, f.retrain_flags);
  if (!f.wait) {
    absl::StatusOr<client::RetrainProgress> p = cl.StartRetrain(o);
    if (!p.ok()) return Fail(p.status());
    std::cout << (f.json ? nlohmann::json({{"started", true}, {"phase", p->phase}}).dump() + "\n"
                         : "retrain started; follow it with `odufinder stats`\n");
    return 0;
  }
  Progress progress;
  absl::StatusOr<client::ModelStats> m =
      cl.Retrain(o, [&](const client::RetrainProgress& p) { progress(p.phase, p.done, p.total); });
  progress.Done();
  if (!m.ok()) return Fail(m.status());
  if (f.json) {
    std::cout << client::ModelStatsJson(*m).dump(2) << "\n";
  } else {
    std::cout << absl::StrFormat(
        "model %lld: %llu views, %llu objects, %llu words (K=%d, L=%d), %.1f s\n",
        static_cast<long long>(m->version), static_cast<unsigned long long>(m->views),
        static_cast<unsigned long long>(m->objects), static_cast<unsigned long long>(m->words),
        m->branching, m->levels, m->build_seconds);
  }
  return 0;
}

int CancelRetrain(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<bool> r = cl.CancelRetrain();
  if (!r.ok()) return Fail(r.status());
  std::cout << (f.json ? nlohmann::json({{"cancelled", *r}}).dump() + "\n"
                       : (*r ? "retrain cancelled\n" : "no retrain was running\n"));
  return 0;
}

int ListObjects(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<std::vector<client::ObjectInfo>> r = cl.ListObjects();
  if (!r.ok()) return Fail(r.status());
  nlohmann::json all = nlohmann::json::array();
  for (const client::ObjectInfo& o : *r) {
    if (f.json) {
      all.push_back(client::ObjectJson(o));
    } else {
      std::cout << absl::StrFormat("%6llu  %-40s %llu views\n",
                                   static_cast<unsigned long long>(o.object_id), o.label,
                                   static_cast<unsigned long long>(o.num_views));
    }
  }
  if (f.json) std::cout << all.dump(2) << "\n";
  if (!f.json) std::cout << r->size() << " objects\n";
  return 0;
}

int ListViews(client::Client& cl, const OnlineFlags& f) {
  auto r = cl.GetObject(f.target);
  if (!r.ok()) return Fail(r.status());
  nlohmann::json all = nlohmann::json::array();
  for (const client::ViewInfo& v : r->second) {
    if (f.json) {
      all.push_back(client::ViewJson(v));
    } else {
      std::cout << absl::StrFormat("%8llu  %dx%d  %4d keypoints  %s  %s\n",
                                   static_cast<unsigned long long>(v.view_id), v.image_width,
                                   v.image_height, v.num_keypoints, v.source, v.request_id);
    }
  }
  if (f.json) std::cout << all.dump(2) << "\n";
  return 0;
}

int DeleteView(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<bool> r = cl.DeleteView(f.view_id);
  if (!r.ok()) return Fail(r.status());
  std::cout << (f.json
                    ? nlohmann::json({{"deleted", f.view_id}, {"object_deleted", *r}}).dump() + "\n"
                    : absl::StrFormat("view %llu deleted%s\n",
                                      static_cast<unsigned long long>(f.view_id),
                                      *r ? " (and its object, it had no other view)" : ""));
  return 0;
}

int DeleteObject(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<uint64_t> r = cl.DeleteObject(f.target);
  if (!r.ok()) return Fail(r.status());
  std::cout << (f.json ? nlohmann::json({{"views_deleted", *r}}).dump() + "\n"
                       : absl::StrFormat("\"%s\" deleted with %llu views\n", f.target,
                                         static_cast<unsigned long long>(*r)));
  return 0;
}

int Stats(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<client::ServerStats> s = cl.GetStats();
  if (!s.ok()) return Fail(s.status());
  if (f.json) {
    std::cout << client::StatsJson(*s).dump(2) << "\n";
  } else {
    std::cout << absl::StrFormat(
        "%llu objects, %llu views, model %lld (%llu words), index %.1f MB, up %.0f s, "
        "%llu Recognize, %llu AddView%s\n",
        static_cast<unsigned long long>(s->objects), static_cast<unsigned long long>(s->views),
        static_cast<long long>(s->model_version), static_cast<unsigned long long>(s->words),
        s->index_memory_bytes / 1e6, s->uptime_seconds,
        static_cast<unsigned long long>(s->recognize_calls),
        static_cast<unsigned long long>(s->add_view_calls),
        s->retrain_running
            ? absl::StrFormat("; retrain running: %s %llu/%llu", s->retrain_progress.phase,
                              static_cast<unsigned long long>(s->retrain_progress.done),
                              static_cast<unsigned long long>(s->retrain_progress.total))
            : "");
    for (const auto& [name, calls] : s->calls_by_identity) {
      std::cout << absl::StrFormat("  %s: %llu calls\n", name,
                                   static_cast<unsigned long long>(calls));
    }
    for (const auto& [robot, calls] : s->calls_by_robot) {
      std::cout << absl::StrFormat("  robot %s: %llu recognize/add-view calls\n", robot,
                                   static_cast<unsigned long long>(calls));
    }
  }
  return 0;
}

int Backup(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<uint64_t> r = cl.Backup(f.backup_path);
  if (!r.ok()) return Fail(r.status());
  std::cout << (f.json ? nlohmann::json({{"name", f.backup_path}, {"bytes", *r}}).dump() + "\n"
                       : absl::StrFormat("backup written in the server's backup folder: %s "
                                         "(%llu bytes)\n",
                                         f.backup_path, static_cast<unsigned long long>(*r)));
  return 0;
}

int Health(client::Client& cl, const OnlineFlags& f) {
  absl::StatusOr<bool> r = cl.Health();
  if (!r.ok()) return Fail(r.status());
  std::cout << (f.json ? nlohmann::json({{"serving", *r}}).dump() + "\n"
                       : (*r ? "SERVING\n" : "NOT_SERVING\n"));
  return *r ? 0 : static_cast<int>(absl::StatusCode::kUnavailable);
}

}  // namespace

void AddConnectionFlags(CLI::App* c, OnlineFlags& f) {
  c->add_option("--tls-ca", f.tls_ca, "PEM CA the server's certificate must chain to: use TLS");
  c->add_option("--tls-cert", f.tls_cert, "PEM client certificate (mTLS; with --tls-key)");
  c->add_option("--tls-key", f.tls_key, "PEM private key of --tls-cert");
  c->add_option("--tls-server-name", f.tls_server_name,
                "name the server's certificate must carry, when not --server's host");
  c->add_option("--token-file", f.token_file,
                "file holding the bearer token (default: $ODUFINDER_TOKEN)");
}

std::vector<std::string> AddSharedFlags(CLI::App& app, OnlineFlags& f) {
  const std::string group = "Before the command: for the commands that talk to a server";
  app.add_option("--server", f.server,
                 "odufinder-server address HOST[:PORT] (port 50051 when left out; replicas: "
                 "H:P,H:P or dns:///NAME:PORT)")
      ->group(group);
  app.add_flag("--json", f.json, "JSON output")->group(group);
  app.add_option("--deadline", f.deadline_s, "seconds per call")->group(group);
  const size_t before = app.get_options().size();
  AddConnectionFlags(&app, f);
  std::vector<std::string> names = {"--server", "--json", "--deadline"};
  const std::vector<CLI::Option*> all = app.get_options();
  for (size_t i = before; i < all.size(); ++i) {
    all[i]->group(group);
    names.push_back(all[i]->get_name());
  }
  return names;
}

absl::StatusOr<client::ClientOptions> ClientOptionsFrom(const OnlineFlags& f) {
  client::ClientOptions o;
  o.address = f.server;
  o.deadline_s = f.deadline_s;
  o.tls_server_name = f.tls_server_name;
  const std::pair<const std::string*, std::string*> files[] = {
      {&f.tls_ca, &o.tls_root_certs_pem},
      {&f.tls_cert, &o.tls_cert_chain_pem},
      {&f.tls_key, &o.tls_private_key_pem}};
  for (const auto& [path, into] : files) {
    if (path->empty()) continue;
    absl::StatusOr<std::string> text = ReadFile(*path);
    if (!text.ok()) return text.status();
    *into = *std::move(text);
  }
  if (!f.token_file.empty()) {
    absl::StatusOr<std::string> token = ReadFile(f.token_file);
    if (!token.ok()) return token.status();
    o.token = *std::move(token);
    if (!o.token.empty() && o.token.back() == '\n') o.token.pop_back();
    if (!o.token.empty() && o.token.back() == '\r') o.token.pop_back();
    if (o.token.empty())
      return absl::InvalidArgumentError("--token-file " + f.token_file + " is empty");
  } else if (const char* env = std::getenv("ODUFINDER_TOKEN"); env != nullptr && *env != '\0') {
    o.token = env;
  }
  return o;
}

std::vector<CLI::App*> AddOnlineCommands(CLI::App& app, OnlineFlags& f) {
  std::vector<CLI::App*> cmds;
  auto common = [&](CLI::App* c) {
    c->add_option("--server", f.server,
                  "odufinder-server address HOST:PORT (replicas: H:P,H:P or dns:///NAME:PORT)")
        ->capture_default_str();
    c->add_flag("--json", f.json, "JSON output");
    c->add_option("--deadline", f.deadline_s, "seconds per call")->capture_default_str();
    AddConnectionFlags(c, f);
    cmds.push_back(c);
    return c;
  };
  CLI::App* imp = common(app.add_subcommand(
      "import", "add every view of a catalog manifest or LABEL/ folder tree (idempotent)"));
  imp->add_option("source", f.import_source, "CATALOG.tsv or a folder of LABEL/ folders")
      ->required();
  imp->add_option("--threads", f.import_threads, "uploads in parallel")->capture_default_str();
  CLI::App* add = common(app.add_subcommand("add-view", "add views of one object"));
  add->add_option("label", f.label, "object label")->required();
  add->add_option("images", f.images, "image files")->required();
  add->add_option("--mask", f.mask, "PNG mask of pixels to ignore (one image only)");
  add->add_option("--request-id", f.request_id, "idempotency key (one image only)");
  CLI::App* rt = common(app.add_subcommand("retrain", "rebuild the tree and index on the server"));
  rt->add_flag("--wait", f.wait, "follow the progress until the new model is in use");
  // The defaults shown are the server's for a first model; a retrain changes only the options
  // given and keeps the current model's others.
  f.retrain_flags = core::AddModelOptionFlags(rt, &f.retrain_values);
  common(app.add_subcommand("cancel-retrain", "cancel the running retrain"));
  common(app.add_subcommand("objects", "list the objects"));
  CLI::App* views = common(app.add_subcommand("views", "list the views of an object"));
  views->add_option("label", f.target, "object label")->required();
  CLI::App* dv = common(app.add_subcommand("delete-view", "delete one view"));
  dv->add_option("id", f.view_id, "view id")->required();
  CLI::App* dobj = common(app.add_subcommand("delete-object", "delete an object and its views"));
  dobj->add_option("label", f.target, "object label")->required();
  common(app.add_subcommand("stats", "library and server statistics"));
  CLI::App* bk = common(app.add_subcommand(
      "backup", "write a consistent copy of the database on the server's machine"));
  bk->add_option("name", f.backup_path,
                 "file name inside the server's --backup-dir (must not exist)")
      ->required();
  common(app.add_subcommand("health", "is the server serving? (exit 0 = SERVING)"));
  return cmds;
}

client::RetrainOptions RetrainOptionsFrom(const core::ModelOptions& v,
                                          const core::ModelOptionFlags& given) {
  client::RetrainOptions o;
  auto set = [&given](const char* path, auto& to, const auto& value) {
    if (core::Given(given, path)) to = value;
  };
  set("tree.branching", o.branching, v.tree.branching);
  set("tree.levels", o.levels, v.tree.levels);
  set("tree.seed", o.seed, v.tree.seed);
  set("tree.max_iterations", o.max_iterations, v.tree.max_iterations);
  set("features.max_image_side", o.max_image_side, v.features.max_image_side);
  set("features.min_image_side", o.min_image_side, v.features.min_image_side);
  set("features.upsample_first_octave", o.upsample_first_octave, v.features.upsample_first_octave);
  set("features.contrast_threshold", o.contrast_threshold, v.features.contrast_threshold);
  set("features.edge_threshold", o.edge_threshold, v.features.edge_threshold);
  set("features.max_keypoints", o.max_keypoints, v.features.max_keypoints);
  set("features.root_sift", o.root_sift, v.features.root_sift);
  set("features.extractor", o.extractor, v.features.extractor);
  set("index.stop_word_fraction", o.stop_word_fraction, v.index.stop_word_fraction);
  set("index.idf_refresh_fraction", o.idf_refresh_fraction, v.index.idf_refresh_fraction);
  set("max_training_descriptors", o.max_training_descriptors, v.max_training_descriptors);
  return o;
}

int RunOnline(const CLI::App& cmd, const OnlineFlags& f) {
  absl::StatusOr<std::unique_ptr<client::Client>> c = Connect(f);
  if (!c.ok()) return Fail(c.status());
  client::Client& cl = **c;
  const std::string& name = cmd.get_name();
  if (name == "import") return Import(cl, f);
  if (name == "add-view") return AddViews(cl, f);
  if (name == "retrain") return Retrain(cl, f);
  if (name == "cancel-retrain") return CancelRetrain(cl, f);
  if (name == "objects") return ListObjects(cl, f);
  if (name == "views") return ListViews(cl, f);
  if (name == "delete-view") return DeleteView(cl, f);
  if (name == "delete-object") return DeleteObject(cl, f);
  if (name == "stats") return Stats(cl, f);
  if (name == "backup") return Backup(cl, f);
  if (name == "health") return Health(cl, f);
  return Fail(absl::InternalError("unknown online command " + name));
}

int RecognizeOnline(const OnlineFlags& f, const std::vector<std::string>& images,
                    const std::string& annotate, const client::RecognizeOptions& options,
                    int in_flight) {
  absl::StatusOr<std::unique_ptr<client::Client>> c = Connect(f);
  if (!c.ok()) return Fail(c.status());
  // All files first, so that a missing one fails before any call; then in_flight at a time.
  std::vector<std::string> files;
  for (const std::string& path : images) {
    absl::StatusOr<std::string> bytes = ReadFile(path);
    if (!bytes.ok()) return Fail(bytes.status());
    files.push_back(*std::move(bytes));
  }
  client::RecognizeOptions o = options;
  o.evidence = o.evidence || !annotate.empty();  // --annotate draws it
  absl::StatusOr<std::vector<absl::StatusOr<client::Recognition>>> results =
      (*c)->RecognizeAll(std::vector<std::string_view>(files.begin(), files.end()), o, in_flight);
  if (!results.ok()) return Fail(results.status());
  nlohmann::json all = nlohmann::json::array();
  for (size_t i = 0; i < images.size(); ++i) {
    const absl::StatusOr<client::Recognition>& r = (*results)[i];
    if (!r.ok()) {
      return Fail(
          absl::Status(r.status().code(), images[i] + ": " + std::string(r.status().message())));
    }
    if (!annotate.empty()) {
      cv::Mat img = cv::imread(images[i], cv::IMREAD_COLOR);
      DrawRecognition(&img, *r);
      if (absl::Status s = WriteImage(AnnotationPath(annotate, i, images.size()), img); !s.ok()) {
        return Fail(s);
      }
    }
    if (f.json) {
      if (options.evidence) {
        all.push_back(client::RecognitionJson(images[i], *r));
      } else {  // asked for --annotate's drawing only
        client::Recognition plain = *r;
        plain.evidence.reset();
        for (client::Detection& d : plain.detections) d.matched_keypoints.clear();
        all.push_back(client::RecognitionJson(images[i], plain));
      }
      continue;
    }
    std::cout << images[i] << ": " << (r->unknown ? "unknown" : "") << "\n";
    for (const client::Detection& d : r->detections) {
      if (!d.accepted) continue;
      std::cout << absl::StrFormat("  %-24s confidence %.2f  score %.3f  inliers %3d", d.label,
                                   d.confidence, d.score, d.inliers);
      if (d.box) {
        std::cout << absl::StrFormat("  box %dx%d+%d+%d", d.box->width, d.box->height, d.box->x,
                                     d.box->y);
      }
      std::cout << "\n";
    }
    std::cout << absl::StrFormat("  model %lld, %d keypoints, server %.1f ms, round trip %.1f ms\n",
                                 static_cast<long long>(r->model_version), r->num_keypoints,
                                 r->times.total_ms, r->round_trip_ms);
  }
  if (f.json) std::cout << all.dump(2) << "\n";
  return 0;
}

int EvalOnline(const OnlineFlags& f, const std::string& queries_path,
               const std::string& report_path, bool with_outcomes, int threads,
               const client::RecognizeOptions& options) {
  absl::StatusOr<std::unique_ptr<client::Client>> c = Connect(f);
  if (!c.ok()) return Fail(c.status());
  absl::StatusOr<std::vector<ManifestEntry>> queries = ReadManifest(queries_path);
  if (!queries.ok()) return Fail(queries.status());
  EvalOptions eo;
  eo.threads = threads;
  client::Client& cl = **c;
  absl::StatusOr<EvalReport> report =
      EvaluateWith(*queries, eo, [&](const ManifestEntry& q) -> absl::StatusOr<Answer> {
        absl::StatusOr<std::string> bytes = ReadFile(q.path);
        if (!bytes.ok()) return bytes.status();
        client::RecognizeOptions o = options;
        o.top_n = std::max(o.top_n, 5);
        absl::StatusOr<client::Recognition> r = cl.Recognize(*bytes, o);
        if (!r.ok()) return r.status();
        Answer a;
        a.unknown = r->unknown;
        for (const client::Detection& d : r->detections) a.labels.push_back(d.label);
        if (!r->detections.empty()) {
          a.confidence = r->detections[0].confidence;
          a.score = r->detections[0].score;
          a.inliers = r->detections[0].inliers;
        }
        a.features_ms = r->times.features_ms;
        return a;
      });
  if (!report.ok()) return Fail(report.status());
  if (absl::Status s = report->Emit(f.json, with_outcomes, report_path); !s.ok()) return Fail(s);
  return 0;
}

}  // namespace odu::cli
