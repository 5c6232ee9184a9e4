/* mps_client.h: a small C API for reading levels from an mps-server, details mode included.
 *
 * Why a C API: details mode (TRANSFER_MODE_DETAILS) sends the finer levels as detail tuples that
 * only the paper's synthesis turns back into points, and that synthesis is mps_core. Rather than
 * have every language re-implement the codec and the MLS projection, this library links mps_core
 * and mps_wire and hands out plain arrays: any language with a C FFI (Python's ctypes, say) gets
 * every level, in either mode, bit for bit what the C++ client gets.
 *
 * Use:
 *   mps_stream_options options;
 *   mps_stream_options_init(&options);
 *   options.mode = MPS_MODE_DETAILS;
 *   mps_stream* stream = NULL;
 *   if (mps_stream_open("127.0.0.1:50051", "h1", &options, &stream) != 0) {
 *     fprintf(stderr, "%s\n", mps_stream_error(stream));   // a failed open still gives a stream
 *   }
 *   mps_level level;
 *   while (mps_stream_next(stream, &level) == 1) { ... level.positions[3 * i + k] ... }
 *   if (mps_stream_status(stream) != 0) fprintf(stderr, "%s\n", mps_stream_error(stream));
 *   mps_stream_close(stream);
 *
 * Threads: one stream is used by one thread at a time; distinct streams are independent.
 * Errors: functions return a negative value and the stream keeps a status (the gRPC status code,
 * or MPS_ERROR_* below) and a readable message until it is closed. */
#ifndef MPS_CLIENT_H
#define MPS_CLIENT_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define MPS_CLIENT_API_VERSION 2

#if defined(MPS_CLIENT_BUILDING)
#define MPS_CLIENT_EXPORT __attribute__((visibility("default")))
#else
#define MPS_CLIENT_EXPORT
#endif

enum mps_mode {
  MPS_MODE_POINTS = 0,  /* every level as points */
  MPS_MODE_DETAILS = 1  /* the start level as points, finer ones as details synthesized here */
};

/* Status codes beside gRPC's (0 OK .. 16 UNAUTHENTICATED). */
enum mps_error {
  MPS_ERROR_INVALID_ARGUMENT = 3, /* a bad argument to this API (gRPC's INVALID_ARGUMENT) */
  MPS_ERROR_DATA_LOSS = 15        /* a payload that does not decode (gRPC's DATA_LOSS) */
};

typedef struct mps_stream_options {
  uint32_t start_level;     /* first level sent (default 0) */
  int32_t target_level;     /* last level sent; -1 (default) the finest */
  int32_t mode;             /* enum mps_mode (default MPS_MODE_POINTS) */
  int32_t lossless;         /* non-zero: exact values (default 0: quantized) */
  uint32_t position_bits;   /* quantization bits when not lossless (default 14) */
  uint64_t version;         /* 0 (default): the current version; else an older one still held */
  double timeout_seconds;   /* deadline of the whole stream (default 60) */
  const char* token;        /* NULL or a bearer token, sent as "authorization: Bearer TOKEN" */
  const char* ca_file;      /* NULL: plaintext; else TLS trusting this PEM root certificate */
  const double* band_factors; /* NULL or band_factor_count live band factors for this stream */
  size_t band_factor_count;
  int32_t any_order;        /* non-zero: each level may arrive in another order than the server's
                               (points mode: kd-tree Draco; quantized details mode: tuples grouped
                               by base vertex, MPD3, about half the bytes). API version 2. */
} mps_stream_options;

/* One level, owned by the stream: valid until the next mps_stream_next() or mps_stream_close(). */
typedef struct mps_level {
  uint32_t level;
  uint64_t version;
  uint64_t point_count;
  const double* positions;  /* 3 * point_count: x0 y0 z0 x1 ... */
  const double* normals;    /* 3 * point_count, or NULL when the level has none */
  uint64_t payload_bytes;   /* bytes this level took on the wire */
  double client_synthesis_ms; /* details mode: time synthesizing it here */
} mps_level;

typedef struct mps_stream mps_stream;

/* The version of this API, MPS_CLIENT_API_VERSION. */
MPS_CLIENT_EXPORT int mps_client_api_version(void);

/* Fills `options` with the defaults above. */
MPS_CLIENT_EXPORT void mps_stream_options_init(mps_stream_options* options);

/* Starts StreamLevels on hierarchy `id` of the server at `address` (HOST:PORT). `*out` is set
 * even on failure (free it with mps_stream_close), unless `out` itself is NULL. Returns 0, or the
 * status code (>0) when the arguments are bad or the channel cannot be made; errors from the
 * server arrive through mps_stream_next(). `options` may be NULL (the defaults). */
MPS_CLIENT_EXPORT int mps_stream_open(const char* address, const char* id,
                                      const mps_stream_options* options, mps_stream** out);

