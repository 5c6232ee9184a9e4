#include "upload_receiver.h"

#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <iostream>
#include <memory>
#include <new>
#include <optional>

#include "fault_points.h"
#include "logic.h"

namespace mps::server {

UploadBuffer::~UploadBuffer() { std::free(data_); }

void UploadBuffer::grow(std::size_t capacity) {
  if (capacity <= capacity_) return;
  void* grown = std::realloc(data_, capacity);
  if (grown == nullptr) throw std::bad_alloc();
  data_ = static_cast<char*>(grown);
  capacity_ = capacity;
}

void UploadBuffer::append(std::string_view bytes) {
  if (bytes.empty()) return;  // data_ may still be null
  std::memcpy(data_ + size_, bytes.data(), bytes.size());
  size_ += bytes.size();
}

TenantUploads::Slot::~Slot() {
  if (owner_ == nullptr) return;
  std::lock_guard lock(owner_->mutex_);
  const auto it = owner_->running_.find(tenant_);
  if (it != owner_->running_.end() && --it->second == 0) owner_->running_.erase(it);
}

TenantUploads::Slot TenantUploads::acquire(const std::string& tenant, int most) {
  std::lock_guard lock(mutex_);
  int& running = running_[tenant];
  if (running >= most) {
    if (running == 0) running_.erase(tenant);
    throw ServiceError(grpc::StatusCode::RESOURCE_EXHAUSTED,
                       "tenant '" + tenant + "' has " + std::to_string(most) +
                           " uploads in flight already, the server's limit; try again when one "
                           "has finished",
                       limit_info("max-tenant-uploads", std::uint64_t(most)));
  }
  ++running;
  return Slot(this, tenant);
}

int TenantUploads::in_flight(const std::string& tenant) {
  std::lock_guard lock(mutex_);
  const auto it = running_.find(tenant);
  return it == running_.end() ? 0 : it->second;
}

namespace {

// The answer to an upload the watchdog cancelled. The client sees CANCELLED ("Cancelled on the
// server side"): the watchdog's TryCancel is the only way to end a blocked Read, and a cancelled
// call's status never reaches it; the log says why.
grpc::Status timed_out(const CallWatchdog::Watch& watch, const Limits& limits,
                       const std::string& tenant) {
  std::cerr << "mps-server: an upload of tenant '" << tenant
            << "' was cancelled: " << watch.expired_reason() << "\n";
  return error_status(
      grpc::StatusCode::DEADLINE_EXCEEDED,
      std::string("the upload was cancelled: ") + watch.expired_reason() +
          " (the server's upload limits, while the payload arrives: " +
          std::to_string(limits.upload_idle_timeout.count() / 1000.0) + " s idle, " +
          std::to_string(limits.upload_min_rate >> 10) + " KiB/s at least, " +
          std::to_string(limits.upload_timeout.count() / 1000.0) + " s in all)",
      limit_info("upload-timeout", std::uint64_t(limits.upload_timeout.count() / 1000)));
}

// The refusals a header earns before any of its payload is read.
grpc::Status check_header(const v1::UploadHeader& header, const Limits& limits) {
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
  // The refusal Registry::add would give, before the client sends its payload for nothing.
  check_name_characters(header.name());
  return grpc::Status::OK;
}

// Appends one chunk to `out`'s payload, growing its buffer and reservation first when it is full.
// The payload is held against the memory budget for what it really holds (the buffer's capacity):
// a client that announces 512 MiB and then drips holds only what it sent. total_bytes is a
// capacity hint the buffer grows to at once only when half of it is in.
grpc::Status append_chunk(std::string_view chunk, const Limits& limits, ReceivedUpload* out) {
  UploadBuffer& payload = out->payload;
  const std::size_t size = payload.size() + chunk.size();
  if (size > limits.max_upload_bytes) {
    return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                        "the upload exceeds the server's limit of " +
                            std::to_string(limits.max_upload_bytes) + " bytes",
                        limit_info("max-upload-mb", limits.max_upload_bytes >> 20));
  }
  if (size > payload.capacity()) {
    const std::size_t total = out->header.total_bytes();
    std::size_t capacity = std::max(size, 2 * payload.capacity());
    if (total >= size && 2 * size >= total) capacity = std::max<std::size_t>(size, total);
    capacity = std::min(capacity, limits.max_upload_bytes);
    // A small buffer is copied into the larger one (both held for a moment); a large one is
    // remapped in place (glibc's realloc of an mmap'd block).
    const std::size_t moving =
        payload.capacity() < UploadBuffer::kRemappedBytes ? payload.capacity() : 0;
    out->held.grow(moving + capacity - out->held.bytes(), out->what);
    payload.grow(capacity);
    out->held.resize(capacity);
  }
  payload.append(chunk);
  return grpc::Status::OK;
}

// The most bytes of a PLY payload's start read for its header before it is left to core's
// reader whole (a header of comments that long is odd, not wrong).
constexpr std::size_t kMostHeaderBytes = std::size_t(64) << 10;

// Once a PLY payload's header is in, with a store: whether the rest is stored as it arrives
// (a header the stream takes: binary or ascii, attributes or not), and if so starts it with the
// body bytes already here.
// `decided` once that is known either way.
void maybe_stream(grpc::ServerContext* context, Registry& registry, const std::string& tenant,
                  ReceivedUpload* out, bool* decided) {
  bool complete = false;
  std::optional<PlyLayout> layout = read_ply_layout(out->payload.view(), &complete);
  if (!complete) {
    *decided = out->payload.size() > kMostHeaderBytes;
    return;
  }
  *decided = true;
  if (!layout) return;
  const Limits& limits = registry.limits();
  const std::size_t streaming = StoredUpload::held_bytes(*layout, limits);
  if (streaming > out->held.bytes()) out->held.grow(streaming - out->held.bytes(), out->what);
  const std::size_t body = layout->body_offset;
  out->stored = std::make_unique<StoredUpload>(
      registry.begin_upload(out->header.name(), tenant), std::move(*layout), limits,
      [context] { return context->IsCancelled(); });
  fault::hit("upload.streamed");  // a test counts the uploads read this way
  out->stored->feed(out->payload.view().substr(body));
  out->payload = UploadBuffer();
  out->held.resize(streaming);
  out->streaming = streaming;
}

// An upload stored as it arrives holds a value cut between messages beside its chunk: a few
// bytes, but an ascii number has no length limit, and a client could send one as long as the
// upload. Held against the budget for what it holds (RESOURCE_EXHAUSTED past it), as the whole
// payload would be.
void hold_carried(const Limits& limits, ReceivedUpload* out) {
  const std::size_t carried = out->stored->carried_bytes();
  if (carried <= limits.max_message_bytes) return;  // within what held_bytes counts
  const std::size_t needed = out->streaming + carried;
  if (needed > out->held.bytes()) out->held.grow(needed - out->held.bytes(), out->what);
}

}  // namespace

