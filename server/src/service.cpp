#include "service.h"

#include <chrono>
#include <mutex>
#include <string>

#include "logic.h"
#include "mps/wire/codec.h"
#include "mps/wire/convert.h"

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

grpc::Status MpsService::Upload(grpc::ServerContext* context,
                                grpc::ServerReader<v1::UploadRequest>* reader,
                                v1::UploadResponse* response) {
  return guarded([&] {
    const Limits& limits = registry_.limits();
    v1::UploadRequest message;
    if (!reader->Read(&message) || !message.has_header()) {
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                          "an upload must start with its header");
    }
    const v1::UploadHeader header = message.header();
    if (header.total_bytes() > limits.max_upload_bytes) {
      return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                          "the upload has " + std::to_string(header.total_bytes()) +
                              " bytes; the server's limit is " +
                              std::to_string(limits.max_upload_bytes),
                          limit_info("max-upload-mb", limits.max_upload_bytes >> 20));
    }
    std::string payload;
    payload.reserve(header.total_bytes());
    while (reader->Read(&message)) {
      if (!message.has_chunk()) {
        return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "a second upload header");
      }
      if (payload.size() + message.chunk().size() > limits.max_upload_bytes) {
        return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                            "the upload exceeds the server's limit of " +
                                std::to_string(limits.max_upload_bytes) + " bytes",
                            limit_info("max-upload-mb", limits.max_upload_bytes >> 20));
      }
      payload += message.chunk();
    }
    if (context->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
    PointSet points = decode_upload(payload, header.format(), limits);
    response->set_points(points.size());
    response->set_has_normals(points.has_normals());
    response->set_bytes_received(payload.size());
    response->set_id(registry_.add(header.name(), std::move(points)));
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::Analyze(grpc::ServerContext* context, const v1::AnalyzeRequest* request,
                                 grpc::ServerWriter<v1::AnalyzeResponse>* writer) {
  return guarded([&] {
    auto writer_lock = registry_.lock_writer(request->id());
    const EntryView view = registry_.view(request->id());
    registry_.reserve(estimated_model_bytes(*view.input));

    // Analysis may report from worker threads; writes are serialized and throttled.
    std::mutex write_mutex;
    auto last_write = Clock::now() - std::chrono::seconds(1);
    std::string last_stage;
    const ProgressCallback progress = [&](const Progress& p) {
      if (context->IsCancelled() || registry_.shutting_down()) return false;
      std::lock_guard lock(write_mutex);
      const auto now = Clock::now();
      if (p.stage != last_stage || now - last_write > std::chrono::milliseconds(50)) {
        last_stage = p.stage;
        last_write = now;
        v1::AnalyzeResponse message;
        v1::AnalyzeProgress* out = message.mutable_progress();
        out->set_stage(p.stage);
        out->set_level(p.level);
        out->set_fraction(p.fraction);
        writer->Write(message);
      }
      return true;
    };
    AnalysisOutcome outcome = run_analysis(*view.input, request->options(), progress);
    if (context->IsCancelled()) return grpc::Status(grpc::StatusCode::CANCELLED, "cancelled");
    const std::uint64_t version = registry_.install(request->id(), view.snapshot.version,
                                                    outcome.model, outcome.stats);
    v1::AnalyzeResponse message;
    v1::AnalysisSummary* summary = message.mutable_summary();
    wire::to_proto(outcome.stats, summary);
    summary->set_id(request->id());
    summary->set_version(version);
    writer->Write(message);
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::StreamLevels(grpc::ServerContext* context,
                                      const v1::StreamLevelsRequest* request,
                                      grpc::ServerWriter<v1::StreamLevelsResponse>* writer) {
  return guarded([&] {
    const Registry::StreamSlot slot = registry_.acquire_stream();
    // The snapshot is taken once: this part of the stream reads one version whatever lands.
    Snapshot snapshot = registry_.snapshot(request->id(), request->version());
    const auto cancelled = [&] { return context->IsCancelled() || registry_.shutting_down(); };
    const Emit emit = [&](const v1::StreamLevelsResponse& m) { return writer->Write(m); };
    for (;;) {
      const StreamPlan plan = plan_stream(*snapshot.model, *request);
      if (!stream_version(request->id(), snapshot, plan, emit, cancelled, &registry_.payloads())) {
        return grpc::Status(grpc::StatusCode::CANCELLED, "the stream was cancelled");
      }
      if (!request->follow()) return grpc::Status::OK;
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
      }
      snapshot = *next;
    }
  });
}

grpc::Status MpsService::Edit(grpc::ServerContext* /*context*/, const v1::EditRequest* request,
                              v1::EditResponse* response) {
  return guarded([&] {
    auto writer_lock = registry_.lock_writer(request->id());
    const Snapshot snapshot = registry_.snapshot(request->id());
    if (request->expected_version() != 0 && request->expected_version() != snapshot.version) {
      // A test-and-set conflict, like the one install() reports: ABORTED (see mps.proto).
      return error_status(grpc::StatusCode::ABORTED,
                          "expected version " + std::to_string(request->expected_version()) +
                              " of '" + request->id() + "', but the current version is " +
                              std::to_string(snapshot.version),
                          error_info(v1::ErrorInfo::VERSION_MISMATCH, request->id(),
                                     snapshot.version));
    }
    const auto start = Clock::now();
    EditOutcome outcome = apply_edit(*snapshot.model, *request);
    const double seconds = std::chrono::duration<double>(Clock::now() - start).count();
    // An edit that changes nothing is answered as what it is: the same version.
    const std::uint64_t version =
        outcome.model ? registry_.install(request->id(), snapshot.version, std::move(outcome.model))
                      : snapshot.version;
    response->set_id(request->id());
    response->set_version(version);
    response->set_points_moved(outcome.points_moved);
    wire::to_proto(seconds, response->mutable_resynthesis_duration());
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::GetInfo(grpc::ServerContext* /*context*/,
                                 const v1::GetInfoRequest* request, v1::HierarchyInfo* response) {
  return guarded([&] {
    fill_info(registry_.view(request->id()), response);
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::List(grpc::ServerContext* /*context*/,
                              const v1::ListRequest* request, v1::ListResponse* response) {
  return guarded([&] {
    list_page(registry_.list(), *request, response);
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::Delete(grpc::ServerContext* /*context*/,
                                const v1::DeleteRequest* request, v1::DeleteResponse* response) {
  return guarded([&] {
    registry_.remove(request->id());
    response->set_id(request->id());
    return grpc::Status::OK;
  });
}

grpc::Status MpsService::ExportLevel(grpc::ServerContext* context,
                                     const v1::ExportLevelRequest* request,
                                     grpc::ServerWriter<v1::ExportLevelResponse>* writer) {
  return guarded([&] {
    const Snapshot snapshot = registry_.snapshot(request->id());
    const std::string ply = export_level(*snapshot.model, int(request->level()), request->ascii(),
                                         request->double_precision());
    const auto chunks = wire::split_chunks(ply, std::size_t(1) << 20);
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
