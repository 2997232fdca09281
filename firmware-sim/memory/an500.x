/* QEMU's mps2-an500 (Cortex-M7): the 4 MiB SSRAM at 0x0 stands for the part's flash (code,
 * constants and the blobs), the SSRAM at 0x2000_0000 for its RAM, of which we give ourselves
 * 1 MiB: the arena, every static and the stack together (the linker fails past it). */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  /* The stack's 64 KiB at the bottom of RAM: an overflow runs off the start of RAM into
   * unmapped space and faults, instead of silently overwriting statics (flip-link's layout). */
  STACK : ORIGIN = 0x20000000, LENGTH = 64K
  RAM   : ORIGIN = 0x20010000, LENGTH = 1M - 64K
}

/* The blobs share the flash with the code here (the M55 board keeps them apart). */
REGION_ALIAS("BLOBS", FLASH);

INCLUDE common.x
