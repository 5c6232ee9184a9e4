#pragma once
// The status a call of the service's logic answers: what `f` throws mapped by to_status(), as a
// handler does (for tests that call logic.h's functions without a server).

#include <grpcpp/grpcpp.h>

#include <exception>
#include <functional>

#include "logic.h"

namespace mps::server {

inline grpc::Status status_of(const std::function<void()>& f) {
  try {
    f();
  } catch (...) {
    return to_status(std::current_exception());
  }
  return grpc::Status::OK;
}

}  // namespace mps::server
