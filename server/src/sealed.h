#pragma once
// Checksummed records for the store: SQLite checks its pages' structure but not what a blob
// holds, so a byte overwritten on disk would decode into wrong coordinates without an error.
// Every blob the store writes is sealed (a magic word and a 64-bit checksum before the bytes), and
// every blob it reads is unsealed, which throws StoreError when the bytes changed.

#include <cstdint>
#include <string>
#include <string_view>

namespace mps::server {

/// A 64-bit checksum of `bytes`: any change confined to one aligned 8-byte word changes it, any
/// other change does with probability 1 - 2^-64. Not cryptographic.
std::uint64_t checksum64(std::string_view bytes);

/// "MPSC1", the checksum of `bytes`, then `bytes`.
std::string seal(std::string_view bytes);

/// The bytes of a sealed record, checked. A record written before sealing existed (it starts with
/// a record's own magic word, never "MPSC1") is returned as it is. Throws StoreError naming
/// `what` ("the input of 'h3'") when the checksum does not match or the record is truncated.
std::string_view unseal(std::string_view record, const std::string& what);

}  // namespace mps::server
