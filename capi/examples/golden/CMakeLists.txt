# capi/examples/golden: the golden cases through the O3N C API, in C, on QEMU's Cortex-M boards
# and on the host. A Rust test builds and runs it and compares what it prints with the Rust
# results; it is also the worked example of a firmware build with the `o3n` CMake target.
#
#   cmake -S capi/examples/golden -B build-an500 \
#         -DCMAKE_TOOLCHAIN_FILE=capi/cmake/arm-none-eabi.cmake \
#         -DO3N_BOARD=an500 -DO3N_BLOBS_DIR=<blob folder>
#   cmake --build build-an500
#   cd <folder with the .rgb frames> && qemu-system-arm -machine mps2-an500 -display none \
#       -monitor none -serial null -semihosting-config enable=on,target=native \
#       -kernel <build-an500>/o3n-golden
#
# Cache variables:
#   O3N_BOARD      an500 (mps2-an500, Cortex-M7), an547 (mps3-an547, Cortex-M55) or host (the
#                  system compiler; also runs the f32 pass and o3n_run with its own buffers)
#   O3N_BLOBS_DIR  the blob folder: model.o3n, other-vocab.o3n, cases/<name>/calibration.o3n
#                  and cases/<name>/vocab.o3n; for the host also model-f32.o3n and
#                  cases/<name>/vocab-f32.o3n. Every case folder is a golden case.
# The program reads each case's frame, <name>.rgb, from its working directory (on the boards
# through semihosting: QEMU's working directory).

cmake_minimum_required(VERSION 3.16)

set(O3N_BOARD "host" CACHE STRING "The board to build for: an500, an547 or host")
set_property(CACHE O3N_BOARD PROPERTY STRINGS an500 an547 host)
set(O3N_BLOBS_DIR "" CACHE PATH "The blob folder (model.o3n, other-vocab.o3n, cases/<name>/)")

# A board build needs the cross compiler: use the toolchain file beside the library unless
# the command line names one. It must be set before project(), which picks the compiler.
if(NOT O3N_BOARD STREQUAL "host" AND NOT CMAKE_TOOLCHAIN_FILE)
  set(CMAKE_TOOLCHAIN_FILE "${CMAKE_CURRENT_SOURCE_DIR}/../../cmake/arm-none-eabi.cmake")
endif()

project(o3n_golden C ASM)

# ---- 1. The board: CPU flags, the Rust target of the library, start-up code and memory map --

set(_boards "${CMAKE_CURRENT_SOURCE_DIR}/boards")
if(O3N_BOARD STREQUAL "an500")
  # Cortex-M7 with the single-precision FPU (FPv5-SP-D16), hard-float ABI: newlib's
  # thumb/v7e-m+fp/hard multilib; the Rust target thumbv7em-none-eabihf has the same ABI.
  set(_cpu_flags -mcpu=cortex-m7 -mthumb -mfloat-abi=hard -mfpu=fpv5-sp-d16)
  set(_rust_target thumbv7em-none-eabihf)
elseif(O3N_BOARD STREQUAL "an547")
  # Cortex-M55 (Armv8.1-M with the FPU and the vector extension MVE), hard-float ABI:
  # newlib's thumb/v8-m.main+dp/hard multilib; the Rust target thumbv8m.main-none-eabihf.
  set(_cpu_flags -mcpu=cortex-m55 -mthumb -mfloat-abi=hard)
  set(_rust_target thumbv8m.main-none-eabihf)
elseif(O3N_BOARD STREQUAL "host")
  set(_cpu_flags "")
  set(_rust_target "")
else()
  message(FATAL_ERROR "O3N_BOARD must be an500, an547 or host, not '${O3N_BOARD}'")
endif()

if(O3N_BOARD STREQUAL "host")
  if(CMAKE_CROSSCOMPILING)
    message(FATAL_ERROR "O3N_BOARD=host builds with the system compiler: drop CMAKE_TOOLCHAIN_FILE")
  endif()
elseif(NOT CMAKE_SYSTEM_NAME STREQUAL "Generic")
  message(FATAL_ERROR "O3N_BOARD=${O3N_BOARD} needs -DCMAKE_TOOLCHAIN_FILE=capi/cmake/arm-none-eabi.cmake")
endif()

# The board decides the library's Rust target: FORCE, so that a cache left from another
# board cannot disagree with it.
set(O3N_RUST_TARGET "${_rust_target}" CACHE STRING "Rust target of libo3n_capi.a (set by O3N_BOARD)" FORCE)

# Every C file, the assembly of blobs.S and the link get the CPU flags (the object files must
# all agree on the float ABI, and the link picks newlib's multilib from them).
add_compile_options(${_cpu_flags})
add_link_options(${_cpu_flags})

# ---- 2. The O3N library: the `o3n` target (cargo builds libo3n_capi.a) ----------------------

add_subdirectory("${CMAKE_CURRENT_SOURCE_DIR}/../.." o3n)

