#include "pcl_peer.h"

#include <time.h>

#include <chrono>
#include <cmath>
#include <stdexcept>
#include <vector>

#include "mps/knn.h"

#if MPS_HAVE_PCL
#include <pcl/pcl_config.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <pcl/search/kdtree.h>
#include <pcl/surface/mls.h>
#endif

namespace mps::bench {
namespace {

#ifdef MPS_HAVE_PCL
double cpu_seconds() {
  timespec t{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t);
  return double(t.tv_sec) + 1e-9 * double(t.tv_nsec);
}
#endif

}  // namespace

Scalar mean_spacing(const PointSet& points) {
  if (points.size() < 2) return 0;
  const KnnIndex index(points.positions);
  std::vector<Scalar> nearest(points.size());
#pragma omp parallel
  {
    std::vector<Index> idx;
    std::vector<Scalar> d2;
#pragma omp for schedule(dynamic, 1024)
    for (std::ptrdiff_t i = 0; i < std::ptrdiff_t(points.size()); ++i) {
      index.knn(points.positions[std::size_t(i)], 2, idx, d2);
      nearest[std::size_t(i)] = std::sqrt(d2.back());  // d2[0] is the point itself
    }
  }
  Scalar sum = 0;
  for (const Scalar d : nearest) sum += d;
  return sum / Scalar(points.size());
}

#if MPS_HAVE_PCL

bool pcl_available() { return true; }
const char* pcl_version() { return "PCL " PCL_VERSION_PRETTY; }

PclMlsRun run_pcl_mls(const PointSet& points, Scalar radius, const PclMlsSettings& settings) {
  pcl::PointCloud<pcl::PointXYZ>::Ptr cloud(new pcl::PointCloud<pcl::PointXYZ>);
  cloud->resize(points.size());
  for (std::size_t i = 0; i < points.size(); ++i) {
    const Vec3& p = points.positions[i];
    (*cloud)[i] = pcl::PointXYZ(float(p.x()), float(p.y()), float(p.z()));
  }
  pcl::MovingLeastSquares<pcl::PointXYZ, pcl::PointNormal> mls;
  mls.setInputCloud(cloud);
  mls.setSearchMethod(pcl::search::KdTree<pcl::PointXYZ>::Ptr(new pcl::search::KdTree<pcl::PointXYZ>));
  mls.setPolynomialOrder(settings.polynomial_order);
  mls.setSearchRadius(radius);
  mls.setComputeNormals(settings.compute_normals);
  mls.setNumberOfThreads(unsigned(settings.threads));
  pcl::PointCloud<pcl::PointNormal> out;
  PclMlsRun run;
  const double cpu = cpu_seconds();
  const auto start = std::chrono::steady_clock::now();
  mls.process(out);
  run.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  run.cpu_seconds = cpu_seconds() - cpu;
  run.output_points = out.size();
  return run;
}

#else

bool pcl_available() { return false; }
const char* pcl_version() { return "not built (CMake found no PCL)"; }

PclMlsRun run_pcl_mls(const PointSet&, Scalar, const PclMlsSettings&) {
  throw std::runtime_error("mps-bench was built without PCL");
}

#endif

}  // namespace mps::bench
