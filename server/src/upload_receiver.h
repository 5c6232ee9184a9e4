#pragma once
// An upload's arrival, apart from what the server then does with it (service.cpp decodes and
// adds it): the header's checks, the payload read into one growing buffer held against the memory
// budget for what it really holds, the watchdog's timeouts and minimum rate while it arrives, and
// the count of each tenant's uploads in flight (each holds a thread while it arrives).

#include <grpcpp/grpcpp.h>

#include <cstddef>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <utility>

#include "mps/v1/mps.grpc.pb.h"
#include "registry.h"
#include "upload_stream.h"
#include "watchdog.h"

namespace mps::server {

/// An upload's payload as it arrives: one buffer grown with realloc, which moves a block of glibc's
/// mmap'd sizes (kRemappedBytes and up, its largest threshold) by remapping its pages rather than
/// copying them, so a large payload is never held twice.
class UploadBuffer {
 public:
  static constexpr std::size_t kRemappedBytes = std::size_t(32) << 20;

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
  UploadBuffer(const UploadBuffer&) = delete;
  UploadBuffer& operator=(const UploadBuffer&) = delete;
  ~UploadBuffer();

  std::size_t size() const { return size_; }
  std::size_t capacity() const { return capacity_; }
  std::string_view view() const { return {data_, size_}; }
  /// To at least `capacity` bytes (std::bad_alloc if it cannot).
  void grow(std::size_t capacity);
  /// Within the capacity.
  void append(std::string_view bytes);

 private:
  char* data_ = nullptr;
  std::size_t size_ = 0;
  std::size_t capacity_ = 0;
};

/// Each tenant's uploads in flight, bounded by Limits::max_tenant_uploads.
class TenantUploads {
 public:
  /// One upload in flight, released on destruction.
  class Slot {
   public:
    Slot(TenantUploads* owner, std::string tenant) : owner_(owner), tenant_(std::move(tenant)) {}
    Slot(Slot&& o) noexcept : owner_(std::exchange(o.owner_, nullptr)), tenant_(std::move(o.tenant_)) {}
    Slot(const Slot&) = delete;
    Slot& operator=(const Slot&) = delete;
    Slot& operator=(Slot&&) = delete;
    ~Slot();

   private:
    TenantUploads* owner_;
    std::string tenant_;
  };

  /// RESOURCE_EXHAUSTED (ErrorInfo max-tenant-uploads) when `tenant` has `most` uploads in
  /// flight already.
  Slot acquire(const std::string& tenant, int most);
  /// Uploads of `tenant` in flight now.
  int in_flight(const std::string& tenant);

 private:
  std::mutex mutex_;
  std::map<std::string, int, std::less<>> running_;
};

/// What an upload's stream delivered: its header, and either its whole payload or, for a PLY
/// payload the stream reads (binary or ascii) with a store, the upload stored as it arrived
/// (`stored`, the payload then empty); the reservation that holds the buffers (named `what` in
/// the budget's refusals).
struct ReceivedUpload {
  v1::UploadHeader header;
  UploadBuffer payload;
  std::unique_ptr<StoredUpload> stored;
  std::size_t received = 0;  ///< payload bytes received
  std::size_t streaming = 0;  ///< what `stored` holds at most beside a carried value
  MemoryBudget::Reservation held;
  std::string what;
};

/// Reads the header and then every chunk of an upload of `tenant` from `reader` into `out` (a
/// PLY payload with a store: into the store, as it arrives, once its header is in),
/// under the registry's limits, while `watchdog` times the arrival (upload_idle_timeout,
/// upload_min_rate, upload_timeout). OK once the last chunk is in, and the watch has ended (the
/// server's work after that is not the client's to be timed); otherwise the status to answer:
/// INVALID_ARGUMENT (no header first, a second header, a name too long or with a control
/// character), RESOURCE_EXHAUSTED (over max_upload_bytes or the budget), DEADLINE_EXCEEDED for
/// the log when the watchdog cancelled the call.
/// Bytes decoding a received payload of `payload` bytes may hold beside it, at its peak
/// (service.cpp says how it was measured).
std::size_t decode_bytes(std::size_t payload, const Limits& limits);

/// `adding` (AddPoints, issue 27): the header must name the hierarchy (UploadHeader.add_to), and
/// the payload is held whole, never stored as it arrives (it joins a level in memory); otherwise
/// (Upload) a header with add_to is INVALID_ARGUMENT.
grpc::Status receive_upload(grpc::ServerContext* context,
                            grpc::ServerReader<v1::UploadRequest>* reader, Registry& registry,
                            CallWatchdog& watchdog, const std::string& tenant,
                            ReceivedUpload* out, bool adding = false);

}  // namespace mps::server
