# A program of a robot team's own, built against an installed odufinder (tests/install_test.sh):
# find_package(odufinder CONFIG) and the two imported targets, nothing from the source tree.
cmake_minimum_required(VERSION 3.16)
project(odufinder_consumer LANGUAGES CXX)
set(CMAKE_CXX_STANDARD 17)
find_package(odufinder 0.1 CONFIG REQUIRED)
add_executable(consumer main.cc)
target_link_libraries(consumer PRIVATE odufinder::client odufinder::client_roi)
