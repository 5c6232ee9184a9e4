#include "server_options.h"

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <stdexcept>

#include "auth.h"

namespace mps::server {
namespace {

// The flags given in other units than Limits keeps (MiB, KiB, seconds), converted after parsing.
struct Units {
  explicit Units(const Limits& limits)
      : max_upload_mb(limits.max_upload_bytes >> 20),
        budget_mb(limits.memory_budget_bytes >> 20),
        tenant_mb(limits.max_tenant_bytes >> 20),
        max_message_mb(limits.max_message_bytes >> 20),
        upload_idle_s(double(limits.upload_idle_timeout.count()) / 1000),
        upload_timeout_s(double(limits.upload_timeout.count()) / 1000),
        upload_min_rate_kb(limits.upload_min_rate >> 10),
        tile_cache_mb(limits.tile_cache_bytes == kTileCacheDefault ? -1
                                                                   : std::int64_t(limits.tile_cache_bytes >> 20)) {}

  void apply(Limits& limits) const {
    limits.max_upload_bytes = max_upload_mb << 20;
    limits.memory_budget_bytes = budget_mb << 20;
    limits.max_tenant_bytes = tenant_mb << 20;
    limits.max_message_bytes = max_message_mb << 20;
    limits.upload_idle_timeout = std::chrono::milliseconds(std::llround(upload_idle_s * 1000));
    limits.upload_timeout = std::chrono::milliseconds(std::llround(upload_timeout_s * 1000));
    limits.upload_min_rate = upload_min_rate_kb << 10;
    limits.tile_cache_bytes = tile_cache_mb < 0 ? limits.memory_budget_bytes / 8
                                                : std::size_t(tile_cache_mb) << 20;
  }

