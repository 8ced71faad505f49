# Included after project() of each interface package by `make setup` (CMAKE_PROJECT_INCLUDE), never
# by a ROS install's colcon build: the package CMakeLists stay as upstream would write them.
#
# The PyPI ROS wheels' exported targets (share/*/cmake/*Export.cmake, e.g.
# geometry_msgs::geometry_msgs__rosidl_generator_py) name the include directories of the machine
# the wheels were built on (/opt/python/cp311-cp311/include/python3.11 and its numpy include),
# which CMake rejects as non-existent. At the end of the package's configure step, every imported
# target's such entry is pointed at this interpreter's Python and numpy includes. The installed
# wheel files are left untouched.
if(NOT Python3_EXECUTABLE)
  message(FATAL_ERROR "pypi_wheel_fixes.cmake: pass -DPython3_EXECUTABLE=<the venv's python>")
endif()
execute_process(
  COMMAND "${Python3_EXECUTABLE}" -c "import sysconfig, numpy; print(sysconfig.get_paths()['include']); print(numpy.get_include())"
  OUTPUT_VARIABLE _drisf_includes OUTPUT_STRIP_TRAILING_WHITESPACE RESULT_VARIABLE _drisf_rc)
if(NOT _drisf_rc EQUAL 0)
  message(FATAL_ERROR "pypi_wheel_fixes.cmake: ${Python3_EXECUTABLE} cannot report its Python and numpy includes")
endif()
string(REPLACE "\n" ";" _drisf_includes "${_drisf_includes}")
list(GET _drisf_includes 0 DRISF_PYTHON_INCLUDE)
list(GET _drisf_includes 1 DRISF_NUMPY_INCLUDE)

function(_drisf_fix_wheel_include_dirs)
  get_directory_property(_targets IMPORTED_TARGETS)
  foreach(_target IN LISTS _targets)
    get_target_property(_dirs ${_target} INTERFACE_INCLUDE_DIRECTORIES)
    if(NOT _dirs OR NOT _dirs MATCHES "/opt/python/")
      continue()
    endif()
    set(_fixed "")
    foreach(_dir IN LISTS _dirs)
      if(_dir MATCHES "^/opt/python/.*/numpy/_core/include$" AND NOT EXISTS "${_dir}")
        set(_dir "${DRISF_NUMPY_INCLUDE}")
      elseif(_dir MATCHES "^/opt/python/.*/include/python3\\.[0-9]+$" AND NOT EXISTS "${_dir}")
        set(_dir "${DRISF_PYTHON_INCLUDE}")
      endif()
      list(APPEND _fixed "${_dir}")
    endforeach()
    set_target_properties(${_target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES "${_fixed}")
  endforeach()
endfunction()

# Run after the whole CMakeLists (rosidl_generate_interfaces imports the targets on its way).
cmake_language(DEFER DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}" CALL _drisf_fix_wheel_include_dirs)
