#include "service.h"

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <utility>

#include "fault_points.h"
#include "logic.h"
#include "mps/wire/codec.h"
#include "mps/error.h"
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

namespace {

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

// An upload's payload as it arrives: one buffer grown with realloc, which moves a block of glibc's
// mmap'd sizes (kRemappedBytes and up, its largest threshold) by remapping its pages rather than
// copying them, so a large payload is never held twice.
constexpr std::size_t kRemappedBytes = std::size_t(32) << 20;

class UploadBuffer {
 public:
  UploadBuffer() = default;
  UploadBuffer(UploadBuffer&& o) noexcept
      : data_(std::exchange(o.data_, nullptr)),
        size_(std::exchange(o.size_, 0)),
        capacity_(std::exchange(o.capacity_, 0)) {}
  UploadBuffer& operator=(UploadBuffer&& o) noexcept {
    std::swap(data_, o.data_);
    std::swap(size_, o.size_);
    std::swap(capacity_, o.capacity_);
    return *this;
  }
  ~UploadBuffer() { std::free(data_); }

  std::size_t size() const { return size_; }
  std::size_t capacity() const { return capacity_; }
  std::string_view view() const { return {data_, size_}; }
  /// To at least `capacity` bytes (std::bad_alloc if it cannot).
  void grow(std::size_t capacity) {
    if (capacity <= capacity_) return;
    void* grown = std::realloc(data_, capacity);
    if (grown == nullptr) throw std::bad_alloc();
    data_ = static_cast<char*>(grown);
    capacity_ = capacity;
  }
  /// Within the capacity.
  void append(std::string_view bytes) {
    if (bytes.empty()) return;  // data_ may still be null
    std::memcpy(data_ + size_, bytes.data(), bytes.size());
    size_ += bytes.size();
  }

 private:
  char* data_ = nullptr;
  std::size_t size_ = 0;
  std::size_t capacity_ = 0;
};

// What writing an upload's input to a store holds beside the PointSet, at its peak: the lossless
// encoding's Draco point cloud, its buffer (grown by doubling) and the string copied from it, then
// the sealed record made from that string: four times the points' bytes, measured (with the SQLite
// store, 1M points with normals peaked at 222 MB over the server's footprint, 2M without at
// 218 MB: 4.6 and 4.5 times the points' 48 MB).
std::size_t store_write_bytes(const PointSet& points) {
  return 4 * (points.positions.size() + points.normals.size()) * sizeof(Vec3) + (1 << 20);
}

}  // namespace

MpsService::UploadSlot::~UploadSlot() {
  if (service_ == nullptr) return;
  std::lock_guard lock(service_->uploads_mutex_);
  const auto it = service_->uploads_.find(tenant_);
  if (it != service_->uploads_.end() && --it->second == 0) service_->uploads_.erase(it);
}

MpsService::UploadSlot MpsService::acquire_upload(const std::string& tenant) {
  const int most = registry_.limits().max_tenant_uploads;
  std::lock_guard lock(uploads_mutex_);
  int& running = uploads_[tenant];
  if (running >= most) {
    if (running == 0) uploads_.erase(tenant);
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "tenant '" + tenant + "' has " + std::to_string(most) +
                           " uploads in flight already, the server's limit; try again when one "
                           "has finished",
                       limit_info("max-tenant-uploads", std::uint64_t(most)));
  }
  ++running;
  return UploadSlot(this, tenant);
}

