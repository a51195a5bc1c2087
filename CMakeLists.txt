# Builds the lmpbundle LAMMPS plugin (fix bundle/contact, angle_style bundle/bend) against the
# headers and library of the pinned `lammps` wheel in the build environment.
cmake_minimum_required(VERSION 3.20)
project(lmpbundle_plugin LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

find_package(Python COMPONENTS Interpreter REQUIRED)
find_package(MPI REQUIRED COMPONENTS CXX)

# where the build environment's lammps wheel lives (never import it: its import needs libmpi)
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import importlib.util, pathlib; print(pathlib.Path(importlib.util.find_spec('lammps').origin).parent)"
  OUTPUT_VARIABLE LAMMPS_PKG_DIR OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
set(LAMMPS_INCLUDE_DIR "${LAMMPS_PKG_DIR}/include/lammps")
if(NOT EXISTS "${LAMMPS_INCLUDE_DIR}/fix.h")
  message(FATAL_ERROR "lammps wheel headers not found under ${LAMMPS_INCLUDE_DIR}")
endif()
# the plugin's LAMMPS version string ("22 Jul 2025"; LAMMPS notes at load time if it differs): the wheel
# ships no version.h (LAMMPS_VERSION) nor lammpsplugin.h, so it is formed from the wheel's version
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import importlib.metadata as m; v = m.version('lammps').split('.'); import datetime; d = datetime.date(int(v[0]), int(v[1]), int(v[2])); print(d.strftime('%-d %b %Y'))"
  OUTPUT_VARIABLE LAMMPS_VERSION_STRING OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
# BLAS and LAPACK for bundle/minimize's preconditioner: the scipy-openblas32 wheel (symbols
# prefixed scipy_), found at run time beside lmpbundle in site-packages
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import scipy_openblas32 as s; print(s.get_include_dir()); print(s.get_lib_dir())"
  OUTPUT_VARIABLE OPENBLAS_DIRS OUTPUT_STRIP_TRAILING_WHITESPACE COMMAND_ERROR_IS_FATAL ANY)
string(REPLACE "\n" ";" OPENBLAS_DIRS "${OPENBLAS_DIRS}")
list(GET OPENBLAS_DIRS 0 OPENBLAS_INCLUDE_DIR)
list(GET OPENBLAS_DIRS 1 OPENBLAS_LIB_DIR)
message(STATUS "lmpbundle plugin: LAMMPS ${LAMMPS_VERSION_STRING} headers in ${LAMMPS_INCLUDE_DIR}")

add_library(lmpbundleplugin MODULE
  plugin/lmpbundle_plugin.cpp
  plugin/fix_bundle_contact.cpp
  plugin/angle_bundle_bend.cpp
  plugin/bundle_minimize.cpp
  plugin/bundle_precondition.cpp)
set_target_properties(lmpbundleplugin PROPERTIES PREFIX "" SUFFIX ".so"
  # installed as site-packages/lmpbundle/_plugin/; the BLAS wheel as site-packages/scipy_openblas32/
  INSTALL_RPATH "$ORIGIN/../../scipy_openblas32/lib" BUILD_RPATH "${OPENBLAS_LIB_DIR}")
target_include_directories(lmpbundleplugin PRIVATE "${LAMMPS_INCLUDE_DIR}" plugin)
target_include_directories(lmpbundleplugin SYSTEM PRIVATE "${OPENBLAS_INCLUDE_DIR}")
target_compile_definitions(lmpbundleplugin PRIVATE LAMMPS_SMALLBIG
  LMPBUNDLE_LAMMPS_VERSION="${LAMMPS_VERSION_STRING}")
# -fno-math-errno (sqrt sets no errno) and -fno-trapping-math (no floating-point traps) let the
# branch-free contact stream vectorise; -ffp-contract=off keeps every instruction-set clone of it
# bit-identical. None of them changes a result.
target_compile_options(lmpbundleplugin PRIVATE -O3 -fopenmp-simd -fno-math-errno -fno-trapping-math -ffp-contract=off -Wall -Wextra)
target_link_libraries(lmpbundleplugin PRIVATE "${LAMMPS_PKG_DIR}/liblammps.so" MPI::MPI_CXX
  "${OPENBLAS_LIB_DIR}/libscipy_openblas.so")

install(TARGETS lmpbundleplugin LIBRARY DESTINATION lmpbundle/_plugin)
install(DIRECTORY templates/ DESTINATION lmpbundle/templates)
