#pragma once
// mps-server's TLS: the credentials of --tls-cert, --tls-key and --tls-client-ca, checked at start
// so that a wrong file is one line on stderr instead of a server that cannot handshake.

#include <grpcpp/security/server_credentials.h>

#include <memory>
#include <string>

namespace mps::server {

struct TlsFiles {
  std::string cert;       ///< PEM certificate chain, the server's first
  std::string key;        ///< PEM private key of that certificate
  std::string client_ca;  ///< PEM roots; non-empty: clients must present a certificate they sign
};

/// Server credentials for `files`. Throws std::invalid_argument naming the file and the problem:
/// unreadable, not PEM, a key that does not match the certificate, no certificate in the CA file.
std::shared_ptr<grpc::ServerCredentials> tls_credentials(const TlsFiles& files);

}  // namespace mps::server
