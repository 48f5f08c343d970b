# drop_missing_includes.cmake -- pass as -DCMAKE_PROJECT_INCLUDE=<this file>.
#
# The ros-kilted-* wheels on PyPI ship CMake exports that name include
# directories of the machine they were built on, e.g.
#   /opt/python/cp311-cp311/include/python3.11
#   /opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include
# (seen on service_msgs::*__rosidl_generator_py and rmw_dds_common::*).
# CMake refuses to generate when an imported target lists a path that does not
# exist, so rosidl_generate_interfaces() fails in a venv built from the wheels.
# The real Python and NumPy include directories reach the build anyway through
# rosidl_generator_py's own find_package(Python3 ... Development NumPy), so the
# bogus entries can simply be removed.
#
# CMake includes this file at the end of every project() call. It defers a
# function to the end of the top-level directory (after every find_package()
# has run) that removes non-existent absolute paths from the include
# properties of all imported targets. Entries with generator expressions are
# kept. Harmless in a normal ROS 2 install (nothing is missing, nothing is
# dropped). Needs CMake >= 3.21 (DIRECTORY property IMPORTED_TARGETS).

include_guard(GLOBAL)

if(CMAKE_VERSION VERSION_LESS 3.21)
  message(WARNING
    "drop_missing_includes.cmake needs CMake >= 3.21; doing nothing")
  return()
endif()

function(_dmi_collect_dirs dir out_var)
  set(result "${dir}")
  get_property(subdirs DIRECTORY "${dir}" PROPERTY SUBDIRECTORIES)
  foreach(sub IN LISTS subdirs)
    _dmi_collect_dirs("${sub}" sub_result)
    list(APPEND result ${sub_result})
  endforeach()
  set(${out_var} "${result}" PARENT_SCOPE)
endfunction()

function(_dmi_drop_missing_includes)
  _dmi_collect_dirs("${CMAKE_SOURCE_DIR}" dirs)
  set(dropped "")
  foreach(dir IN LISTS dirs)
    get_property(targets DIRECTORY "${dir}" PROPERTY IMPORTED_TARGETS)
    foreach(tgt IN LISTS targets)
      if(NOT TARGET ${tgt})  # imported in a subdirectory, not visible here
        continue()
      endif()
      foreach(prop INTERFACE_INCLUDE_DIRECTORIES
                   INTERFACE_SYSTEM_INCLUDE_DIRECTORIES)
        get_target_property(incs ${tgt} ${prop})
        if(NOT incs)
          continue()
        endif()
        set(kept "")
        set(changed FALSE)
        foreach(inc IN LISTS incs)
          if(inc MATCHES "\\$<" OR NOT IS_ABSOLUTE "${inc}" OR EXISTS "${inc}")
            list(APPEND kept "${inc}")
          else()
            set(changed TRUE)
            list(APPEND dropped "${tgt}: ${inc}")
          endif()
        endforeach()
        if(changed)
          set_property(TARGET ${tgt} PROPERTY ${prop} "${kept}")
        endif()
      endforeach()
    endforeach()
  endforeach()
  list(REMOVE_DUPLICATES dropped)
  list(LENGTH dropped n)
  if(n GREATER 0)
    message(STATUS
      "drop_missing_includes: removed ${n} non-existent include dir(s) from imported targets")
    foreach(d IN LISTS dropped)
      message(VERBOSE "  ${d}")
    endforeach()
  endif()
endfunction()

# Only once, for the top-level project; runs when the top-level
# CMakeLists.txt has been processed completely.
if(CMAKE_CURRENT_SOURCE_DIR STREQUAL CMAKE_SOURCE_DIR)
  cmake_language(DEFER DIRECTORY "${CMAKE_SOURCE_DIR}"
    CALL _dmi_drop_missing_includes)
endif()
