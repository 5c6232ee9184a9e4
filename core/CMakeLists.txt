# mps_core: the algorithms of the paper. Knows nothing of gRPC; uses Draco only for file io.
add_library(mps_core
  src/point_set.cpp
  src/attributes.cpp
  src/io_ply.cpp
  src/io_ply_write.cpp
  src/io_text.cpp
  src/io_draco.cpp
  src/io_draco_attributes.cpp
  src/io.cpp
  src/knn.cpp
  src/knn_tree.cpp
  src/mls.cpp
  src/normals.cpp
  src/normal_orientation.cpp
  src/clustering.cpp
  src/cluster_attributes.cpp
  src/cluster_split.cpp
  src/cluster_refinement.cpp
  src/neighbourhood_condition.cpp
  src/centroid_neighbours.cpp
  src/boundary_centroids.cpp
  src/levels.cpp
  src/base_triangle.cpp
  src/alternative_triangles.cpp
  src/base_point.cpp
  src/details.cpp
  src/tile_job_format.cpp
  src/tile_job_threads.cpp
  src/tiled_analysis.cpp
  src/tiling.cpp
  src/attribute_details.cpp
  src/synthesis.cpp
  src/line_intersection.cpp
  src/hierarchy.cpp
  src/editing.cpp
  src/incremental.cpp
  src/stats.cpp
  src/check.cpp
  src/points_change.cpp
  src/attribute_edit.cpp
)
target_include_directories(mps_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                    PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(mps_core
  PUBLIC Eigen3::Eigen
  PRIVATE nanoflann::nanoflann draco::draco OpenMP::OpenMP_CXX Threads::Threads)
# glibc's vector math library (libmvec, part of libc6): the MLS kernel's exp two at a time.
# Optional: without it (another libc, another architecture) the kernel calls std::exp.
include(CheckCXXSourceCompiles)
set(CMAKE_REQUIRED_LIBRARIES mvec)
check_cxx_source_compiles([=[
#include <emmintrin.h>
extern "C" __m128d _ZGVbN2v_exp(__m128d);
int main() { double out[2]; _mm_storeu_pd(out, _ZGVbN2v_exp(_mm_set1_pd(0.5))); return out[0] > 1 ? 0 : 1; }
]=] MPS_HAVE_LIBMVEC)
unset(CMAKE_REQUIRED_LIBRARIES)
if(MPS_HAVE_LIBMVEC)
  target_compile_definitions(mps_core PRIVATE MPS_HAVE_LIBMVEC=1)
  target_link_libraries(mps_core PRIVATE mvec)
endif()
# Draco's exported include dir.
target_compile_features(mps_core PUBLIC cxx_std_20)

# mps_huge_pages: malloc on transparent huge pages for the executables that run analyses
# (process/huge_pages.h); a setting of the process, so not in mps_core's API.
add_library(mps_huge_pages STATIC process/huge_pages.cpp)
target_include_directories(mps_huge_pages PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/process)
