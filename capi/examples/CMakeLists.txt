# The examples as a downstream project (a ROS 2 package would do the same): find the installed imitdiff package
# (capi/install.sh PREFIX, then -DCMAKE_PREFIX_PATH=PREFIX) and link its imported target.
#
#   cmake -S capi/examples -B build -DCMAKE_PREFIX_PATH=$PREFIX && cmake --build build
cmake_minimum_required(VERSION 3.16)
project(imitdiff_examples LANGUAGES C CXX)

set(CMAKE_C_STANDARD 99)
set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(imitdiff 0.1 REQUIRED)
find_package(Threads REQUIRED)

add_executable(act_c act.c)
target_link_libraries(act_c PRIVATE imitdiff::imitdiff)

add_executable(act_cpp act.cpp)
target_link_libraries(act_cpp PRIVATE imitdiff::imitdiff)

add_executable(control_loop control_loop.cpp)
target_link_libraries(control_loop PRIVATE imitdiff::imitdiff Threads::Threads)

# The same C program linked with the static library: no libimitdiff.so needed at run time.
add_executable(act_c_static act.c)
target_link_libraries(act_c_static PRIVATE imitdiff::imitdiff_static)

foreach(t act_c act_cpp control_loop act_c_static)
  target_compile_options(${t} PRIVATE -Wall -Wextra)
endforeach()
