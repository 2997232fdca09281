/* TEST-ONLY layout of the malformed-corpus runner (firmware-sim/malformed/) on QEMU's
 * mps3-an547 (Cortex-M55); the product firmware keeps an547.x. Code in the ITCM and the blobs
 * (the corpus files and its three base blobs, 2.3 MB) in the QSPI flash as there. RAM is 2 MiB
 * of the 4 MiB SRAM at 0x2100_0000, not the product's 1 MiB: the runner edits each recipe case
 * in a writable copy of its base, and the largest base, the f32 model, is 1.3 MB (the product
 * carries no f32 model and edits no blob). docs/FIRMWARE.md says so too. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 512K
  BLOBS : ORIGIN = 0x28000000, LENGTH = 8M
  STACK : ORIGIN = 0x21000000, LENGTH = 64K
  RAM   : ORIGIN = 0x21010000, LENGTH = 2M - 64K
}

INCLUDE common.x
