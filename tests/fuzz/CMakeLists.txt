# libFuzzer targets (the fuzz preset: clang-14, every library built with
# -fsanitize=fuzzer-no-link,address,undefined; these link -fsanitize=fuzzer). Seed corpora in
# corpus/<target>/; scripts/fuzz.sh runs them, scripts/test.sh briefly.
function(odu_fuzz name)
  add_executable(${name} ${name}.cc ${ARGN})
  target_link_options(${name} PRIVATE -fsanitize=fuzzer)
endfunction()

odu_fuzz(fuzz_image)
target_link_libraries(fuzz_image PRIVATE odu_input_check)
odu_fuzz(fuzz_mask)
target_link_libraries(fuzz_mask PRIVATE odu_input_check)
odu_fuzz(fuzz_text)
target_link_libraries(fuzz_text PRIVATE odu_input_check)
odu_fuzz(fuzz_manifest ${PROJECT_SOURCE_DIR}/cli/catalog.cc)
target_include_directories(fuzz_manifest PRIVATE ${PROJECT_SOURCE_DIR}/cli)
target_link_libraries(fuzz_manifest PRIVATE absl::status absl::statusor absl::strings)
odu_fuzz(fuzz_model_file)
target_link_libraries(fuzz_model_file PRIVATE odu_core)
odu_fuzz(fuzz_pcd)
target_link_libraries(fuzz_pcd PRIVATE odu_client_roi)
