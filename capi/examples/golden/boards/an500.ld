/* an500.ld: the golden example on QEMU's mps2-an500 (Cortex-M7), the memory map of the Rust
 * firmware (firmware-sim/memory/an500.x). The 4 MiB SSRAM at 0x0 stands for the part's flash
 * (vectors, code, constants and the blobs); of the SSRAM at 0x2000_0000 the program takes
 * 1 MiB of RAM: the stack, the arena, every static and the heap together (the link fails past
 * it). */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 4M
  /* The stack's 64 KiB at the bottom of RAM: an overflow runs off the start of RAM into
   * unmapped space and faults, instead of silently overwriting statics. */
  STACK (rw)  : ORIGIN = 0x20000000, LENGTH = 64K
  RAM (rw)    : ORIGIN = 0x20010000, LENGTH = 1M - 64K
}

/* The blobs share the flash with the code here (the M55 board keeps them apart). */
REGION_ALIAS("BLOBS", FLASH);

INCLUDE common.ld
