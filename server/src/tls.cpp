#include "tls.h"

#include <grpcpp/security/server_credentials.h>
#include <openssl/bio.h>
#include <openssl/err.h>
#include <openssl/pem.h>
#include <openssl/x509.h>

#include <fstream>
#include <iterator>
#include <stdexcept>

namespace mps::server {
namespace {

std::string read_pem(const std::string& option, const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) throw std::invalid_argument(option + ": cannot read " + path);
  std::string text{std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()};
  if (text.size() > (std::size_t(1) << 20)) {
    throw std::invalid_argument(option + ": " + path + " is over 1 MiB");
  }
  return text;
}

struct BioDeleter {
  void operator()(BIO* b) const { BIO_free(b); }
};
struct X509Deleter {
  void operator()(X509* x) const { X509_free(x); }
};
struct KeyDeleter {
  void operator()(EVP_PKEY* k) const { EVP_PKEY_free(k); }
};

std::unique_ptr<BIO, BioDeleter> bio_of(const std::string& pem) {
  return std::unique_ptr<BIO, BioDeleter>(BIO_new_mem_buf(pem.data(), int(pem.size())));
}

// The first certificate of `pem`, and how many it holds.
std::unique_ptr<X509, X509Deleter> certificates(const std::string& pem, int* count) {
  auto bio = bio_of(pem);
  std::unique_ptr<X509, X509Deleter> first;
  *count = 0;
  while (X509* cert = PEM_read_bio_X509(bio.get(), nullptr, nullptr, nullptr)) {
    if (!first) {
      first.reset(cert);
    } else {
      X509_free(cert);
    }
    ++*count;
  }
  ERR_clear_error();  // the read that ends the loop leaves "no start line"
  return first;
}

}  // namespace

std::shared_ptr<grpc::ServerCredentials> tls_credentials(const TlsFiles& files) {
  grpc::SslServerCredentialsOptions::PemKeyCertPair pair;
  pair.cert_chain = read_pem("--tls-cert", files.cert);
  pair.private_key = read_pem("--tls-key", files.key);
  int count = 0;
  const auto cert = certificates(pair.cert_chain, &count);
  if (!cert) throw std::invalid_argument("--tls-cert: " + files.cert + " holds no PEM certificate");
  // No passphrase callback: a key that needs one is refused rather than prompted for.
  const auto bio = bio_of(pair.private_key);
  const std::unique_ptr<EVP_PKEY, KeyDeleter> key(PEM_read_bio_PrivateKey(
      bio.get(), nullptr, [](char*, int, int, void*) { return 0; }, nullptr));
  ERR_clear_error();
  if (!key) {
    throw std::invalid_argument("--tls-key: " + files.key +
                                " holds no unencrypted PEM private key");
  }
  if (X509_check_private_key(cert.get(), key.get()) != 1) {
    ERR_clear_error();
    throw std::invalid_argument("--tls-key: " + files.key + " is not the key of " + files.cert);
  }
  grpc::SslServerCredentialsOptions options(GRPC_SSL_DONT_REQUEST_CLIENT_CERTIFICATE);
  options.pem_key_cert_pairs.push_back(std::move(pair));
  if (!files.client_ca.empty()) {
    options.pem_root_certs = read_pem("--tls-client-ca", files.client_ca);
    if (!certificates(options.pem_root_certs, &count)) {
      throw std::invalid_argument("--tls-client-ca: " + files.client_ca +
                                  " holds no PEM certificate");
    }
    options.client_certificate_request = GRPC_SSL_REQUEST_AND_REQUIRE_CLIENT_CERTIFICATE_AND_VERIFY;
  }
  return grpc::SslServerCredentials(options);
}

}  // namespace mps::server
