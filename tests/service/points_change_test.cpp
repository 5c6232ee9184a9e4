// Issue 27: the AddPoints / ErasePoints suite (points_change_suite.h) without a store and on
// SQLite; cluster_test.cpp runs it on PostgreSQL.
#include "points_change_suite.h"

namespace mps::server::points_change_test {

INSTANTIATE_TEST_SUITE_P(Stores, PointsChange, ::testing::Values("memory", "sqlite"));

}  // namespace mps::server::points_change_test
