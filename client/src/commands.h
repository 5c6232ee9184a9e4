#pragma once
// The client's subcommands as functions of their options. Each returns the process exit code and
// prints its result (text, or one JSON object with --json) on stdout; errors are thrown as
// CommandError and printed by main as one line.

#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

namespace mps::v1 {
class OutcomeCounts;
}

namespace mps::client {

class Json;

/// The outcome counts as `--json` prints them: one key per name of MPS_DETAIL_OUTCOMES
/// (mps/stats.h), which are OutcomeCounts' field names.
Json outcomes_json(const v1::OutcomeCounts& counts);

class CommandError : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

struct GlobalOptions {
  std::string server = "127.0.0.1:50051";  ///< HOST:PORT (or $MPS_SERVER)
  double timeout_seconds = 60;             ///< deadline of every call
  bool json = false;                       ///< machine-readable output
  /// Sent as "authorization: Bearer TOKEN" on every call when not empty (or $MPS_TOKEN).
  std::string token;
  bool tls = false;         ///< TLS with the system's roots (implied by ca, cert)
  std::string ca;           ///< PEM roots to verify the server with (TLS)
  std::string cert, key;    ///< PEM client certificate and key, for mutual TLS
  /// Tries again after a transient failure (the server unreachable or gone mid-call: UNAVAILABLE,
  /// or a transport error without the server's ErrorInfo), at most this many times, 0.1 s, 0.2 s,
  /// 0.4 s ... apart. Reads and analyses only; a stream resumes where it stopped. Writes (upload,
  /// edits, revert, delete) are never repeated: one may have committed before the failure.
  int retries = 4;
};

struct UploadOptions {
  std::string file;
  std::string name;           ///< default: the file's stem
  bool raw = false;           ///< send a .ply or .drc file's bytes unchanged
  int bits = 0;               ///< 0: lossless float32 Draco, else quantized
};
int run_upload(const GlobalOptions& g, const UploadOptions& o);

struct AnalyzeOptions {
  std::string id;
  unsigned levels = 0;        ///< 0: automatic depth
  std::uint64_t coarsest = 0; ///< 0: server default
  unsigned min_points = 0;
  unsigned k = 0;
  std::string scaling = "none";   ///< none | area | length
  std::string variant = "exact";  ///< exact | fast
  std::uint64_t tile_points = 0;  ///< 0: server default
};
int run_analyze(const GlobalOptions& g, const AnalyzeOptions& o);

/// `version` 0: the current one.
int run_info(const GlobalOptions& g, const std::string& id, std::uint64_t version = 0);
int run_list(const GlobalOptions& g);
/// `text` as a terminal may show it: control characters (C0, DEL, C1) as \xHH, a backslash as
/// two. Names stored before the server refused control characters are printed this way.
std::string printable(std::string_view text);
int run_delete(const GlobalOptions& g, const std::string& id);

struct TransferOptions {
  std::string mode = "points";  ///< points | details
  bool lossless = false;
  unsigned bits = 14;           ///< position bits when not lossless
  std::vector<double> scale;    ///< band factors for this transfer
  std::string encoding = "draco";  ///< draco | raw32 | raw64: levels sent as points
  std::uint64_t version = 0;    ///< version to read (0: the current one)
  bool any_order = false;       ///< points mode: levels may arrive reordered (kd-tree Draco)
  bool spacing_bits = false;    ///< points mode: coarser levels quantized relative to spacing
  /// What travels beside positions (StreamLevelsRequest.attributes): positions,normals is the
  /// stream of before; positions alone leaves the normals out (points mode); otherwise a list of
  /// positions, normals, colors, a channel's name or all.
  std::string attributes = "positions,normals";
  unsigned attribute_bits = 0;  ///< float channels' quantization bits (0: exact)
};

struct FetchOptions {
  std::string id;
  int level = -1;               ///< -1: finest
  std::string out;              ///< .ply or .drc
  TransferOptions transfer;
};
int run_fetch(const GlobalOptions& g, const FetchOptions& o);

struct StreamOptions {
  std::string id;
  std::string out_dir;
  int start = 0;
  int target = -1;              ///< -1: finest
  bool follow = false;
  unsigned versions = 0;        ///< with follow: stop after this many versions (0: never)
  /// With follow: stop once a version at least this one is complete (0: never).
  std::uint64_t until_version = 0;
  /// With follow: accept deltas (StreamLevelsRequest.accept_deltas); each level is still written
  /// whole, the delta applied to the level held.
  bool deltas = true;
  bool no_write = false;        ///< measure only
  /// x0,y0,z0,x1,y1,z1: only the points inside this box (StreamLevelsRequest.region); empty:
  /// whole levels.
  std::vector<double> box;
  /// Level of detail (StreamLevelsRequest.detail): a target spacing, or a camera
  /// x,y,z,fov_degrees,viewport_height_px,max_error_px; a point budget (0: none).
  double spacing = 0;
  std::vector<double> camera;
  std::uint64_t budget = 0;
  TransferOptions transfer;
};
int run_stream(const GlobalOptions& g, const StreamOptions& o);

struct DeformOptions {
  std::string id;
  int level = 0;
  std::vector<double> transform;  ///< 12 numbers, row-major 3x4
  std::vector<double> center;     ///< with radius: region with fall-off
  double radius = 0;
  std::uint64_t expect_version = 0;
  bool wait_for_levels = false;  ///< answer after every finer level is made (EditRequest)
};
int run_deform(const GlobalOptions& g, const DeformOptions& o);

struct ScaleOptions {
  std::string id;
  std::vector<double> factors;
  bool scale_attributes = false;  ///< issue 26: the factors scale the attribute residuals too
  std::uint64_t expect_version = 0;
};
int run_scale(const GlobalOptions& g, const ScaleOptions& o);

/// Issue 26: sets one attribute channel's values at chosen points of a level: a new version.
struct SetAttributeOptions {
  std::string id;
  std::string name;            ///< the channel ("color", "intensity", ...)
  std::vector<double> values;  ///< one tuple for every point, or one per listed index
  int level = -1;              ///< -1: the finest
  std::vector<double> box;     ///< x0,y0,z0,x1,y1,z1
  std::vector<double> sphere;  ///< cx,cy,cz,r
  std::vector<std::uint32_t> indices;
  std::uint64_t expect_version = 0;
};
int run_set_attribute(const GlobalOptions& g, const SetAttributeOptions& o);

struct RevertOptions {
  std::string id;
  std::uint64_t to_version = 0;
  std::uint64_t expect_version = 0;
};
/// Makes a new version equal to an older one (undo).
int run_revert(const GlobalOptions& g, const RevertOptions& o);

/// Issue 27: adds a scan (any file upload reads) to an analysed hierarchy: a new version.
struct AddOptions {
  std::string id;
  std::string file;
  bool raw = false;  ///< send a .ply or .drc file's bytes unchanged
  std::uint64_t expect_version = 0;
};
int run_add(const GlobalOptions& g, const AddOptions& o);

/// Issue 27: erases the finest level's points inside a box or a sphere: a new version.
struct EraseOptions {
  std::string id;
  std::vector<double> box;     ///< x0,y0,z0,x1,y1,z1
  std::vector<double> sphere;  ///< cx,cy,cz,r
  std::uint64_t expect_version = 0;
};
int run_erase(const GlobalOptions& g, const EraseOptions& o);

struct ExportOptions {
  std::string id;
  std::uint64_t version = 0;  ///< 0: the current one
  int level = -1;
  std::string out;
  bool ascii = false;
};
int run_export(const GlobalOptions& g, const ExportOptions& o);

struct GenerateOptions {
  std::string shape = "bumps";  ///< bumps | blob
  std::size_t points = 20000;
  std::string out;              ///< .ply or .drc
  bool colours = false;         ///< add an 8-bit colour channel (add_colour_bands)
};
int run_generate(const GlobalOptions& g, const GenerateOptions& o);

/// Checks `service` ("" for the whole server) with the standard health service.
int run_health(const GlobalOptions& g, const std::string& service);

struct RenderCommandOptions {
  /// A hierarchy id, or a point-set file here (.ply .drc .obj .off .xyz): an existing file wins.
  std::string source;
  /// With an id: the levels to draw, side by side left to right in one PNG (default: the finest).
  std::vector<int> levels;
  std::uint64_t version = 0;  ///< with an id: the version to read (0: the current one)
  std::string out;            ///< FILE.png
  int width = 512;            ///< pixels per picture
  int height = 512;
  double azimuth = -60;       ///< degrees about the up axis (from +x when z is up)
  double elevation = 35;      ///< degrees above the plane normal to the up axis
  std::string up = "z";       ///< x | y | z
  bool shaded = false;        ///< clay even where the points have colours
};
/// Draws levels (or a local file) as shaded splats into a PNG (render.h).
int run_render(const GlobalOptions& g, const RenderCommandOptions& o);

}  // namespace mps::client
