// Tile jobs as bytes (tile_job_format.h) and their computations.

#include "tile_job_format.h"

#include <cstring>
#include <limits>
#include <string>
#include <type_traits>

#include "details_internal.h"
#include "mps/clustering.h"
#include "mps/error.h"
#include "mps/tile_jobs.h"

namespace mps {
namespace detail {

namespace {

// Leads every job and output; bumped whenever a layout below or a computation's result changes,
// so that a replica of another build refuses the bytes instead of misreading them (and a stored
// output of an older computation is never taken for a new one's).
constexpr std::uint32_t kFormat = 0x324a504d;  // "MPJ2": ClusteringOptions' split_incoherent, grid_cell

// Values copied as their bytes: trivially copyable types, and Eigen's fixed-size vectors (three
// doubles, no more).
template <class T>
constexpr bool kBitwise = std::is_trivially_copyable_v<T> || std::is_same_v<T, Vec3>;
static_assert(sizeof(Vec3) == 3 * sizeof(Scalar));

class Writer {
 public:
  template <class T>
  void value(const T& v) {
    static_assert(kBitwise<T>);
    const auto* p = reinterpret_cast<const std::uint8_t*>(&v);
    bytes_.insert(bytes_.end(), p, p + sizeof(T));
  }
  template <class T>
  void array(const std::vector<T>& v) {
    value(std::uint64_t(v.size()));
    const auto* p = reinterpret_cast<const std::uint8_t*>(v.data());
    bytes_.insert(bytes_.end(), p, p + v.size() * sizeof(T));
  }
  void text(const std::string& s) {
    value(std::uint64_t(s.size()));
    bytes_.insert(bytes_.end(), s.begin(), s.end());
  }
  std::vector<std::uint8_t> take() { return std::move(bytes_); }

 private:
  std::vector<std::uint8_t> bytes_;
};

class Reader {
 public:
  explicit Reader(std::span<const std::uint8_t> bytes) : bytes_(bytes) {}
  template <class T>
  void value(T& v) {
    static_assert(kBitwise<T>);
    need(sizeof(T));
    std::memcpy(static_cast<void*>(&v), bytes_.data() + at_, sizeof(T));
    at_ += sizeof(T);
  }
  template <class T>
  void array(std::vector<T>& v) {
    std::uint64_t n = 0;
    value(n);
    if (n > (bytes_.size() - at_) / sizeof(T)) fail();
    v.resize(std::size_t(n));
    if (n == 0) return;  // an empty vector's data() may be null, which memcpy must not get
    std::memcpy(static_cast<void*>(v.data()), bytes_.data() + at_, std::size_t(n) * sizeof(T));
    at_ += std::size_t(n) * sizeof(T);
  }
  void text(std::string& s) {
    std::uint64_t n = 0;
    value(n);
    need(std::size_t(n));
    s.assign(reinterpret_cast<const char*>(bytes_.data() + at_), std::size_t(n));
    at_ += std::size_t(n);
  }
  void finish() const {
    if (at_ != bytes_.size()) fail();
  }

