/*
 * Where the guest spends its instructions: a TCG plugin (API version 1, QEMU 7.2+), a
 * developer's tool, not part of any test (firmware-sim/hot.sh builds and runs it).
 *
 *   -plugin libo3n-hot.so,outfile=PATH
 *
 * Every translated block gets its own execution counter, bumped inline when the block starts
 * (no callback per instruction). At exit PATH receives one line per translated block,
 *
 *   PC INSNS EXECUTIONS
 *
 * in hexadecimal, decimal, decimal; a block translated more than once appears once per
 * translation (the reader sums by PC). Executed instructions are INSNS x EXECUTIONS, an
 * overcount only for blocks left early by an exception.
 */
#include <inttypes.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "qemu-plugin-v1.h"

QEMU_PLUGIN_EXPORT int qemu_plugin_version = QEMU_PLUGIN_VERSION;

struct block {
    uint64_t pc;
    uint64_t insns;
    uint64_t count;
    struct block *next;
};

static struct block *blocks;
static char outfile[4096];
static int out_of_memory;

static void on_translate(qemu_plugin_id_t id, struct qemu_plugin_tb *tb)
{
    (void)id;
    struct block *b = calloc(1, sizeof *b);
    if (b == NULL) {
        out_of_memory = 1;
        return;
    }
    b->pc = qemu_plugin_insn_vaddr(qemu_plugin_tb_get_insn(tb, 0));
    b->insns = qemu_plugin_tb_n_insns(tb);
    b->next = blocks;
    blocks = b;
    qemu_plugin_register_vcpu_tb_exec_inline(tb, QEMU_PLUGIN_INLINE_ADD_U64, &b->count, 1);
}

static void write_blocks(qemu_plugin_id_t id, void *userdata)
{
    (void)id;
    (void)userdata;
    FILE *f = fopen(outfile, "w");
    if (f == NULL) {
        perror(outfile);
        return;
    }
    for (struct block *b = blocks; b != NULL; b = b->next) {
        if (b->count != 0) {
            fprintf(f, "%" PRIx64 " %" PRIu64 " %" PRIu64 "\n", b->pc, b->insns, b->count);
        }
    }
    if (out_of_memory) {
        fprintf(f, "error out of memory\n");
    }
    fclose(f);
}

QEMU_PLUGIN_EXPORT int qemu_plugin_install(qemu_plugin_id_t id, const qemu_info_t *info,
                                           int argc, char **argv)
{
    (void)info;
    for (int i = 0; i < argc; i++) {
        if (strncmp(argv[i], "outfile=", 8) == 0 && strlen(argv[i] + 8) < sizeof outfile) {
            strcpy(outfile, argv[i] + 8);
        } else {
            fprintf(stderr, "o3n-hot: unknown or too long option %s\n", argv[i]);
            return -1;
        }
    }
    if (outfile[0] == '\0') {
        fprintf(stderr, "o3n-hot: outfile=PATH is required\n");
        return -1;
    }
    qemu_plugin_register_vcpu_tb_trans_cb(id, on_translate);
    qemu_plugin_register_atexit_cb(id, write_blocks, NULL);
    return 0;
}
