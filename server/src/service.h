#pragma once
// The gRPC face of the server: a thin synchronous service. Each handler first admits its caller
// (admit(): the bearer token and the role its RPC needs, see auth.h, and the owner of the
// hierarchy it names), converts its request in one place, calls the plain functions of logic.h
// with the caller's tenant, and maps errors with to_status().
//
// Why the synchronous API rather than callback reactors: every long RPC (Analyze, StreamLevels)
// is CPU-bound synthesis or analysis that needs a thread of its own anyway; in a sync handler it
// runs on gRPC's thread, blocking writes give natural back-pressure, and cancellation is a poll of
// ServerContext::IsCancelled() between levels (and inside analysis through the progress callback).

#include <chrono>
#include <condition_variable>
#include <functional>
#include <memory>
#include <string>
#include <utility>
#include <mutex>

#include "analysis_job.h"
#include "auth.h"
#include "logic.h"
#include "mps/v1/mps.grpc.pb.h"
#include "registry.h"
#include "upload_receiver.h"
#include "watchdog.h"

namespace mps::server {

class MpsService final : public v1::Mps::Service {
 public:
  /// Without an `access` of tokens, every caller is the default tenant's editor.
  explicit MpsService(Registry& registry, Access access = Access())
      : registry_(registry), access_(std::move(access)) {}
  /// Waits for the deferred syntheses of edits that answered (see EditRequest in mps.proto).
  ~MpsService() override;
  MpsService(const MpsService&) = delete;
  MpsService& operator=(const MpsService&) = delete;
  /// Waits (up to `deadline`) for analyses still computing after their calls returned (a
  /// cancelled analysis stops at its next progress report), and for the finer levels of edits
  /// that answered before them. False if some still run: the caller must then not destroy the
  /// registry (exit the process instead).
  bool wait_for_analyses(std::chrono::steady_clock::time_point deadline);

  /// Uploads of `tenant` in flight now (holding one of its Limits::max_tenant_uploads).
  int uploads_in_flight(const std::string& tenant) { return uploads_.in_flight(tenant); }

  grpc::Status Upload(grpc::ServerContext* context,
                      grpc::ServerReader<v1::UploadRequest>* reader,
                      v1::UploadResponse* response) override;
  grpc::Status Analyze(grpc::ServerContext* context, const v1::AnalyzeRequest* request,
                       grpc::ServerWriter<v1::AnalyzeResponse>* writer) override;
  grpc::Status StreamLevels(grpc::ServerContext* context,
                            const v1::StreamLevelsRequest* request,
                            grpc::ServerWriter<v1::StreamLevelsResponse>* writer) override;
  grpc::Status Edit(grpc::ServerContext* context, const v1::EditRequest* request,
                    v1::EditResponse* response) override;
  grpc::Status GetInfo(grpc::ServerContext* context, const v1::GetInfoRequest* request,
                       v1::HierarchyInfo* response) override;
  grpc::Status List(grpc::ServerContext* context, const v1::ListRequest* request,
                    v1::ListResponse* response) override;
  grpc::Status Delete(grpc::ServerContext* context, const v1::DeleteRequest* request,
                      v1::DeleteResponse* response) override;
  grpc::Status Revert(grpc::ServerContext* context, const v1::RevertRequest* request,
                      v1::RevertResponse* response) override;
  grpc::Status ExportLevel(grpc::ServerContext* context, const v1::ExportLevelRequest* request,
                           grpc::ServerWriter<v1::ExportLevelResponse>* writer) override;
  /// Issue 27 (points_change.h).
  grpc::Status AddPoints(grpc::ServerContext* context,
                         grpc::ServerReader<v1::UploadRequest>* reader,
                         v1::PointsChangeResponse* response) override;
  grpc::Status ErasePoints(grpc::ServerContext* context, const v1::ErasePointsRequest* request,
                           v1::PointsChangeResponse* response) override;

 private:
  /// The first step of every handler: the caller of this call of `method` (UNAUTHENTICATED,
  /// PERMISSION_DENIED, see Access::admit) and, with an `id`, the owner of that hierarchy
  /// (NOT_FOUND otherwise, as for an id never issued). A null `context` carries no metadata.
  Caller admit(const grpc::ServerContext* context, std::string_view method,
               const std::string* id = nullptr) const;

  /// Starts the analysis `request` asks for on a thread of its own, counted in
  /// analyses_running_ until it ends (see run_analysis_job): the job its call relays.
  std::shared_ptr<AnalysisJob> start_analysis(const v1::AnalyzeRequest& request);

  /// What an edit of this call may do: stop between levels once its caller has gone (cancelled,
  /// past its deadline) or the server shuts down; with a fault armed, report each level made.
  EditControl edit_control(const grpc::ServerContext* context) const;

  /// Makes the finer levels of a deferred edit's `model` on a thread of its own, holding `work`
  /// (its working memory) until they are made.
  void start_deferred(std::shared_ptr<const Model> model, MemoryBudget::Reservation work);

  Registry& registry_;
  Access access_;
  TenantUploads uploads_;
  CallWatchdog watchdog_;
  // Analyses run on threads of their own, so that their calls answer a cancellation or a
  // shutdown at once whatever the core is doing; counted here for wait_for_analyses.
  std::mutex analyses_mutex_;
  std::condition_variable analyses_done_;
  int analyses_running_ = 0;
  int deferred_running_ = 0;  ///< deferred edits' syntheses (start_deferred)
};

}  // namespace mps::server
