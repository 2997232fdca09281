# capi/CMakeLists.txt: the O3N C library for a CMake firmware build.
#
# Copy (or reference) this folder and write in your firmware's CMakeLists.txt:
#
#     set(O3N_RUST_TARGET thumbv7em-none-eabihf CACHE STRING "")   # your core's Rust target
#     add_subdirectory(path/to/o3n/capi o3n)
#     target_link_libraries(my_firmware PRIVATE o3n)
#
# and `#include "o3n.h"`. The `o3n` target is the static library `libo3n_capi.a`, which cargo
# builds from the Rust sources of this repository, together with the include directory
# (capi/include) and, on a hosted build, the system libraries the library needs.
#
# What you need besides CMake: a Rust toolchain (rustup reads the repository's
# rust-toolchain.toml and installs the right one, with the thumb targets), reachable as
# `cargo`. The library does not allocate, needs no libc on bare metal and brings its own
# panic handler there (the `panic-handler` feature, which this file turns on).
#
# Cache variables:
#   O3N_RUST_TARGET       the Rust target triple to build for: thumbv7em-none-eabihf
#                         (Cortex-M4F/M7, hard float), thumbv8m.main-none-eabihf (Cortex-M33,
#                         M55, ...). Empty: the host's own target (a native build, for tests on
#                         a PC). The C compiler must produce code of the same ABI (hard float
#                         for *-eabihf).
#   O3N_CARGO_TARGET_DIR  where cargo writes its build (default: the repository's target/,
#                         shared with the Rust developers' builds, so nothing is built twice).
#   O3N_CARGO             the cargo program (default: cargo from PATH).
#
# The CPU cargo generates code for is set in capi/.cargo/config.toml (target-cpu per target);
# an environment variable RUSTFLAGS, if set, replaces those settings.

cmake_minimum_required(VERSION 3.16)

set(O3N_RUST_TARGET "" CACHE STRING
    "Rust target triple of libo3n_capi.a (empty: the host's own target)")
set(O3N_CARGO_TARGET_DIR "${CMAKE_CURRENT_SOURCE_DIR}/../target" CACHE PATH
    "cargo --target-dir for the O3N library")
set(O3N_CARGO "cargo" CACHE STRING "The cargo program that builds the O3N library")

# 1. Bare metal or hosted? A bare-metal link has no std, so the library must bring a panic
#    handler (the crate's `panic-handler` feature); a hosted one links std, which has one.
set(_o3n_bare_metal OFF)
if(CMAKE_SYSTEM_NAME STREQUAL "Generic" OR O3N_RUST_TARGET MATCHES "-none-eabi(hf)?$")
  set(_o3n_bare_metal ON)
endif()

if(_o3n_bare_metal AND NOT O3N_RUST_TARGET)
  message(FATAL_ERROR "o3n: a bare-metal build needs O3N_RUST_TARGET (e.g. thumbv7em-none-eabihf)")
endif()

# 2. The cargo command line. `--release`: the workspace's release profile (opt-level 3, LTO,
#    panic = abort); `--locked`: exactly the dependency versions of Cargo.lock.
set(_o3n_cargo_args build --release --locked -p o3n-capi)
if(O3N_RUST_TARGET)
  list(APPEND _o3n_cargo_args --target "${O3N_RUST_TARGET}")
endif()
if(_o3n_bare_metal)
  list(APPEND _o3n_cargo_args --features panic-handler)
endif()
# The target directory as an absolute, normalised path (a relative one is taken from here).
get_filename_component(_o3n_target_dir "${O3N_CARGO_TARGET_DIR}" ABSOLUTE
  BASE_DIR "${CMAKE_CURRENT_SOURCE_DIR}")
list(APPEND _o3n_cargo_args --target-dir "${_o3n_target_dir}")

# 3. Where cargo puts the library: <target dir>/<triple>/release/ for a named target,
#    <target dir>/release/ for the host's own.
if(O3N_RUST_TARGET)
  set(_o3n_lib_dir "${_o3n_target_dir}/${O3N_RUST_TARGET}/release")
else()
  set(_o3n_lib_dir "${_o3n_target_dir}/release")
endif()
# libo3n_capi.a (o3n_capi.lib with MSVC, whose prefix is empty and suffix .lib).
set(O3N_LIBRARY "${_o3n_lib_dir}/${CMAKE_STATIC_LIBRARY_PREFIX}o3n_capi${CMAKE_STATIC_LIBRARY_SUFFIX}")

string(REPLACE ";" " " _o3n_cargo_cmdline "${_o3n_cargo_args}")

# 4. Run cargo on every build: the target is ALL and always out of date, and cargo itself
#    decides, from its own fingerprints of the Rust sources, whether anything needs to be
#    recompiled (a no-op build takes well under a second). WORKING_DIRECTORY is this folder
#    so that capi/.cargo/config.toml applies. BYPRODUCTS tells Ninja that this step makes the
#    library file the firmware links.
add_custom_target(o3n_cargo ALL
  COMMAND "${O3N_CARGO}" ${_o3n_cargo_args}
  WORKING_DIRECTORY "${CMAKE_CURRENT_SOURCE_DIR}"
  BYPRODUCTS "${O3N_LIBRARY}"
  COMMENT "cargo ${_o3n_cargo_cmdline}"
  USES_TERMINAL
  VERBATIM)

# 5. The library as a CMake target. IMPORTED: CMake does not build it, it only links the file
#    cargo made; GLOBAL: visible to the parent directory that called add_subdirectory. The
#    dependency on o3n_cargo makes every target that links `o3n` wait for cargo.
add_library(o3n STATIC IMPORTED GLOBAL)
set_target_properties(o3n PROPERTIES
  IMPORTED_LOCATION "${O3N_LIBRARY}"
  INTERFACE_INCLUDE_DIRECTORIES "${CMAKE_CURRENT_SOURCE_DIR}/include")
add_dependencies(o3n o3n_cargo)
# On bare metal the f32 entry points (host golden tests) are absent: O3N_BARE_METAL hides
# their declarations in o3n.h.
if(_o3n_bare_metal)
  set_property(TARGET o3n APPEND PROPERTY INTERFACE_COMPILE_DEFINITIONS O3N_BARE_METAL=1)
endif()
add_library(o3n::o3n ALIAS o3n)

# 6. A hosted build: the static library contains Rust's std, which calls into the system
#    libraries. `cargo rustc --release -p o3n-capi -- --print native-static-libs` lists them;
#    on Linux (glibc) they are: -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc. libc and libgcc
#    come with every C link; the others are added here. A bare-metal build needs nothing
#    (the library uses no libc there; the float routines it may call are in libgcc, which
#    arm-none-eabi-gcc links by default).
if(NOT _o3n_bare_metal)
  set(THREADS_PREFER_PTHREAD_FLAG ON)
  find_package(Threads REQUIRED)
  set(_o3n_system_libs Threads::Threads ${CMAKE_DL_LIBS})
  if(CMAKE_SYSTEM_NAME STREQUAL "Linux")
    # libgcc_s: the unwinder std's backtraces use; librt, libutil: time and pty helpers of
    # std (empty stubs since glibc 2.34, still present); libm: the float functions.
    list(APPEND _o3n_system_libs gcc_s rt util m)
  elseif(UNIX)
    list(APPEND _o3n_system_libs m)
  endif()
  set_property(TARGET o3n APPEND PROPERTY INTERFACE_LINK_LIBRARIES ${_o3n_system_libs})
endif()

message(STATUS "o3n: ${O3N_LIBRARY} (bare metal: ${_o3n_bare_metal})")
