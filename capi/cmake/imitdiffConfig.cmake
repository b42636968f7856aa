# imitdiff's CMake package, installed as PREFIX/lib/cmake/imitdiff/ by capi/install.sh. A consumer (a ROS 2
# package, any CMake project) finds it through CMAKE_PREFIX_PATH:
#
#   find_package(imitdiff 0.1 REQUIRED)
#   target_link_libraries(my_node PRIVATE imitdiff::imitdiff)          # libimitdiff.so
#   target_link_libraries(my_node PRIVATE imitdiff::imitdiff_static)   # or libimitdiff.a and its system libraries
#
# Both targets carry the include directory (imitdiff.h, imitdiff.hpp).
include(CMakeFindDependencyMacro)
find_dependency(Threads)

get_filename_component(_imitdiff_prefix "${CMAKE_CURRENT_LIST_DIR}/../../.." ABSOLUTE)

if(NOT TARGET imitdiff::imitdiff)
  add_library(imitdiff::imitdiff SHARED IMPORTED)
  set_target_properties(imitdiff::imitdiff PROPERTIES
    IMPORTED_LOCATION "${_imitdiff_prefix}/lib/${CMAKE_SHARED_LIBRARY_PREFIX}imitdiff${CMAKE_SHARED_LIBRARY_SUFFIX}"
    IMPORTED_SONAME "${CMAKE_SHARED_LIBRARY_PREFIX}imitdiff${CMAKE_SHARED_LIBRARY_SUFFIX}"
    INTERFACE_INCLUDE_DIRECTORIES "${_imitdiff_prefix}/include")
endif()

if(NOT TARGET imitdiff::imitdiff_static)
  add_library(imitdiff::imitdiff_static STATIC IMPORTED)
  # What `rustc --print native-static-libs` lists for Linux (the C runtime and libgcc_s come with the compiler).
  set_target_properties(imitdiff::imitdiff_static PROPERTIES
    IMPORTED_LOCATION "${_imitdiff_prefix}/lib/${CMAKE_STATIC_LIBRARY_PREFIX}imitdiff${CMAKE_STATIC_LIBRARY_SUFFIX}"
    INTERFACE_INCLUDE_DIRECTORIES "${_imitdiff_prefix}/include"
    INTERFACE_LINK_LIBRARIES "Threads::Threads;${CMAKE_DL_LIBS};m;rt;util")
endif()

unset(_imitdiff_prefix)
