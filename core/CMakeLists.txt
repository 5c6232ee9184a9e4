# mps_core: the algorithms of the paper. Knows nothing of gRPC; uses Draco only for file io.
add_library(mps_core
  src/point_set.cpp
  src/io_ply.cpp
  src/io_text.cpp
  src/io_draco.cpp
  src/io.cpp
  src/knn.cpp
  src/mls.cpp
  src/normals.cpp
  src/clustering.cpp
  src/levels.cpp
  src/base_triangle.cpp
  src/details.cpp
  src/synthesis.cpp
  src/hierarchy.cpp
  src/editing.cpp
  src/stats.cpp
)
target_include_directories(mps_core PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include
                                    PRIVATE ${CMAKE_CURRENT_SOURCE_DIR}/src)
target_link_libraries(mps_core
  PUBLIC Eigen3::Eigen
  PRIVATE nanoflann::nanoflann draco::draco OpenMP::OpenMP_CXX Threads::Threads)
# Draco's exported include dir.
target_compile_features(mps_core PUBLIC cxx_std_20)