grpc::Status MpsService::Upload(grpc::ServerContext* context,
                                grpc::ServerReader<v1::UploadRequest>* reader,
                                v1::UploadResponse* response) {
  return guarded([&] {
    const Caller caller = admit(context, "Upload");
    const Limits& limits = registry_.limits();
    // Each upload holds a thread while it arrives: a tenant may run only a few at once.
    const UploadSlot slot = acquire_upload(caller.tenant);
    // The timeouts hold while the payload arrives, the client's to keep (see UploadRequest in
    // mps.proto): a client that sends too slowly holds this thread, the watchdog cancels it.
    auto watch = watchdog_.watch(context, limits.upload_idle_timeout, limits.upload_timeout,
                                 limits.upload_min_rate);
    const auto timed_out = [&] {
      // The client sees CANCELLED ("Cancelled on the server side"): the watchdog's TryCancel is
      // the only way to end a blocked Read, and a cancelled call's status never reaches it.
      std::cerr << "mps-server: an upload of tenant '" << caller.tenant
                << "' was cancelled: " << watch->expired_reason() << "\n";
      return error_status(
          grpc::StatusCode::DEADLINE_EXCEEDED,
          std::string("the upload was cancelled: ") + watch->expired_reason() +
              " (the server's upload limits, while the payload arrives: " +
              std::to_string(limits.upload_idle_timeout.count() / 1000.0) + " s idle, " +
              std::to_string(limits.upload_min_rate >> 10) + " KiB/s at least, " +
              std::to_string(limits.upload_timeout.count() / 1000.0) + " s in all)",
          limit_info("upload-timeout", std::uint64_t(limits.upload_timeout.count() / 1000)));
    };
    v1::UploadRequest message;
    if (!reader->Read(&message) || !message.has_header()) {
      if (*watch->expired_reason() != '\0') return timed_out();
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                          "an upload must start with its header");
    }
    watch->touch(message.ByteSizeLong());
    const v1::UploadHeader header = message.header();
    if (header.name().size() > limits.max_name_bytes) {
      return error_status(grpc::StatusCode::INVALID_ARGUMENT,
                          "the name has " + std::to_string(header.name().size()) +
                              " bytes; the server's limit is " +
                              std::to_string(limits.max_name_bytes),
                          name_limit_info(limits.max_name_bytes));
    }
    if (header.total_bytes() > limits.max_upload_bytes) {
      return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                          "the upload has " + std::to_string(header.total_bytes()) +
                              " bytes; the server's limit is " +
                              std::to_string(limits.max_upload_bytes),
                          limit_info("max-upload-mb", limits.max_upload_bytes >> 20));
    }
    // The payload is held against the memory budget as it arrives, for what it really holds (the
    // buffer's capacity): a client that announces 512 MiB and then drips holds only what it sent.
    // total_bytes is a capacity hint the buffer grows to at once only when half of it is in.
    const std::string what = "an upload of " + std::to_string(header.total_bytes()) + " bytes";
    MemoryBudget::Reservation held = registry_.budget().reserve(0, what);
    UploadBuffer payload;
    while (reader->Read(&message)) {
      watch->touch(message.ByteSizeLong());
      if (!message.has_chunk()) {
        return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "a second upload header");
      }
      const std::size_t size = payload.size() + message.chunk().size();
      if (size > limits.max_upload_bytes) {
        return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                            "the upload exceeds the server's limit of " +
                                std::to_string(limits.max_upload_bytes) + " bytes",
                            limit_info("max-upload-mb", limits.max_upload_bytes >> 20));
      }
      if (size > payload.capacity()) {
        std::size_t capacity = std::max(size, 2 * payload.capacity());
        if (header.total_bytes() >= size && 2 * size >= header.total_bytes()) {
          capacity = std::max<std::size_t>(size, header.total_bytes());
        }
        capacity = std::min(capacity, limits.max_upload_bytes);
        // A small buffer is copied into the larger one (both held for a moment); a large one is
        // remapped in place (glibc's realloc of an mmap'd block).
        const std::size_t moving = payload.capacity() < kRemappedBytes ? payload.capacity() : 0;
        held.grow(moving + capacity - held.bytes(), what);
        payload.grow(capacity);
        held.resize(capacity);
      }
      payload.append(message.chunk());
    }
    if (*watch->expired_reason() != '\0') return timed_out();
    // The last chunk is in: from here on the work is the server's, and no upload timeout applies
    // (the client's deadline does; a call cancelled before its reply leaves nothing behind).
    watch.reset();
    if (context->IsCancelled()) {
      return grpc::Status(grpc::StatusCode::CANCELLED, "the upload was cancelled");
    }
    held.grow(decode_bytes(payload.size(), limits), what + " being decoded");
    PointSet points = decode_upload(payload.view(), header.format(), limits);
    response->set_points(points.size());
    response->set_has_normals(points.has_normals());
    response->set_bytes_received(payload.size());
    payload = UploadBuffer();
    // The payload is gone: what is held now is the points (their reservation becomes the
    // input's hold in add) and, with a store, what writing them takes.
    const std::size_t input = (points.positions.size() + points.normals.size()) * sizeof(Vec3);
    const std::size_t writing = registry_.has_store() ? store_write_bytes(points) : 0;
    if (input + writing > held.bytes()) {
      held.grow(input + writing - held.bytes(), what + " being stored");
    } else {
      held.resize(input + writing);
    }
    held.resize(writing);
    MemoryBudget::Reservation points_held = registry_.budget().adopt(input);
    const std::string id =
        registry_.add(header.name(), std::move(points), caller.tenant, std::move(points_held));
    held.release();
    if (upload_stored_hook_) upload_stored_hook_(context);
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