 private:
  [[noreturn]] static void fail() { throw InvalidInput("tile job: malformed bytes"); }
  void need(std::size_t n) const {
    if (n > bytes_.size() - at_) fail();
  }
  std::span<const std::uint8_t> bytes_;
  std::size_t at_ = 0;
};

// One list of fields per options struct serves both directions. A new field changes the struct's
// size, and the static_asserts below then ask for it to be listed here.
template <class IO, class T>
void fields(IO& io, T& o) = delete;

template <class IO>
void fields(IO& io, ClusteringOptions& o) {
  static_assert(sizeof(ClusteringOptions) == 88, "list the new field of ClusteringOptions");
  io.value(o.max_cluster_size), io.value(o.k), io.value(o.support_fraction);
  io.value(o.normal_agreement), io.value(o.flatness), io.value(o.max_refinement_rounds);
  io.value(o.max_centroids), io.value(o.refine_only_where_input_holds);
  io.value(o.boundary_gap), io.value(o.max_boundary_passes);
  // split_incoherent sits in padding, so the size check above never asked for it.
  io.value(o.split_incoherent), io.value(o.grid_cell);
}

template <class IO>
void fields(IO& io, MlsOptions& o) {
  static_assert(sizeof(MlsOptions) == 104, "list the new field of MlsOptions");
  io.value(o.k), io.value(o.support_fraction), io.value(o.normal_mode);
  io.value(o.max_projection_iterations), io.value(o.projection_tolerance);
  io.value(o.accelerate_projection), io.value(o.anderson_memory);
  io.value(o.max_intersection_iterations), io.value(o.intersection_tolerance);
  IntersectionFallback& f = o.intersection_fallback;
  io.value(f.enabled), io.value(f.max_step_halvings), io.value(f.near_reach), io.value(f.far_reach);
  io.value(f.max_expansions), io.value(f.max_narrowing), io.value(f.narrowing_factor);
  io.value(f.min_slope);
}

template <class IO>
void fields(IO& io, CoarseningOptions& o) {
  static_assert(sizeof(CoarseningOptions) == 88 + 104 + 8, "list the new field of CoarseningOptions");
  fields(io, o.clustering);
  fields(io, o.smoothing);
  io.value(o.min_reduction);
}

template <class IO>
void fields(IO& io, DetailOptions& o) {
  io.value(o.filter_epsilon), io.value(o.wide_neighbourhood_k), io.value(o.wide_elevation);
  io.value(o.min_triangle_cosine), io.value(o.sliver_area), io.value(o.exhaustive_candidates);
  io.value(o.tolerance), io.value(o.max_iterations), io.value(o.accelerate);
  io.value(o.max_backtracks), io.value(o.max_jitters), io.value(o.jitter_amplitude);
  io.value(o.jitter_seed), io.value(o.store_delta_tilde), io.value(o.scaling);
  io.value(o.projection), io.value(o.fallbacks);
  io.value(o.damped_projection.iteration_factor), io.value(o.damped_projection.initial_weight);
  io.value(o.damped_projection.min_weight);
  io.value(o.newton.max_iterations), io.value(o.newton.max_backtracks);
  io.value(o.newton.max_step), io.value(o.newton.reach), io.value(o.newton.jacobian_step);
  io.value(o.newton.jacobian_floor);
  io.value(o.min_direction_cosine), io.array(o.alternative_searches);
  io.value(o.correction_tolerance);
}

template <class IO>
void fields(IO& io, BoundingBox& b) {
  io.value(b.min), io.value(b.max);
}

template <class IO>
void fields(IO& io, PointAttributes& channels) {
  std::uint64_t n = channels.size();
  io.value(n);
  if (n > 64) throw InvalidInput("tile job: malformed bytes");
  channels.resize(std::size_t(n));
  for (PointAttribute& c : channels) {
    io.text(c.name), io.value(c.type), io.value(c.components), io.array(c.values);
  }
}

template <class IO>
void fields(IO& io, PointSet& p) {
  io.array(p.positions), io.array(p.normals);
  fields(io, p.attributes);
}

template <class IO>
void fields(IO& io, DetailExtraction& e) {
  DetailLevel& d = e.details;
  io.array(d.triangles), io.array(d.beta1), io.array(d.beta2), io.array(d.delta);
  io.array(d.delta_tilde), io.array(d.corrected), io.array(d.correction);
  io.array(d.fast_correction);
  io.array(e.projected), io.array(e.projected_normals), io.array(e.synthesized);
  io.array(e.fast_synthesized), io.array(e.fast_projected_normals), io.array(e.outcome);
}

template <class IO>
void fields(IO& io, CoarsenJob& j) {
  fields(io, j.options), fields(io, j.context), io.array(j.own);
}
template <class IO>
void fields(IO& io, CoarsenOutput& o) {
  fields(io, o.kept), io.value(o.made), io.value(o.failing);
}
template <class IO>
void fields(IO& io, DetailsJob& j) {
  fields(io, j.mls), fields(io, j.options), fields(io, j.box), fields(io, j.coarse);
  io.value(j.separate_fast), fields(io, j.fast_coarse), io.array(j.fine);
}
template <class IO>
void fields(IO& io, DetailsOutput& o) {
  fields(io, o.extraction), io.array(o.reach);
}

template <class T>
std::vector<std::uint8_t> encoded(const T& value) {
  Writer w;
  w.value(kFormat);
  fields(w, const_cast<T&>(value));  // a Writer only reads
  return w.take();
}

template <class T>
T decoded(std::span<const std::uint8_t> bytes) {
  Reader r(bytes);
  std::uint32_t format = 0;
  r.value(format);
  if (format != kFormat) throw InvalidInput("tile job: bytes of another build's format");
  T value;
  fields(r, value);
  r.finish();
  return value;
}

constexpr Index kNoIndex = std::numeric_limits<Index>::max();

}  // namespace

std::vector<std::uint8_t> encode(const CoarsenJob& job) { return encoded(job); }
std::vector<std::uint8_t> encode(const CoarsenOutput& output) { return encoded(output); }
std::vector<std::uint8_t> encode(const DetailsJob& job) { return encoded(job); }
std::vector<std::uint8_t> encode(const DetailsOutput& output) { return encoded(output); }
CoarsenJob decode_coarsen_job(std::span<const std::uint8_t> b) { return decoded<CoarsenJob>(b); }
CoarsenOutput decode_coarsen_output(std::span<const std::uint8_t> b) {
  return decoded<CoarsenOutput>(b);
}
DetailsJob decode_details_job(std::span<const std::uint8_t> b) { return decoded<DetailsJob>(b); }
DetailsOutput decode_details_output(std::span<const std::uint8_t> b) {
  return decoded<DetailsOutput>(b);
}

CoarsenOutput run(const CoarsenJob& job) {
  if (job.own.size() != job.context.size()) throw InvalidInput("tile job: malformed bytes");
  const CoarseningResult step = coarsen(job.context, job.options);
  // A coarse point's attributes are its cluster's means (issue 26), as without tiles.
  const PointAttributes means = cluster_attribute_means(job.context.attributes, step.coarse);
  const PointSet& centroids = step.coarse.centroids;
  // Each centroid's nearest cluster member (ties: the first). Neighbouring tiles cluster their
  // shared halo each on its own, and keeping the centroids whose nearest member is the tile's
  // own lets each keep its side of the border: no gap, no doubled band.
  std::vector<Index> nearest(centroids.size(), kNoIndex);
  std::vector<Scalar> best(centroids.size(), std::numeric_limits<Scalar>::infinity());
  for (std::size_t j = 0; j < job.context.size(); ++j) {
    const Index c = step.coarse.cluster_of[j];
    const Scalar d2 = (step.smoothed.positions[j] - centroids.positions[c]).squaredNorm();
    if (d2 < best[c]) {
      best[c] = d2;
      nearest[c] = Index(j);
    }
  }
  CoarsenOutput out;
  out.kept.attributes = attribute_layout(means);
  for (std::size_t c = 0; c < centroids.size(); ++c) {
    if (nearest[c] == kNoIndex || !job.own[nearest[c]]) continue;
    out.kept.positions.push_back(centroids.positions[c]);
    out.kept.normals.push_back(centroids.normals[c]);
    for (std::size_t k = 0; k < means.size(); ++k) {
      const std::size_t m = std::size_t(means[k].components);
      const auto first = means[k].values.begin() + std::ptrdiff_t(c * m);
      out.kept.attributes[k].values.insert(out.kept.attributes[k].values.end(), first,
                                           first + std::ptrdiff_t(m));
    }
  }
  out.made = centroids.size();
  out.failing = step.coarse.failing_after_refinement;
  return out;
}

DetailsOutput run(const DetailsJob& job) {
  if (job.coarse.empty()) throw InvalidInput("tile job: a details job without a coarser level");
  const MlsSurface surface(job.coarse, job.mls);
  std::unique_ptr<MlsSurface> fast_surface;
  if (job.separate_fast) fast_surface = std::make_unique<MlsSurface>(job.fast_coarse, job.mls);
  DetailsOutput out;
  out.extraction = extract_details(job.fine, surface, fast_surface ? *fast_surface : surface,
                                   job.options, &out.reach);
  return out;
}

}  // namespace detail

std::vector<std::uint8_t> run_tile_job(TileJobKind kind, std::span<const std::uint8_t> input) {
  switch (kind) {
    case TileJobKind::kCoarsen:
      return detail::encode(detail::run(detail::decode_coarsen_job(input)));
    case TileJobKind::kDetails:
      return detail::encode(detail::run(detail::decode_details_job(input)));
  }
  throw InvalidInput("tile job: unknown kind " + std::to_string(int(kind)));
}

const char* tile_job_kind_name(TileJobKind kind) {
  return kind == TileJobKind::kCoarsen ? "coarsen" : kind == TileJobKind::kDetails ? "details" : "?";
}

}  // namespace mps