/* As mps_stream_open, streaming only the points inside the box `box` = {x0, y0, z0, x1, y1, z1}
 * (StreamLevelsRequest.region in mps.proto: the finest level exactly the points inside it,
 * coarser levels with a small margin; a box outside the model gives levels of 0 points).
 * In details mode the server sends the box's closure (what synthesizing it reads) and the
 * library keeps the target level's synthesized points inside the box: lossless, exactly the
 * hierarchy's. A malformed box (not finite, x0 > x1 ...), or details mode with any_order, fails
 * with INVALID_ARGUMENT through mps_stream_next(). `attributes` as in
 * mps_stream_open_with_attributes (NULL: none). Present where MPS_CLIENT_HAS_REGION is defined
 * (a symbol added to API version 2: mps_stream_options is unchanged). */
#define MPS_CLIENT_HAS_REGION 1
MPS_CLIENT_EXPORT int mps_stream_open_region(const char* address, const char* id,
                                             const mps_stream_options* options,
                                             const double box[6], const char* attributes,
                                             mps_stream** out);

/* Waits for the next level. Returns 1 with `*level` filled, 0 at the end of the stream (then
 * mps_stream_status() says whether it ended well), or -1 on an error. */
MPS_CLIENT_EXPORT int mps_stream_next(mps_stream* stream, mps_level* level);

/* 0 while all is well, else a gRPC status code (or enum mps_error). */
MPS_CLIENT_EXPORT int mps_stream_status(const mps_stream* stream);

/* A readable message for the status ("" when OK). Valid until the stream is closed. */
MPS_CLIENT_EXPORT const char* mps_stream_error(const mps_stream* stream);

/* Issue 26, per-point attributes (added functions, same API version and soname).
 * mps_stream_open with StreamLevelsRequest.attributes: `attributes` is a comma-separated list of
 * positions, normals, colors, a channel's name (HierarchyInfo.attributes) or all; NULL or ""
 * opens as mps_stream_open does. Channels travel in Draco points mode and in details mode (where
 * this library rebuilds them bit for bit); the server refuses what it cannot carry. */
MPS_CLIENT_EXPORT int mps_stream_open_with_attributes(const char* address, const char* id,
                                                      const mps_stream_options* options,
                                                      const char* attributes, mps_stream** out);

/* One attribute channel of the level mps_stream_next() handed out last, owned by the stream and
 * valid as long as that level. */
typedef struct mps_attribute {
  const char* name;       /* "color" (RGB or RGBA), "intensity", ... */
  const char* type;       /* storage type: uint8, int8, uint16, int16, uint32, int32, float32,
                             float64 (8-bit colour is 0..255, float colour 0..1) */
  uint32_t components;    /* values per point */
  const double* values;   /* point_count * components, point-major; every value is exact */
} mps_attribute;

/* Channels of the level handed out last (0 without a selection, or before the first level). */
MPS_CLIENT_EXPORT size_t mps_stream_attribute_count(const mps_stream* stream);
/* Fills `*out` with channel k of that level: 0, or MPS_ERROR_INVALID_ARGUMENT when k is out of
 * range or an argument is NULL. */
MPS_CLIENT_EXPORT int mps_stream_attribute(const mps_stream* stream, size_t k, mps_attribute* out);

/* Issue 25, a decoder without a call (added functions, same API version and soname): for a client
 * that makes the StreamLevels call itself, on its own channel, with its own credentials, metadata
 * and options (Python's Client.stream_levels(mode="details") over grpcio, a followed stream
 * included), and hands each message here serialized. It decodes as mps_stream_next does (Draco
 * and raw levels, details synthesized with mps_core, a details region's cut, each followed
 * version's header). mps_decoder_open sets `*out` to a decoder (0), or returns a status;
 * mps_stream_status, mps_stream_error, the attribute functions and mps_stream_close take it;
 * mps_stream_next refuses it. Present where MPS_CLIENT_HAS_DECODER is defined. */
#define MPS_CLIENT_HAS_DECODER 1
MPS_CLIENT_EXPORT int mps_decoder_open(mps_stream** out);
/* Feeds the next message of the call (a serialized mps.v1.StreamLevelsResponse, `size` bytes).
 * Returns 1 with `*level` filled (valid until the next call or close) when the message completed
 * a level, 0 when it did not, or -1 on an error: DATA_LOSS for a message that does not parse, comes
 * out of order or does not decode; the decoder then keeps its status and refuses what follows. */
MPS_CLIENT_EXPORT int mps_decoder_add(mps_stream* decoder, const void* message, size_t size,
                                      mps_level* level);

/* Cancels the stream if it is still running and frees it. NULL is allowed. */
MPS_CLIENT_EXPORT void mps_stream_close(mps_stream* stream);

#ifdef __cplusplus
}
#endif

#endif /* MPS_CLIENT_H */
