#pragma once
// The errors the service answers with: a ServiceError carries its gRPC status code and the
// ErrorInfo a client reads, and the helpers below build the ErrorInfo of the usual reasons.

#include <grpcpp/support/status.h>

#include <cstdint>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>

#include "mps/v1/mps.pb.h"

namespace mps::server {

/// An error that carries its gRPC status code (not-found, limits, version conflicts) and the
/// ErrorInfo a client reads from the status details (a REASON_UNSPECIFIED one gets the code's
/// usual reason in to_status).
class ServiceError : public std::runtime_error {
 public:
  ServiceError(grpc::StatusCode code, const std::string& message, v1::ErrorInfo info = {})
      : std::runtime_error(message), code_(code), info_(std::move(info)) {}
  grpc::StatusCode code() const { return code_; }
  const v1::ErrorInfo& info() const { return info_; }

 private:
  grpc::StatusCode code_;
  v1::ErrorInfo info_;
};

/// A caller's input as an error message or ErrorInfo echoes it: at most its first `keep` bytes
/// (cut at a UTF-8 character boundary), then "..." and its length. A 3 MiB id echoed whole into
/// the message and the ErrorInfo made 6 MiB of trailers, which the client refused as
/// RESOURCE_EXHAUSTED instead of reading NOT_FOUND.
inline std::string echoed(std::string_view input, std::size_t keep = 64) {
  if (input.size() <= keep) return std::string(input);
  std::size_t cut = keep;
  while (cut > 0 && (static_cast<unsigned char>(input[cut]) & 0xC0) == 0x80) --cut;
  return std::string(input.substr(0, cut)) + "... (" + std::to_string(input.size()) + " bytes)";
}

/// ErrorInfo of a reason, with the hierarchy and its current version when they matter.
inline v1::ErrorInfo error_info(v1::ErrorInfo::Reason reason, const std::string& id = {},
                                std::uint64_t current_version = 0) {
  v1::ErrorInfo info;
  info.set_reason(reason);
  info.set_id(echoed(id));
  info.set_current_version(current_version);
  return info;
}

/// ErrorInfo of an exceeded limit: its mps-server option and value.
inline v1::ErrorInfo limit_info(const std::string& option, std::uint64_t value) {
  v1::ErrorInfo info;
  info.set_reason(v1::ErrorInfo::LIMIT_EXCEEDED);
  info.set_limit(option);
  info.set_limit_value(value);
  return info;
}

/// ErrorInfo of a name over --max-name-bytes (INVALID_ARGUMENT: the request is wrong, not the
/// server full), naming the limit all the same.
inline v1::ErrorInfo name_limit_info(std::size_t max_name_bytes) {
  v1::ErrorInfo info = limit_info("max-name-bytes", max_name_bytes);
  info.set_reason(v1::ErrorInfo::INVALID_REQUEST);
  return info;
}

}  // namespace mps::server
