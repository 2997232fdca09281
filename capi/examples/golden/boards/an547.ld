/* an547.ld: the golden example on QEMU's mps3-an547 (Cortex-M55, SSE-300), the memory map of
 * the Rust firmware (firmware-sim/memory/an547.x). The CPU boots from the 512 KiB ITCM at
 * 0x0, which holds the vectors, the code and the small constants; the blobs (model,
 * vocabularies, calibrations) live in the 8 MiB QSPI flash at 0x2800_0000. RAM is 1 MiB of
 * the SRAM at 0x2100_0000 (the 512 KiB DTCM is too small for the arena): the stack, the arena,
 * every static and the heap together. The CPU runs in the Secure state with the SAU off, so
 * every address is usable as it is. */
MEMORY
{
  FLASH (rx)  : ORIGIN = 0x00000000, LENGTH = 512K
  BLOBS (r)   : ORIGIN = 0x28000000, LENGTH = 8M
  /* The stack at the bottom of RAM; an overflow also trips MSPLIM (startup.c sets it). */
  STACK (rw)  : ORIGIN = 0x21000000, LENGTH = 64K
  RAM (rw)    : ORIGIN = 0x21010000, LENGTH = 1M - 64K
}

INCLUDE common.ld
