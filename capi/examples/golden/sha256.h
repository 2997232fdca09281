/*
 * sha256.h: a small SHA-256 (FIPS 180-4) for the golden example: the results are printed as
 * SHA-256 digests so that the Rust tests can compare them with the host's.
 *
 * Use: sha256_init, then sha256_update any number of times, then sha256_final. Or sha256 for
 * one buffer at once.
 */
#ifndef O3N_EXAMPLE_SHA256_H
#define O3N_EXAMPLE_SHA256_H

#include <stddef.h>
#include <stdint.h>

/* Bytes of a digest. */
#define SHA256_DIGEST_BYTES 32

/* The running state of one hash. */
typedef struct Sha256 {
    uint32_t h[8];      /* the chaining value H(i) */
    uint64_t bytes;     /* message bytes hashed so far */
    uint8_t block[64];  /* the pending, not yet full message block */
    size_t fill;        /* bytes in block */
} Sha256;

void sha256_init(Sha256 *s);
void sha256_update(Sha256 *s, const void *data, size_t len);
void sha256_final(Sha256 *s, uint8_t digest[SHA256_DIGEST_BYTES]);

/* The digest of one buffer. */
void sha256(const void *data, size_t len, uint8_t digest[SHA256_DIGEST_BYTES]);

/* Writes the digest as 64 lower-case hex digits and a NUL into out (65 bytes). */
void sha256_hex(const uint8_t digest[SHA256_DIGEST_BYTES], char out[2 * SHA256_DIGEST_BYTES + 1]);

/* Checks the implementation against the FIPS 180-2 test vectors ("abc", "", and the 56-byte
 * two-block message); returns 1 when all match. */
int sha256_selftest(void);

#endif /* O3N_EXAMPLE_SHA256_H */