  std::size_t max_upload_mb;
  std::size_t budget_mb;
  std::size_t tenant_mb;
  std::size_t max_message_mb;
  double upload_idle_s;
  double upload_timeout_s;
  std::size_t upload_min_rate_kb;
  std::int64_t tile_cache_mb;  ///< -1: an eighth of the memory budget
};

// Where the server listens and who may call it.
void add_access_options(CLI::App& app, ServerOptions& o) {
  app.add_option("--listen", o.listen,
                 "HOST:PORT to listen on (port 0..65535; 0 picks a free port). Without --tokens "
                 "only a loopback address (127.0.0.0/8, ::1, localhost) unless --insecure-no-auth")
      ->capture_default_str();
  app.add_option("--name", o.name,
                 "this server's name among replicas, shown as the analysed_by of the tiles it "
                 "analyses (default: HOST:PORT it listens on)");
  CLI::Option* cert_option =
      app.add_option("--tls-cert", o.tls.cert,
                     "serve TLS with this PEM certificate chain (the server's first); needs "
                     "--tls-key")
          ->type_name("FILE");
  CLI::Option* key_option =
      app.add_option("--tls-key", o.tls.key, "PEM private key of --tls-cert (unencrypted)")
          ->type_name("FILE");
  cert_option->needs(key_option);
  key_option->needs(cert_option);
  app.add_option("--tls-client-ca", o.tls.client_ca,
                 "mutual TLS: require a client certificate signed by these PEM roots (needs "
                 "--tls-cert)")
      ->type_name("FILE")
      ->needs(cert_option);
  CLI::Option* tokens_option = app.add_option(
      "--tokens", o.tokens_path,
      "turn on authentication: FILE has one 'TOKEN TENANT ROLE' a line (ROLE reader or editor; "
      "blank lines and # comments skipped). Every call of mps.v1.Mps then needs "
      "'authorization: Bearer TOKEN' (UNAUTHENTICATED otherwise); readers may not upload, "
      "analyse, edit or delete (PERMISSION_DENIED); a tenant sees only its own hierarchies, and "
      "--max-hierarchies, --max-tenant-mb, --max-streams, --max-follow-streams and "
      "--max-tenant-uploads hold per tenant. Health and reflection stay open")->type_name("FILE");
  app.add_flag("--insecure-no-auth", o.insecure_no_auth,
               "without --tokens, listen on a non-loopback address all the same: anyone who "
               "reaches it may read, change and delete every hierarchy")
      ->excludes(tokens_option);
}

// Where hierarchies are kept.
void add_store_options(CLI::App& app, ServerOptions& o) {
  CLI::Option* store_option = app.add_option(
      "--store", o.store_url,
      "where hierarchies are kept (input, analysis, each edit's version), written before each "
      "change is acknowledged and read back after a restart: sqlite:PATH an SQLite database; "
      "postgresql://USER@HOST:PORT/DB PostgreSQL, shared by every replica given the same URL "
      "(any replica serves any hierarchy); memory nowhere (nothing survives a restart, nothing "
      "is written). Default: SQLite in --data-dir");
  app.add_option("--data-dir", o.data_dir,
                 "the folder of the default store (DIR/mps.db, created with mode 0700; one "
                 "server at a time, guarded by DIR/mps.lock). Default: $MPS_SERVER_DATA_DIR, else "
                 "${XDG_DATA_HOME:-$HOME/.local/share}/mps")
      ->type_name("DIR")
      ->excludes(store_option);
}

// How much the server holds and serves at once. Returns --max-follow-streams, whose default
// follows --max-streams when it is not given.
CLI::Option* add_size_options(CLI::App& app, Limits& limits, Units& units) {
  app.add_option("--max-upload-points", limits.max_upload_points, "most points per upload")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(16), std::size_t(1) << 32));
  app.add_option("--max-upload-mb", units.max_upload_mb, "largest upload payload, MiB")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 20));
  app.add_option("--max-hierarchies", limits.max_hierarchies,
                 "most hierarchies held at once, per tenant with --tokens")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 20));
  app.add_option("--max-tenant-mb", units.tenant_mb,
                 "most bytes one tenant's hierarchies may keep, MiB (per tenant with --tokens): "
                 "with a store what their records take there (input, every version kept), with "
                 "--store memory what they hold in memory; Info shows each one's as stored_bytes. "
                 "An upload, analysis, edit or revert that would go over answers "
                 "RESOURCE_EXHAUSTED and changes nothing")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 30));
  app.add_option("--memory-budget-mb", units.budget_mb,
                 "memory for everything held and in flight (stored hierarchies, uploads, "
                 "analyses, edits, stream encodings), MiB; work that does not fit answers "
                 "RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1) << 30));
  app.add_option("--max-streams", limits.max_concurrent_streams,
                 "most concurrent level streams, followers included (per tenant with --tokens)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 16));
  CLI::Option* follow_option = app.add_option(
      "--max-follow-streams", limits.max_follow_streams,
      "most of those that follow new versions (0..--max-streams; default: 16 or --max-streams "
      "if lower)")
      ->capture_default_str()
      ->check(CLI::Range(0, 1 << 16));
  app.add_option("--max-message-mb", units.max_message_mb, "largest gRPC message either way, MiB")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(2047)));
  app.add_option("--max-name-bytes", limits.max_name_bytes, "longest hierarchy name, bytes")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(4096)));
  app.add_option("--keep-versions", limits.keep_versions,
                 "versions of each hierarchy held for reading and revert (in the store, or in "
                 "memory with --store memory)")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1), std::size_t(1000)));
  app.add_option("--tile-points", limits.tile_points,
                 "analysis: target points of a finest-level tile when the request does not say; "
                 "a larger input is analysed tile by tile")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(1000), std::size_t(1) << 32));
  app.add_option("--tile-cache-mb", units.tile_cache_mb,
                 "analysis: outputs of tile jobs kept, by the digest of their inputs, so that "
                 "an add or erase computes only the tiles it touches (their halos and the "
                 "coarser tiles above them); MiB within the memory budget, which takes them back "
                 "when it needs room (default: an eighth of the budget; 0: none)")
      ->check(CLI::Range(std::int64_t(0), std::int64_t(1) << 30));
  app.add_option("--tile-threads", limits.tile_threads,
                 "analysis: tile jobs of one analysis run at once in this server, sharing its "
                 "cores (each job on cores / N of them); the result does not depend on it")
      ->capture_default_str()
      ->check(CLI::Range(1, 256));
  return follow_option;
}

// How long clients may take, and how the server ends.
void add_time_options(CLI::App& app, ServerOptions& o, Units& units) {
  app.add_option("--upload-idle-timeout", units.upload_idle_s,
                 "seconds an upload may send nothing, while its payload arrives, before it is "
                 "cancelled (the server's decoding and storing after the last chunk is not timed)")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 86400.0));
  app.add_option("--upload-timeout", units.upload_timeout_s,
                 "seconds an upload's payload may take to arrive in all before it is cancelled")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 86400.0));
  app.add_option("--upload-min-rate-kb", units.upload_min_rate_kb,
                 "KiB a second an upload must send at least, averaged over each period of "
                 "--upload-idle-timeout while its payload arrives (0: no minimum)")
      ->capture_default_str()
      ->check(CLI::Range(std::size_t(0), std::size_t(1) << 20));
  app.add_option("--max-tenant-uploads", o.limits.max_tenant_uploads,
                 "most uploads in flight at once, per tenant with --tokens (each holds a thread "
                 "while it arrives); beyond, RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 16));
  app.add_option("--max-threads", o.max_threads,
                 "most threads serving calls; calls beyond answer RESOURCE_EXHAUSTED")
      ->capture_default_str()
      ->check(CLI::Range(16, 1 << 16));
  app.add_option("--drain", o.drain_seconds,
                 "seconds between SIGTERM and the grace during which calls are still served and "
                 "health answers NOT_SERVING (for load balancers to move traffic away); a second "
                 "SIGTERM or SIGINT ends it")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 600.0));
  app.add_option("--grace", o.grace_seconds,
                 "seconds in-flight calls get on shutdown; the process exits by then")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 3600.0));
}

