# clients/web: the browser viewer and its bridge (Node, npm; nothing here is compiled by CMake).
# Both tests run test/run.sh, which skips (77) when node 20, npm or (for the browser) chromium is
# missing and keeps its npm install in clients/web/node_modules, so reruns only rebundle the page.
# They share that folder, hence the lock.
if(MPS_BUILD_TESTS)
  add_test(NAME web_bridge COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/test/run.sh --bridge)
  add_test(NAME web_viewer
           COMMAND bash ${CMAKE_CURRENT_SOURCE_DIR}/test/run.sh
                   --screenshot ${CMAKE_CURRENT_BINARY_DIR}/viewer.png)
  set_tests_properties(web_bridge web_viewer PROPERTIES
    LABELS web
    SKIP_RETURN_CODE 77
    RESOURCE_LOCK mps_web_node_modules
    TIMEOUT 600
    ENVIRONMENT "MPS_SERVER_BIN=$<TARGET_FILE:mps-server>;MPS_CLIENT_BIN=$<TARGET_FILE:mps>")
endif()
