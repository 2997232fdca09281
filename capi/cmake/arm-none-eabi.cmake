# capi/cmake/arm-none-eabi.cmake: a CMake toolchain file for Arm's bare-metal GCC
# (arm-none-eabi-gcc with newlib), for Cortex-M firmware:
#
#     cmake -DCMAKE_TOOLCHAIN_FILE=path/to/capi/cmake/arm-none-eabi.cmake ...
#
# It names the compilers only. The CPU, FPU and float ABI flags (-mcpu=..., -mfloat-abi=hard)
# belong to the board and are set by the project that builds for it (see
# capi/examples/golden/CMakeLists.txt); they must match the Rust target of the O3N library
# (O3N_RUST_TARGET, e.g. thumbv7em-none-eabihf: hard float).
#
# ARM_NONE_EABI_PREFIX may name another installation: e.g.
# -DARM_NONE_EABI_PREFIX=/opt/arm-gnu-toolchain/bin/arm-none-eabi- (default: arm-none-eabi- from
# PATH).

# No operating system: CMake's "Generic" platform (no shared libraries, no rpath).
set(CMAKE_SYSTEM_NAME Generic)
set(CMAKE_SYSTEM_PROCESSOR arm)

if(NOT DEFINED ARM_NONE_EABI_PREFIX)
  set(ARM_NONE_EABI_PREFIX "arm-none-eabi-")
endif()
set(CMAKE_C_COMPILER "${ARM_NONE_EABI_PREFIX}gcc")
set(CMAKE_CXX_COMPILER "${ARM_NONE_EABI_PREFIX}g++")
# The assembler runs through gcc, so that .S files get the C preprocessor and the same -m flags.
set(CMAKE_ASM_COMPILER "${ARM_NONE_EABI_PREFIX}gcc")

# CMake's compiler checks would link a test program, which cannot work without the board's
# linker script and startup code: have them build a static library instead.
set(CMAKE_TRY_COMPILE_TARGET_TYPE STATIC_LIBRARY)

# Look for libraries and headers in the cross environment only, for programs on the host.
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE ONLY)
