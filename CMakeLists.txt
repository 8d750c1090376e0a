cmake_minimum_required(VERSION 3.18)
project(vecsurf LANGUAGES CXX)

# The plugin is compiled against the installed Mitsuba and Dr.Jit wheels: their
# headers, their libraries, and the flags their ABI was built with.
find_package(Python COMPONENTS Interpreter REQUIRED)
function(python_path out code)
  execute_process(COMMAND "${Python_EXECUTABLE}" -c "${code}"
                  OUTPUT_VARIABLE value OUTPUT_STRIP_TRAILING_WHITESPACE
                  RESULT_VARIABLE rc)
  if(NOT rc EQUAL 0)
    message(FATAL_ERROR "vecsurf: could not run '${code}' with ${Python_EXECUTABLE}: "
                        "install mitsuba==3.9.1, drjit==1.5.0 and nanobind first")
  endif()
  set(${out} "${value}" PARENT_SCOPE)
endfunction()
python_path(MI_DIR "import mitsuba, os; print(os.path.dirname(mitsuba.__file__))")
python_path(DR_DIR "import drjit, os; print(os.path.dirname(drjit.__file__))")
python_path(NB_INC "import nanobind; print(nanobind.include_dir())")
python_path(NB_DIR "import nanobind, os; print(os.path.dirname(nanobind.__file__))")

# One module per plugin; Mitsuba's plugin manager finds plugins/<name>.so
# GCC's Haswell tuning clears and copies the iteration's small structs (an
# Outcome, 128 bytes) with rep stos / rep movs, slow to start on AMD's cores:
# vector stores instead, up to 1 KiB (docs/performance.md)
set(VECSURF_CXX_OPTIONS -O3 -march=haswell -fno-strict-aliasing -fno-math-errno
    -mmemset-strategy=vector_loop:1024:noalign,libcall:-1:noalign
    -mmemcpy-strategy=vector_loop:1024:noalign,libcall:-1:noalign)

function(vecsurf_plugin name)
  add_library(${name} MODULE plugin/${name}.cpp)
  set_target_properties(${name} PROPERTIES
    PREFIX ""
    CXX_STANDARD 17
    CXX_STANDARD_REQUIRED ON
    CXX_VISIBILITY_PRESET hidden
    POSITION_INDEPENDENT_CODE ON
    # vecsurf/plugins/ -> site-packages/{mitsuba,drjit}
    INSTALL_RPATH "$ORIGIN/../../mitsuba;$ORIGIN/../../drjit"
    BUILD_RPATH "${MI_DIR};${DR_DIR}")
  target_include_directories(${name} PRIVATE
    "${CMAKE_CURRENT_SOURCE_DIR}/plugin"
    "${MI_DIR}/include" "${DR_DIR}/include" "${NB_INC}"
    "${NB_DIR}/ext/robin_map/include"
    # after the wheel's headers: supplies one header the wheel leaves out
    "${CMAKE_CURRENT_SOURCE_DIR}/plugin/compat")
  target_compile_options(${name} PRIVATE ${VECSURF_CXX_OPTIONS})
  target_compile_definitions(${name} PRIVATE
    MI_ENABLE_LLVM=1 MI_ENABLE_CUDA=1 MI_ENABLE_EMBREE=1 MI_ENABLE_AUTODIFF=1
    LITTLE_ENDIAN NDEBUG)
  target_link_libraries(${name} PRIVATE
    "${MI_DIR}/libmitsuba.so" "${DR_DIR}/libdrjit-core.so" "${DR_DIR}/libdrjit-extra.so" ${CMAKE_DL_LIBS})
  install(TARGETS ${name} LIBRARY DESTINATION vecsurf/plugins)
endfunction()

vecsurf_plugin(vectorsurface)
vecsurf_plugin(vectormesh)

# The callback alone on the bench's rays (tools/replay.cpp; docs/performance.md)
option(VECSURF_REPLAY "build tools/replay.cpp (vecsurf_replay)" OFF)
option(VECSURF_REPLAY_COUNTERS "vecsurf_replay also counts the iteration's work" OFF)
if(VECSURF_REPLAY)
  find_package(Threads REQUIRED)
  add_executable(vecsurf_replay tools/replay.cpp)
  set_target_properties(vecsurf_replay PROPERTIES CXX_STANDARD 17 CXX_STANDARD_REQUIRED ON)
  target_include_directories(vecsurf_replay PRIVATE plugin "${DR_DIR}/include")
  target_compile_options(vecsurf_replay PRIVATE ${VECSURF_CXX_OPTIONS})
  target_link_libraries(vecsurf_replay PRIVATE Threads::Threads ${CMAKE_DL_LIBS})
  target_compile_definitions(vecsurf_replay PRIVATE VECSURF_SEED_LOG)
  if(VECSURF_REPLAY_COUNTERS)
    target_compile_definitions(vecsurf_replay PRIVATE VECSURF_COUNTERS)
  endif()
endif()
