# The kneenav OpenIGTLink interop programs, for building by hand (the test builds them with g++):
#   cmake -S tests/igtl_cpp -B build/igtl_cpp && cmake --build build/igtl_cpp
cmake_minimum_required(VERSION 3.10)
project(kneenav_igtl_interop CXX)
find_package(OpenIGTLink REQUIRED)
include(${OpenIGTLink_USE_FILE})
foreach(name plus_server slicer_client)
  add_executable(${name} ${name}.cxx)
  target_link_libraries(${name} OpenIGTLink)
endforeach()