namespace {

// What an analysis's thread and its call share. The thread computes and installs; the call
// relays progress and may give up (cancellation, shutdown) without waiting for it.
struct AnalysisJob {
  std::mutex mutex;
  std::condition_variable changed;
  bool done = false;
  bool abandoned = false;          ///< the call returned: do not install
  std::atomic<bool> stop{false};   ///< the progress callback answers false from now on
  std::optional<Progress> progress;
  bool fresh = false;              ///< progress not relayed yet
  std::exception_ptr error;
  AnalysisStats stats;
  std::uint64_t version = 0;
};

// How an analysis that threw ended, for the store's record of its claim.
std::string analysis_outcome(std::exception_ptr error) {
  try {
    std::rethrow_exception(std::move(error));
  } catch (const Cancelled&) {
    return "cancelled";
  } catch (const std::exception& e) {
    return std::string("failed: ") + e.what();
  } catch (...) {
    return "failed";
  }
}

}  // namespace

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

grpc::Status MpsService::Analyze(grpc::ServerContext* context, const v1::AnalyzeRequest* request,
                                 grpc::ServerWriter<v1::AnalyzeResponse>* writer) {
  return guarded([&] {
    admit(context, "Analyze", &request->id());
    const auto job = std::make_shared<AnalysisJob>();
    {
      std::lock_guard lock(analyses_mutex_);
      ++analyses_running_;
    }
    // The thread holds the writer lock of the hierarchy (taken and released on that thread) and
    // the memory it reserved until it ends, whether or not the call still waits for it.
    struct Uncount {  // undoes the count if the thread cannot start
      MpsService* service;
      bool armed = true;
      ~Uncount() {
        if (!armed) return;
        std::lock_guard lock(service->analyses_mutex_);
        --service->analyses_running_;
      }
    } uncount{this};
    std::thread([this, job, id = request->id(), options = request->options()] {
      std::unique_ptr<AnalysisClaim> claim;
      try {
        auto writer_lock = registry_.lock_writer(id);
        const auto give_up = [&] { return job->stop.load() || registry_.shutting_down(); };
        if (give_up()) throw Cancelled();
        // With a shared store, one replica at a time analyses a hierarchy: wait for the claim
        // (held by a live replica's connection only), then read the version to analyse.
        claim = registry_.claim_analysis(id, give_up);
        if (!claim) throw Cancelled();
        const EntryView view = registry_.view(id);
        const std::size_t points = view.input->size();
        MemoryBudget::Reservation work = registry_.budget().reserve(
            estimated_analysis_bytes(*view.input),
            "an analysis of " + std::to_string(points) + " points");
        MemoryBudget::Reservation model = registry_.budget().reserve(
            estimated_model_bytes(*view.input),
            "the hierarchy of " + std::to_string(points) + " points");
        fault::hit("analysis.reserved", give_up);
        const ProgressCallback progress = [&](const Progress& p) {
          if (give_up()) return false;
          {
            std::lock_guard lock(job->mutex);
            job->progress = p;
            job->fresh = true;
            job->changed.notify_all();
          }
          fault::hit("analysis.progress", give_up);
          return !give_up();
        };
        AnalysisOutcome outcome = run_analysis(*view.input, options, progress);
        work.release();
        std::lock_guard lock(job->mutex);
        if (job->abandoned) throw Cancelled();
        job->version = registry_.install(id, view.snapshot.version, outcome.model, outcome.stats,
                                         std::move(model));
        job->stats = std::move(outcome.stats);
        claim->finish("done");
      } catch (...) {
        if (claim) claim->finish(analysis_outcome(std::current_exception()));
        std::lock_guard lock(job->mutex);
        job->error = std::current_exception();
      }
      {
        std::lock_guard lock(job->mutex);
        job->done = true;
      }
      job->changed.notify_all();
      {
        std::lock_guard lock(analyses_mutex_);
        --analyses_running_;
      }
      analyses_done_.notify_all();
    }).detach();
    uncount.armed = false;

    // Relays progress (throttled to one message per stage or per 50 ms) until the thread is done,
    // and answers a cancellation or a shutdown within a poll of 20 ms.
    auto last_write = Clock::now() - std::chrono::seconds(1);
    std::string last_stage;
    std::unique_lock lock(job->mutex);
    for (;;) {
      job->changed.wait_for(lock, std::chrono::milliseconds(20));
      if (job->done) break;
      const bool shutting_down = registry_.shutting_down();
      if (context->IsCancelled() || shutting_down) {
        job->abandoned = true;
        job->stop.store(true);
        return grpc::Status(grpc::StatusCode::CANCELLED,
                            shutting_down ? "the server is shutting down"
                                          : "the analysis was cancelled by the client");
      }
      if (!job->fresh) continue;
      job->fresh = false;
      const Progress p = *job->progress;
      const auto now = Clock::now();
      if (p.stage == last_stage && now - last_write < std::chrono::milliseconds(50)) continue;
      last_stage = p.stage;
      last_write = now;
      v1::AnalyzeResponse message;
      v1::AnalyzeProgress* out = message.mutable_progress();
      out->set_stage(p.stage);
      out->set_level(p.level);
      out->set_fraction(p.fraction);
      lock.unlock();
      writer->Write(message);
      lock.lock();
    }
    if (job->error) std::rethrow_exception(job->error);
    v1::AnalyzeResponse message;
    v1::AnalysisSummary* summary = message.mutable_summary();
    wire::to_proto(job->stats, summary);
    summary->set_id(request->id());
    summary->set_version(job->version);
    lock.unlock();
    writer->Write(message);
    return grpc::Status::OK;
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
      }
      snapshot = *next;
    }
  });
}

grpc::Status MpsService::Edit(grpc::ServerContext* context, const v1::EditRequest* request,
                              v1::EditResponse* response) {
  return guarded([&] {
    admit(context, "Edit", &request->id());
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
    EditControl control;
    control.cancelled = [&] {
      return (context != nullptr && context->IsCancelled()) || registry_.shutting_down();
    };
    if (fault::any_armed()) {
      control.level_made = [&](int level) {
        fault::hit("edit.scaled-level-" + std::to_string(level), control.cancelled);
      };
    }
    EditOutcome outcome = apply_edit(*snapshot.model, *request, control);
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
    if (request->expected_version() != 0 && request->expected_version() != current.version) {
      return error_status(grpc::StatusCode::ABORTED,
                          "expected version " + std::to_string(request->expected_version()) +
                              " of '" + request->id() + "', but the current version is " +
                              std::to_string(current.version),
                          error_info(v1::ErrorInfo::VERSION_MISMATCH, request->id(),
                                     current.version));
    }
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