grpc::Status receive_upload(grpc::ServerContext* context,
                            grpc::ServerReader<v1::UploadRequest>* reader, Registry& registry,
                            CallWatchdog& watchdog, const std::string& tenant,
                            ReceivedUpload* out, bool adding) {
  const Limits& limits = registry.limits();
  // The timeouts hold while the payload arrives, the client's to keep (see UploadRequest in
  // mps.proto): a client that sends too slowly holds this thread, the watchdog cancels it.
  auto watch = watchdog.watch(context, limits.upload_idle_timeout, limits.upload_timeout,
                              limits.upload_min_rate);
  v1::UploadRequest message;
  if (!reader->Read(&message) || !message.has_header()) {
    if (*watch->expired_reason() != '\0') return timed_out(*watch, limits, tenant);
    return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT,
                        "an upload must start with its header");
  }
  watch->touch(message.ByteSizeLong());
  out->header = message.header();
  if (grpc::Status refused = check_header(out->header, limits); !refused.ok()) return refused;
  if (adding != !out->header.add_to().empty()) {
    return error_status(grpc::StatusCode::INVALID_ARGUMENT,
                        adding ? "AddPoints needs the hierarchy to add to (UploadHeader.add_to)"
                               : "an Upload makes a new hierarchy: add_to is for AddPoints");
  }
  out->what = "an upload of " + std::to_string(out->header.total_bytes()) + " bytes";
  out->held = registry.budget().reserve(0, out->what);
  // Stored as it arrives: a PLY payload, with a store to write it to (ply_stream.h: which).
  bool decided =
      adding || !registry.has_store() || out->header.format() != v1::PAYLOAD_FORMAT_PLY;
  while (reader->Read(&message)) {
    watch->touch(message.ByteSizeLong());
    if (!message.has_chunk()) {
      return grpc::Status(grpc::StatusCode::INVALID_ARGUMENT, "a second upload header");
    }
    out->received += message.chunk().size();
    if (out->received > limits.max_upload_bytes) {
      return error_status(grpc::StatusCode::RESOURCE_EXHAUSTED,
                          "the upload exceeds the server's limit of " +
                              std::to_string(limits.max_upload_bytes) + " bytes",
                          limit_info("max-upload-mb", limits.max_upload_bytes >> 20));
    }
    if (out->stored) {
      out->stored->feed(message.chunk());
      hold_carried(registry.limits(), out);
      watch->touch(0);  // the store's time is not the client's
      continue;
    }
    if (grpc::Status refused = append_chunk(message.chunk(), limits, out); !refused.ok()) {
      return refused;
    }
    if (!decided) maybe_stream(context, registry, tenant, out, &decided);
  }
  if (*watch->expired_reason() != '\0') return timed_out(*watch, limits, tenant);
  // The last chunk is in: from here on the work is the server's, and no upload timeout applies
  // (the client's deadline does; a call cancelled before its reply leaves nothing behind).
  watch.reset();
  return grpc::Status::OK;
}

}  // namespace mps::server
