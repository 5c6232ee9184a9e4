# clients/web: the browser viewer and its bridge (Node, npm; nothing here is compiled by CMake).
# Both tests run test/run.sh, which skips (77) when node 20, npm or (for the browser) chromium is
# missing. They build and run in stage/ of this build folder (scripts/npm-install.sh STAGE: nothing
# is written into the source tree), its node_modules a link to clients/web/node_modules when that
# one matches the lockfile, else its own npm install, kept so that reruns only rebundle the page.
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
    ENVIRONMENT "MPS_WEB_STAGE=${CMAKE_CURRENT_BINARY_DIR}/stage;MPS_SERVER_BIN=$<TARGET_FILE:mps-server>;MPS_CLIENT_BIN=$<TARGET_FILE:mps>")
endif()
