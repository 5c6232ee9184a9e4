#include "service.h"

#include <algorithm>
#include <chrono>
#include <iostream>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <utility>

#include "fault_points.h"
#include "logic.h"
#include "mps/error.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"
#include "stream_region_source.h"

namespace mps::server {
namespace {

using Clock = std::chrono::steady_clock;

// Runs `body`, mapping whatever it throws to a status; an error it returns without details
// gets its code's ErrorInfo (see error_status).
template <typename Body>
grpc::Status guarded(Body&& body) {
  try {
    const grpc::Status status = body();
    if (status.ok() || !status.error_details().empty()) return status;
    return error_status(status.error_code(), status.error_message());
  } catch (...) {
    return to_status(std::current_exception());
  }
}

}  // namespace

Caller MpsService::admit(const grpc::ServerContext* context, std::string_view method,
                         const std::string* id) const {
  std::vector<std::string_view> authorization;
  if (context != nullptr) {  // null: a test calling the handler directly, with no metadata
    const auto [first, last] = context->client_metadata().equal_range("authorization");
    for (auto it = first; it != last; ++it) {
      authorization.emplace_back(it->second.data(), it->second.size());
    }
  }
  Caller caller = access_.admit(method, authorization);
  if (id != nullptr) registry_.check_owner(*id, caller.tenant);
  return caller;
}

// Bytes decoding a payload of `payload` bytes may hold beside it, at its peak: the decoder's own
// copy of the points (Draco's point cloud, as large as a raw payload), the PointSet made from it,
// whose doubles take up to twice what a float32 payload does, and the decoder's buffers: 3.5 times
// the payload, measured (a float32 upload of 1M points with normals, 24 MB, peaked at 102 MB over
// the server's footprint without a store). A quantized Draco payload decodes to more than that,
// but never to more points than --max-upload-points allows.
std::size_t decode_bytes(std::size_t payload, const Limits& limits) {
  const std::size_t most_points = limits.max_upload_points * 2 * sizeof(Vec3);
  return std::min(3 * payload + payload / 2, 2 * most_points);
}

namespace {

// What writing an upload's input to a store holds beside the PointSet, at its peak: the lossless
// encoding's Draco point cloud, its buffer (grown by doubling) and the string copied from it, then
// the sealed record made from that string: four times the points' bytes, measured (with the SQLite
// store, 1M points with normals peaked at 222 MB over the server's footprint, 2M without at
// 218 MB: 4.6 and 4.5 times the points' 48 MB).
std::size_t store_write_bytes(const PointSet& points) {
  return 4 * (points.positions.size() + points.normals.size()) * sizeof(Vec3) + (1 << 20);
}

// Decodes an upload that arrived and adds its hierarchy for `tenant`: the id. Its reservation
// follows what is held: the payload and its decoding, then the points (their reservation becomes
// the input's hold in add) and, with a store, what writing them takes.
std::string add_upload(Registry& registry, ReceivedUpload upload, const std::string& tenant,
                       v1::UploadResponse* response) {
  const Limits& limits = registry.limits();
  MemoryBudget::Reservation& held = upload.held;
  held.grow(decode_bytes(upload.payload.size(), limits), upload.what + " being decoded");
  PointSet points = decode_upload(upload.payload.view(), upload.header.format(), limits);
  response->set_points(points.size());
  response->set_has_normals(points.has_normals());
  response->set_bytes_received(upload.payload.size());
  upload.payload = UploadBuffer();
  const std::size_t input = (points.positions.size() + points.normals.size()) * sizeof(Vec3);
  const std::size_t writing = registry.has_store() ? store_write_bytes(points) : 0;
  if (input + writing > held.bytes()) {
    held.grow(input + writing - held.bytes(), upload.what + " being stored");
  } else {
    held.resize(input + writing);
  }
  held.resize(writing);
  MemoryBudget::Reservation points_held = registry.budget().adopt(input);
  const std::string id =
      registry.add(upload.header.name(), std::move(points), tenant, std::move(points_held));
  held.release();
  return id;
}

// Ends an upload stored as it arrived: its last chunk, its checks, then, unless the client has
// gone meanwhile, the commit that makes its hierarchy: the id. Until the commit nothing of it is
// listed, counted or kept (dropped, its writer removes its chunks).
std::string commit_stored_upload(grpc::ServerContext* context, Registry& registry,
                                 ReceivedUpload upload, v1::UploadResponse* response) {
  StoredUpload& stored = *upload.stored;
  stored.finish();
  response->set_points(stored.summary().points);
  response->set_has_normals(stored.summary().has_normals);
  response->set_bytes_received(upload.received);
  const auto cancelled = [&] { return context->IsCancelled(); };
  // A test's moment: every chunk stored, the hierarchy not yet made.
  fault::hit("upload.before_commit", cancelled);
  if (cancelled()) {
    throw ServiceError(grpc::StatusCode::CANCELLED,
                       "the upload was cancelled before it was committed; nothing was kept");
  }
  const InputSummary summary = stored.summary();
  return registry.commit_upload(stored.take_pending(), summary);
}

}  // namespace

grpc::Status MpsService::Upload(grpc::ServerContext* context,
                                grpc::ServerReader<v1::UploadRequest>* reader,
                                v1::UploadResponse* response) {
  return guarded([&] {
    const Caller caller = admit(context, "Upload");
    // Each upload holds a thread while it arrives: a tenant may run only a few at once.
    const TenantUploads::Slot slot =
        uploads_.acquire(caller.tenant, registry_.limits().max_tenant_uploads);
    ReceivedUpload upload;
    const grpc::Status received =
        receive_upload(context, reader, registry_, watchdog_, caller.tenant, &upload);
    if (!received.ok()) return received;
    if (context->IsCancelled()) {
      return grpc::Status(grpc::StatusCode::CANCELLED, "the upload was cancelled");
    }
    const std::string id =
        upload.stored ? commit_stored_upload(context, registry_, std::move(upload), response)
                      : add_upload(registry_, std::move(upload), caller.tenant, response);
    fault::hit("upload.stored", [&] { return context->IsCancelled(); });
    if (context->IsCancelled()) {
      // The client is gone or its deadline passed: it will not learn the id, so nothing stays.
      try {
        registry_.remove(id);
      } catch (const std::exception& e) {
        std::cerr << "mps-server: cannot undo the cancelled upload '" << id << "': " << e.what()
                  << "\n";
      }
      return grpc::Status(grpc::StatusCode::CANCELLED,
                          "the upload was cancelled before its reply; nothing was kept");
    }
    response->set_id(id);
    return grpc::Status::OK;
  });
}

bool MpsService::wait_for_analyses(std::chrono::steady_clock::time_point deadline) {
  std::unique_lock lock(analyses_mutex_);
  return analyses_done_.wait_until(
      lock, deadline, [&] { return analyses_running_ == 0 && deferred_running_ == 0; });
}

MpsService::~MpsService() {
  // A deferred synthesis always ends (nothing cancels it), within the time of one synthesis.
  std::unique_lock lock(analyses_mutex_);
  analyses_done_.wait(lock, [&] { return deferred_running_ == 0; });
}

void MpsService::start_deferred(std::shared_ptr<const Model> model,
                                MemoryBudget::Reservation work) {
  {
    std::lock_guard lock(analyses_mutex_);
    ++deferred_running_;
  }
  try {
    std::thread([this, model = std::move(model), work = std::move(work)]() mutable {
      model->finish();  // never throws: errors go to the levels' readers
      work.release();
      model.reset();
      {
        std::lock_guard lock(analyses_mutex_);
        --deferred_running_;
      }
      analyses_done_.notify_all();
    }).detach();
  } catch (...) {
    // No thread: the first reader of a finer level makes them (Model::level).
    {
      std::lock_guard lock(analyses_mutex_);
      --deferred_running_;
    }
    analyses_done_.notify_all();
  }
}

std::shared_ptr<AnalysisJob> MpsService::start_analysis(const v1::AnalyzeRequest& request) {
  const auto job = std::make_shared<AnalysisJob>();
  {
    std::lock_guard lock(analyses_mutex_);
    ++analyses_running_;
  }
  struct Uncount {  // undoes the count if the thread cannot start
    MpsService* service;
    bool armed = true;
    ~Uncount() {
      if (!armed) return;
      std::lock_guard lock(service->analyses_mutex_);
      --service->analyses_running_;
    }
  } uncount{this};
  std::thread([this, job, id = request.id(), options = request.options()] {
    run_analysis_job(registry_, id, options, *job);
    {
      std::lock_guard lock(analyses_mutex_);
      --analyses_running_;
    }
    analyses_done_.notify_all();
  }).detach();
  uncount.armed = false;
  return job;
}

grpc::Status MpsService::Analyze(grpc::ServerContext* context, const v1::AnalyzeRequest* request,
                                 grpc::ServerWriter<v1::AnalyzeResponse>* writer) {
  return guarded([&] {
    admit(context, "Analyze", &request->id());
    const std::shared_ptr<AnalysisJob> job = start_analysis(*request);
    return relay_analysis(*job, registry_, context, request->id(), writer);
  });
}

grpc::Status MpsService::StreamLevels(grpc::ServerContext* context,
                                      const v1::StreamLevelsRequest* request,
                                      grpc::ServerWriter<v1::StreamLevelsResponse>* writer) {
  return guarded([&] {
    const Caller caller = admit(context, "StreamLevels", &request->id());
    const Registry::StreamSlot slot = registry_.acquire_stream(request->follow(), caller.tenant);
    // The snapshot is taken once: this part of the stream reads one version whatever lands.
    Snapshot snapshot = registry_.snapshot(request->id(), request->version());
    const auto cancelled = [&] { return context->IsCancelled() || registry_.shutting_down(); };
    const Emit emit = [&](const v1::StreamLevelsResponse& m) { return writer->Write(m); };
    std::optional<Snapshot> sent;  // the version this stream sent last, when it sends deltas
    for (;;) {
      const StreamPlan plan =
          plan_stream(*snapshot.model, *request, registry_.limits().max_message_bytes);
      // Encoding memory is held for one version's part, level by level as it is made and sent
      // (stream_version); a follower waiting holds none.
      MemoryBudget::Reservation encoding = registry_.budget().reserve(
          stream_base_bytes(plan), "a stream of '" + request->id() + "'");
      if (!stream_version(request->id(), snapshot, plan, emit, cancelled, &registry_.payloads(),
                          sent ? &*sent : nullptr, &encoding)) {
        return grpc::Status(grpc::StatusCode::CANCELLED, "the stream was cancelled");
      }
      if (!request->follow()) return grpc::Status::OK;
      // What the client now holds: the next version's deltas are against it, whichever versions
      // it skips (the model stays alive here until then; edits share most of it).
      if (plan.deltas) sent = snapshot;
      std::optional<Snapshot> next;
      while (!next) {
        if (cancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
        try {
          next = registry_.wait_for_change(request->id(), snapshot.version,
                                           std::chrono::milliseconds(100));
        } catch (const ServiceError& e) {
          // A followed hierarchy that disappears ends the stream normally.
          if (e.code() == grpc::StatusCode::NOT_FOUND) return grpc::Status::OK;
          throw;
        }
        // A version that changes nothing in a region follower's region is skipped
        // (StreamRegion in mps.proto); the next one is compared with it.
        if (next && next->model && !reaches_region(*snapshot.model, *next->model, plan)) {
          snapshot = *std::exchange(next, std::nullopt);
          if (fault::any_armed()) fault::hit("stream.region-skipped", cancelled);
        }
      }
      snapshot = *next;
    }
  });
}

namespace {

// OK unless a request expects a version (not 0) other than the current one: a test-and-set
// conflict, like the one install() reports, answers ABORTED (see mps.proto).
grpc::Status check_expected_version(const std::string& id, std::uint64_t expected,
                                    std::uint64_t current) {
  if (expected == 0 || expected == current) return grpc::Status::OK;
  return error_status(grpc::StatusCode::ABORTED,
                      "expected version " + std::to_string(expected) + " of '" + id +
                          "', but the current version is " + std::to_string(current),
                      error_info(v1::ErrorInfo::VERSION_MISMATCH, id, current));
}

}  // namespace

EditControl MpsService::edit_control(const grpc::ServerContext* context) const {
  EditControl control;
  control.cancelled = [this, context] {
    return (context != nullptr && context->IsCancelled()) || registry_.shutting_down();
  };
  if (fault::any_armed()) {
    control.level_made = [cancelled = control.cancelled](int level) {
      fault::hit("edit.scaled-level-" + std::to_string(level), cancelled);
    };
  }
  return control;
}

grpc::Status MpsService::Edit(grpc::ServerContext* context, const v1::EditRequest* request,
                              v1::EditResponse* response) {
  return guarded([&] {
    admit(context, "Edit", &request->id());
    auto writer_lock = registry_.lock_writer(request->id());
    const Snapshot snapshot = registry_.snapshot(request->id());
    const grpc::Status expected =
        check_expected_version(request->id(), request->expected_version(), snapshot.version);
    if (!expected.ok()) return expected;
    // The next version is built beside the current one: reserve its bytes (and the synthesis's
    // working memory, about as much) before building it.
    const std::size_t current = model_bytes(*snapshot.model);
    MemoryBudget::Reservation held = registry_.budget().reserve(
        current, "an edit of '" + request->id() + "'");
    MemoryBudget::Reservation work = registry_.budget().reserve(
        current, "an edit of '" + request->id() + "'");
    const auto start = Clock::now();
    // A scale synthesizes its levels here, holding the writer lock: it stops between levels
    // once its caller has gone (cancelled, past its deadline) or the server shuts down.
    EditOutcome outcome = apply_edit(*snapshot.model, *request, edit_control(context));
    const double seconds = std::chrono::duration<double>(Clock::now() - start).count();
    // An edit that changes nothing is answered as what it is: the same version (and its
    // reservation goes back unused).
    const std::shared_ptr<const Model> model = outcome.model;
    const std::uint64_t version =
        model ? registry_.install(request->id(), snapshot.version, model, std::nullopt,
                                  std::move(held))
              : snapshot.version;
    if (model && outcome.deferred) {
      // Installed and durable: the finer levels are made now, on a thread of their own, while
      // readers of the version wait for them level by level (Model::deformed_deferred). The
      // synthesis keeps its working memory until it ends.
      start_deferred(model, std::move(work));
    }
    response->set_id(request->id());
    response->set_version(version);
    response->set_points_moved(outcome.points_moved);
    response->set_attribute_points_changed(outcome.attribute_points_changed);
    response->set_levels_pending(model && outcome.deferred);
    wire::to_proto(seconds, response->mutable_resynthesis_duration());
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::GetInfo(grpc::ServerContext* context, const v1::GetInfoRequest* request,
                                 v1::HierarchyInfo* response) {
  return guarded([&] {
    admit(context, "GetInfo", &request->id());
    fill_info(registry_.view(request->id(), request->version()), response);
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::List(grpc::ServerContext* context, const v1::ListRequest* request,
                              v1::ListResponse* response) {
  return guarded([&] {
    const Caller caller = admit(context, "List");
    // Room for the reply's framing and status beside the entries.
    const std::size_t max_bytes = registry_.limits().max_message_bytes - (std::size_t(64) << 10);
    list_page(registry_.list(caller.tenant), *request, response, max_bytes);
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::Delete(grpc::ServerContext* context, const v1::DeleteRequest* request,
                                v1::DeleteResponse* response) {
  return guarded([&] {
    admit(context, "Delete", &request->id());
    registry_.remove(request->id());
    response->set_id(request->id());
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::Revert(grpc::ServerContext* context,
                                const v1::RevertRequest* request, v1::RevertResponse* response) {
  return guarded([&] {
    admit(context, "Revert", &request->id());
    if (request->to_version() == 0) {
      throw InvalidInput("to_version must name a version (1 or more)");
    }
    auto writer_lock = registry_.lock_writer(request->id());
    const Snapshot current = registry_.snapshot(request->id());
    const grpc::Status expected =
        check_expected_version(request->id(), request->expected_version(), current.version);
    if (!expected.ok()) return expected;
    response->set_id(request->id());
    if (request->to_version() == current.version) {
      response->set_version(current.version);
      return grpc::Status::OK;
    }
    // The old version, synthesized again, becomes the new one as it is.
    Snapshot old = registry_.snapshot(request->id(), request->to_version());
    MemoryBudget::Reservation held = registry_.budget().reserve(
        model_bytes(*old.model), "a revert of '" + request->id() + "'");
    response->set_version(registry_.install(request->id(), current.version, std::move(old.model),
                                            std::nullopt, std::move(held)));
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::ExportLevel(grpc::ServerContext* context,
                                     const v1::ExportLevelRequest* request,
                                     grpc::ServerWriter<v1::ExportLevelResponse>* writer) {
  return guarded([&] {
    admit(context, "ExportLevel", &request->id());
    const Snapshot snapshot = registry_.snapshot(request->id(), request->version());
    const MemoryBudget::Reservation held = registry_.budget().reserve(
        estimated_export_bytes(*snapshot.model, request->level(), request->ascii()),
        "an export of '" + request->id() + "'");
    const std::string ply = export_level(*snapshot.model, int(request->level()), request->ascii(),
                                         request->double_precision());
    const auto chunks = wire::split_chunks(
        ply, max_chunk_data(registry_.limits().max_message_bytes, request->id().size()));
    v1::ExportLevelResponse message;
    message.set_id(request->id());
    message.set_version(snapshot.version);
    message.set_level(request->level());
    message.set_point_count(snapshot.model->level(int(request->level())).size());
    message.set_chunk_count(std::uint32_t(chunks.size()));
    for (std::size_t i = 0; i < chunks.size(); ++i) {
      if (context->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
      message.set_chunk_index(std::uint32_t(i));
      message.set_data(chunks[i].data(), chunks[i].size());
      if (!writer->Write(message)) {
        return grpc::Status(grpc::StatusCode::CANCELLED, "the client went away");
      }
    }
    return grpc::Status::OK;
  });
}

}  // namespace mps::server
