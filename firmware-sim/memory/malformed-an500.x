/* TEST-ONLY layout of the malformed-corpus runner (firmware-sim/malformed/) on QEMU's
 * mps2-an500 (Cortex-M7); the product firmware keeps an500.x. Flash as there (the runner
 * carries the corpus files and its three base blobs, 2.4 MB of the 4 MiB). RAM is 2 MiB of the
 * 4 MiB SSRAM at 0x2000_0000, not the product's 1 MiB: the runner edits each recipe case in a
 * writable copy of its base, and the largest base, the f32 model, is 1.3 MB (the product
 * carries no f32 model and edits no blob). docs/FIRMWARE.md says so too. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  STACK : ORIGIN = 0x20000000, LENGTH = 64K
  RAM   : ORIGIN = 0x20010000, LENGTH = 2M - 64K
}

REGION_ALIAS("BLOBS", FLASH);

INCLUDE common.x
