add_library(odu_cli_lib STATIC catalog.cc cloud.cc eval.cc model_file.cc online.cc progress.cc)
target_include_directories(odu_cli_lib PUBLIC ${CMAKE_CURRENT_SOURCE_DIR})
target_link_libraries(odu_cli_lib PUBLIC odu_core odu_client odu_client_json odu_client_roi nlohmann_json::nlohmann_json CLI11::CLI11
                                   PRIVATE odu_warnings)
add_executable(odufinder odufinder.cc)
target_link_libraries(odufinder PRIVATE odu_cli_lib odu_auth CLI11::CLI11 odu_warnings)
target_compile_definitions(odufinder PRIVATE ODU_VERSION="${PROJECT_VERSION}")