# ---- 3. The blobs: found at configure time, compiled into the program with .incbin ----------

if(NOT IS_DIRECTORY "${O3N_BLOBS_DIR}/cases")
  message(FATAL_ERROR "O3N_BLOBS_DIR ('${O3N_BLOBS_DIR}') must name a blob folder with cases/")
endif()
get_filename_component(_blobs "${O3N_BLOBS_DIR}" ABSOLUTE)

# The golden cases: every folder under cases/, sorted by name. CONFIGURE_DEPENDS (and the
# folder itself as a configure dependency) re-run this configuration when a case is added or
# removed.
file(GLOB _case_dirs LIST_DIRECTORIES true CONFIGURE_DEPENDS "${_blobs}/cases/*")
set_property(DIRECTORY APPEND PROPERTY CMAKE_CONFIGURE_DEPENDS "${_blobs}/cases")
set(_cases "")
foreach(_dir IN LISTS _case_dirs)
  if(IS_DIRECTORY "${_dir}")
    get_filename_component(_name "${_dir}" NAME)
    list(APPEND _cases "${_name}")
  endif()
endforeach()
list(SORT _cases)
list(LENGTH _cases _case_count)
if(_case_count EQUAL 0)
  message(FATAL_ERROR "${_blobs}/cases holds no case folder")
endif()

set(_host_only OFF)
if(O3N_BOARD STREQUAL "host")
  set(_host_only ON)
endif()

# Each blob: a symbol name (o3n_blob_<id>, o3n_blob_<id>_end) and its file. The lists below
# collect them for blobs.S, blobs.c and the dependencies.
set(_blob_ids "")
set(_blob_files "")
macro(_o3n_blob id file)
  if(NOT EXISTS "${file}")
    message(FATAL_ERROR "missing blob ${file}")
  endif()
  list(APPEND _blob_ids "${id}")
  list(APPEND _blob_files "${file}")
endmacro()

_o3n_blob(model "${_blobs}/model.o3n")
_o3n_blob(other_vocab "${_blobs}/other-vocab.o3n")
if(_host_only)
  _o3n_blob(model_f32 "${_blobs}/model-f32.o3n")
endif()
set(_index 0)
foreach(_name IN LISTS _cases)
  # The name goes into C strings and file names: keep it plain.
  if(NOT _name MATCHES "^[A-Za-z0-9._-]+$")
    message(FATAL_ERROR "case folder '${_name}': use letters, digits, '.', '_' and '-' only")
  endif()
  _o3n_blob(case${_index}_calibration "${_blobs}/cases/${_name}/calibration.o3n")
  _o3n_blob(case${_index}_vocab "${_blobs}/cases/${_name}/vocab.o3n")
  if(_host_only)
    _o3n_blob(case${_index}_vocab_f32 "${_blobs}/cases/${_name}/vocab-f32.o3n")
  endif()
  math(EXPR _index "${_index} + 1")
endforeach()

# Writes `content` to `path` only when it differs (configure_file compares), so that a
# re-configuration rebuilds nothing that did not change.
set(_gen "${CMAKE_CURRENT_BINARY_DIR}/generated")
function(_o3n_write path content)
  file(WRITE "${path}.in" "${content}")
  configure_file("${path}.in" "${path}" COPYONLY)
endfunction()

# blobs.S: each blob in section .o3n_blobs, 16-byte aligned (the library refuses misaligned
# blobs), between a start and an end label. The same file assembles for thumb and x86-64
# (gcc runs the C preprocessor over .S files).
set(_s "/* Generated by capi/examples/golden/CMakeLists.txt from ${_blobs}; do not edit. */\n")
string(APPEND _s "    .section .o3n_blobs, \"a\"\n")
list(LENGTH _blob_ids _blob_count)
math(EXPR _last "${_blob_count} - 1")
foreach(_i RANGE ${_last})
  list(GET _blob_ids ${_i} _id)
  list(GET _blob_files ${_i} _file)
  string(APPEND _s "\n    .balign 16\n    .global o3n_blob_${_id}\n    .global o3n_blob_${_id}_end\n")
  string(APPEND _s "o3n_blob_${_id}:\n    .incbin \"${_file}\"\no3n_blob_${_id}_end:\n")
