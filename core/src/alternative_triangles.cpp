// Beyond the paper (DetailOptions::fallbacks, alternative_searches): further triangles for a point
// whose non-orthogonal projection (Section 4.2.3) found no r on the triangle Section 4.2.2 chose.
// The paper only jitters r on that triangle.

#include <algorithm>
#include <cmath>

#include "base_triangle.h"
#include "tangent_basis.h"

namespace mps::detail {

void alternative_triangles(const KnnIndex& index, const Vec3& q, const Vec3& n,
                           const BaseTriangleOptions& options,
                           const AlternativeTriangleSearch& search,
                           BaseTriangleScratch& scratch, std::vector<std::array<Index, 3>>& out) {
  out.clear();
  Vec3 u, v;
  tangent_basis(n, u, v);
  const std::size_t max_count = search.max_count;
  const std::size_t m = std::max<std::size_t>(options.k, search.candidates);
  index.knn(q, m, scratch.indices, scratch.squared_distances);
  if (scratch.indices.empty()) return;
  const Scalar radius = std::sqrt(scratch.squared_distances.back());
  if (!(radius > 0)) return;
  // No (1 + epsilon) filter here: the points above and below H are what lets a plane pass
  // through q.
  const std::vector<Vec3>& positions = index.positions();
  scratch.fan.clear();
  for (const Index i : scratch.indices) {
    const Vec3 d = positions[i] - q;
    const Scalar x = d.dot(u), y = d.dot(v);
    const Scalar rho = std::sqrt(x * x + y * y);  // std::hypot is several times slower
    if (rho <= kCoincident * radius) continue;
    scratch.fan.push_back({i, x, y, d.dot(n), rho, 0});
  }
  std::sort(scratch.fan.begin(), scratch.fan.end(), by_distance);
  const std::size_t count = std::min(scratch.fan.size(), search.candidates);
  using Scored = BaseTriangleScratch::ScoredTriangle;
  // In the scratch, so that a call allocates nothing once warm (16 candidates make 560 triangles).
  std::vector<Scored>& scored = scratch.scored;
  std::vector<Scored>& enclosing = scratch.enclosing;
  scored.clear();
  for (std::size_t i = 0; i < count; ++i) {
    for (std::size_t j = i + 1; j < count; ++j) {
      for (std::size_t k = j + 1; k < count; ++k) {
        const Candidate& a = scratch.fan[i];
        const Candidate& b = scratch.fan[j];
        const Candidate& c = scratch.fan[k];
        const Vec3 pa(a.x, a.y, a.z), pb(b.x, b.y, b.z), pc(c.x, c.y, c.z);
        const Vec3 cross = (pb - pa).cross(pc - pa);
        const Scalar longest =
            std::max({(pb - pa).head<2>().squaredNorm(), (pc - pa).head<2>().squaredNorm(),
                      (pc - pb).head<2>().squaredNorm()});
        // Not a sliver in projection on H, and n_T within acos(min_cosine) of n(q).
        if (!(std::abs(cross.z()) > options.sliver_area * longest) ||
            !(std::abs(cross.z()) >= search.min_cosine * cross.norm())) {
          continue;
        }
        const Vec3 normal = cross.normalized();
        // q is the origin of this frame. |q - r| is about its height over H_T along n(q), and
        // the fixed point of Eq. 11 contracts by about |q - r| |dn/dr|: the lower, the safer.
        const Scalar along_n = std::abs(normal.dot(pa)) / std::abs(normal.z());
        const auto side = [](const Candidate& p0, const Candidate& p1) {
          return p0.x * p1.y - p0.y * p1.x;
        };
        const Scalar s0 = side(a, b), s1 = side(b, c), s2 = side(c, a);
        const bool encloses = (s0 >= 0 && s1 >= 0 && s2 >= 0) || (s0 <= 0 && s1 <= 0 && s2 <= 0);
        scored.push_back({along_n / radius, encloses, {a.index, b.index, c.index}});
      }
    }
  }
  const auto by_score = [](const Scored& x, const Scored& y) {
    return x.score < y.score || (x.score == y.score && x.vertices < y.vertices);
  };
  // Half of the list from the triangles that enclose q (r then stays inside T, as Section
  // 4.2.3 wants), the rest from all, lowest first. Only the best few of each are needed: the
  // first max_count - h of all that are not among the h enclosing ones lie within the first
  // max_count of all, so two partial sorts give what sorting everything would (the order is
  // total: each triangle appears once).
  const std::size_t half = (max_count + 1) / 2;
  enclosing.clear();
  for (const Scored& t : scored) {
    if (t.encloses) enclosing.push_back(t);
  }
  const std::size_t enclosing_kept = std::min(half, enclosing.size());
  std::partial_sort(enclosing.begin(), enclosing.begin() + std::ptrdiff_t(enclosing_kept),
                    enclosing.end(), by_score);
  const std::size_t kept = std::min(max_count, scored.size());
  std::partial_sort(scored.begin(), scored.begin() + std::ptrdiff_t(kept), scored.end(), by_score);
  for (std::size_t i = 0; i < enclosing_kept; ++i) out.push_back(enclosing[i].vertices);
  for (std::size_t i = 0; i < kept && out.size() < max_count; ++i) {
    if (std::find(out.begin(), out.end(), scored[i].vertices) == out.end()) {
      out.push_back(scored[i].vertices);
    }
  }
}

}  // namespace mps::detail