// What the server does in the background.
void add_background_options(CLI::App& app, ServerOptions& o) {
  app.add_option("--prepare-streams", o.prepare_streams,
                 "streams encoded into the payload cache right after each analysis, edit and "
                 "revert, so that their first viewer waits no longer than later ones: "
                 "any-order-details (the closed loop of `mps stream --mode details --any-order`, "
                 "the costly one), any-order-points, or none")
      ->capture_default_str()
      ->delimiter(',')
      ->check(CLI::IsMember({"any-order-details", "any-order-points", "none"}));
  app.add_option("--tile-workers", o.tile_workers,
                 "with a PostgreSQL store: threads that claim and run the tile jobs of every "
                 "replica's tiled analyses (sharing the cores: each job on cores / N); an analysis's jobs go "
                 "through the store, so all replicas run them; 0: this replica runs none")
      ->capture_default_str()
      ->check(CLI::Range(0, 64));
}

// `port` is 0..65535 in decimal. Strictly: gRPC reads the port modulo 2^16 (4294967297 listened
// on port 1, 99999 on 34463).
bool valid_port(const std::string& port) {
  return !port.empty() && port.size() <= 5 &&
         port.find_first_not_of("0123456789") == std::string::npos && std::stoul(port) <= 65535;
}

}  // namespace

std::optional<int> parse_server_options(int argc, char** argv, ServerOptions* options) {
  CLI::App app{"mps-server: multiresolution point-set surfaces over gRPC"};
  app.footer(
      "At start the server re-executes itself once with GLIBC_TUNABLES=glibc.malloc.hugetlb=1 "
      "(malloc on transparent huge pages); GLIBC_TUNABLES=glibc.malloc.hugetlb=0 or "
      "MPS_NO_HUGE_PAGES=1 keeps it from doing so.\n\nSecurity: without --tokens every caller is "
      "one tenant with every right, so the server listens on loopback only unless "
      "--insecure-no-auth; with --tokens, --tls-cert and --tls-key, serve anything beyond loopback "
      "(README.md, Security).");
  Limits& limits = options->limits;
  Units units(limits);
  add_access_options(app, *options);
  add_store_options(app, *options);
  const CLI::Option* follow_option = add_size_options(app, limits, units);
  add_time_options(app, *options, units);
  add_background_options(app, *options);
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    // --help prints and exits 0; every refused setting exits 2, as validate()'s do.
    return app.exit(e) == 0 ? 0 : 2;
  }
  if (follow_option->count() == 0) {
    limits.max_follow_streams = std::min(limits.max_follow_streams, limits.max_concurrent_streams);
  }
  units.apply(limits);
  std::erase(options->prepare_streams, "none");
  return std::nullopt;
}

std::string ServerOptions::host() const { return listen.substr(0, listen.rfind(':')); }

void ServerOptions::validate() const {
  mps::server::validate(limits);
  const auto colon = listen.rfind(':');
  if (colon == std::string::npos) {
    throw std::invalid_argument("--listen needs HOST:PORT, got '" + listen + "'");
  }
  const std::string port = listen.substr(colon + 1);
  if (!valid_port(port)) {
    throw std::invalid_argument("--listen needs a port in 0..65535 after the last ':', got '" +
                                port.substr(0, 64) + (port.size() > 64 ? "...'" : "'"));
  }
  // Who may call: tokens, or nobody beyond this machine unless the operator says so.
  if (tokens_path.empty() && !loopback_host(host()) && !insecure_no_auth) {
    throw std::invalid_argument(
        "refusing to listen on " + host() +
        " without --tokens (anyone who reaches it could read, change and delete every "
        "hierarchy): give --tokens FILE, a loopback address, or --insecure-no-auth");
  }
}

}  // namespace mps::server
