/* an500.ld: the golden example on QEMU's mps2-an500 (Cortex-M7), the memory map of the Rust
 * firmware (firmware-sim/memory/an500.x), laid out as an STM32H743. The 4 MiB SSRAM at 0x0
 * stands for the part's flash (vectors, code, constants and the blobs); of the SSRAM at
 * 0x2000_0000 the program uses two regions as the part's two: a 128 KiB "DTCM" (the stack and
 * every static but the arena, the heap among them) and, right after it, a 512 KiB "AXI SRAM"
 * that holds the arena alone. The link fails when either overflows. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
  /* The DTCM: the stack's 64 KiB at its bottom (an overflow runs off the start of RAM into
   * unmapped space and faults, instead of silently overwriting statics), the statics and the
   * heap above it. */
  STACK (rw)  : ORIGIN = 0x20000000, LENGTH = 64K
  RAM (rw)    : ORIGIN = 0x20010000, LENGTH = 64K
  /* The AXI SRAM: the arena (main.c's `arena`, section .bss.o3n_arena). */
  ARENA (rw)  : ORIGIN = 0x20020000, LENGTH = 512K
}

/* The blobs share the flash with the code here (the M55 board keeps them apart). */
REGION_ALIAS("BLOBS", FLASH);

INCLUDE common.ld