endforeach()
string(APPEND _s "
#if defined(__linux__) && defined(__ELF__)
    /* No executable stack needed (the GNU linker warns without this note). */
    .section .note.GNU-stack, \"\", %progbits
#endif
")
_o3n_write("${_gen}/blobs.S" "${_s}")

# blobs.c: the table main.c walks. A Blob holds its start and end labels; blob_len() is their
# distance.
set(_c "/* Generated by capi/examples/golden/CMakeLists.txt from ${_blobs}; do not edit. */\n")
string(APPEND _c "#include \"blobs.h\"\n\n/* The labels of blobs.S. */\n")
foreach(_id IN LISTS _blob_ids)
  string(APPEND _c "extern const uint8_t o3n_blob_${_id}[], o3n_blob_${_id}_end[];\n")
endforeach()
string(APPEND _c "\n#define BLOB(id) { o3n_blob_##id, o3n_blob_##id##_end }\n\n")
string(APPEND _c "const Blob blob_model = BLOB(model);\n")
string(APPEND _c "const Blob blob_other_vocab = BLOB(other_vocab);\n")
if(_host_only)
  string(APPEND _c "const Blob blob_model_f32 = BLOB(model_f32);\n")
endif()
string(APPEND _c "\nconst GoldenCase golden_cases[GOLDEN_CASE_COUNT] = {\n")
set(_index 0)
foreach(_name IN LISTS _cases)
  if(_host_only)
    set(_f32 ", BLOB(case${_index}_vocab_f32)")
  else()
    set(_f32 "")
  endif()
  string(APPEND _c "    { \"${_name}\", BLOB(case${_index}_calibration), BLOB(case${_index}_vocab)${_f32} },\n")
  math(EXPR _index "${_index} + 1")
endforeach()
string(APPEND _c "};\n")
_o3n_write("${_gen}/blobs.c" "${_c}")

# blobs.h: the table's types.
set(_h "/* Generated by capi/examples/golden/CMakeLists.txt; do not edit. */
#ifndef O3N_GOLDEN_BLOBS_H
#define O3N_GOLDEN_BLOBS_H

#include <stddef.h>
#include <stdint.h>

/* A blob compiled into the program (blobs.S): its bytes run from start to end. */
typedef struct Blob {
    const uint8_t *start;
    const uint8_t *end;
} Blob;

/* The bytes of a blob. */
static inline size_t blob_len(const Blob *b)
{
    return (size_t)((uintptr_t)b->end - (uintptr_t)b->start);
}

/* One golden case: its name (its frame is <name>.rgb) and its blobs. */
typedef struct GoldenCase {
    const char *name;
    Blob calibration;
    Blob vocab;
#ifdef O3N_HOST
    Blob vocab_f32; /* the vocabulary compiled for the f32 model */
#endif
} GoldenCase;

/* The cases, sorted by name. */
#define GOLDEN_CASE_COUNT ${_case_count}
extern const GoldenCase golden_cases[GOLDEN_CASE_COUNT];

/* The int8 model, and a vocabulary compiled for another model. */
extern const Blob blob_model;
extern const Blob blob_other_vocab;
#ifdef O3N_HOST
/* The f32 model. */
extern const Blob blob_model_f32;
#endif

#endif /* O3N_GOLDEN_BLOBS_H */
")
_o3n_write("${_gen}/blobs.h" "${_h}")

# A blob rewritten in place changes no file name, so name the blobs as inputs of blobs.S:
# it is re-assembled when one of them changes.
set_source_files_properties("${_gen}/blobs.S" PROPERTIES OBJECT_DEPENDS "${_blob_files}")

# ---- 4. The program ------------------------------------------------------------------------

add_executable(o3n-golden main.c sha256.c "${_gen}/blobs.c" "${_gen}/blobs.S")
target_include_directories(o3n-golden PRIVATE "${_gen}" "${CMAKE_CURRENT_SOURCE_DIR}")
target_link_libraries(o3n-golden PRIVATE o3n)
# C99, every warning an error (the header must compile clean under them too).
target_compile_options(o3n-golden PRIVATE $<$<COMPILE_LANGUAGE:C>:-std=c99 -Wall -Wextra -Werror -O2>)

if(O3N_BOARD STREQUAL "host")
  target_compile_definitions(o3n-golden PRIVATE O3N_HOST=1)
else()
  target_sources(o3n-golden PRIVATE "${_boards}/startup.c")
  # Sections per function and per object, so that --gc-sections drops what is not used.
  target_compile_options(o3n-golden PRIVATE -ffunction-sections -fdata-sections)
  # newlib-nano (the small printf and malloc) with the semihosting system calls (rdimon);
  # our own start-up code (startup.c) instead of the library's crt0; the board's memory map
  # (which INCLUDEs common.ld from the same folder).
  target_link_options(o3n-golden PRIVATE
    --specs=nano.specs --specs=rdimon.specs -nostartfiles
    "-L${_boards}" "-T${_boards}/${O3N_BOARD}.ld"
    -Wl,--gc-sections "-Wl,-Map=${CMAKE_CURRENT_BINARY_DIR}/o3n-golden.map"
    -Wl,--print-memory-usage
    # Some newlib objects lack the .note.GNU-stack marker; there is no executable stack.
    -Wl,-z,noexecstack)
  # The ELF is build-<board>/o3n-golden (no suffix, as on the host): QEMU's -kernel takes it.
  set_target_properties(o3n-golden PROPERTIES
    LINK_DEPENDS "${_boards}/${O3N_BOARD}.ld;${_boards}/common.ld")
endif()

message(STATUS "o3n golden example: board ${O3N_BOARD}, ${_case_count} cases (${_cases})")
